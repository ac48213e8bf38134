"""General CasADi helpers: buffered calls and compiled code with its on-disk cache."""

from __future__ import annotations

import hashlib
import os
import platform
import queue
import subprocess
import threading
from pathlib import Path
from typing import Any, Callable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .errors import SolverTimeout


class Buffered:
    """Evaluate a CasADi Function through ``Function.buffer()`` (no copies, ~0.1 us overhead).

    ``f(*args)`` copies the arguments into fixed numpy buffers, evaluates, and
    returns the outputs as views of the output buffers: valid until the next
    call (copy what you keep).
    """

    def __init__(self, f: ca.Function) -> None:
        self.f = f
        self._buf, self._trigger = f.buffer()
        self._args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        # casadi's stubs want a size argument the runtime does not take, and numpy's stubs give
        # ndarray no __buffer__ before Python 3.12: both are wrong about these calls.
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))  # type: ignore[call-arg, arg-type]
        for i, r in enumerate(self._res):
            self._buf.set_res(i, memoryview(r))  # type: ignore[call-arg, arg-type]

    def __call__(self, *args: ArrayLike) -> tuple[np.ndarray, ...]:
        """Outputs as views of the buffers: valid until the next call (copy what you keep)."""
        for dst, src in zip(self._args, args):
            dst[...] = src
        self._trigger()
        return tuple(self._res)

    def stats(self) -> dict:
        """Statistics of the last buffered call (``Function.stats`` does not see buffered calls)."""
        return self._buf.stats()


class Deadline:
    """Calls run in a daemon worker thread, waited for at most ``timeout`` seconds each.

    For solvers that cannot bound their own time (fatrop has neither a wall-clock
    limit nor an iteration callback, and was seen to loop inside one iteration).
    CasADi releases the GIL inside its calls, so the wait is real. A call that
    does not return in time raises :class:`SolverTimeout`; its thread is
    abandoned (a C loop cannot be interrupted: it keeps one core busy until
    the process ends) and the next call gets a fresh worker. The caller must
    not reuse what the abandoned call holds (rebuild the solver). Cost: about
    6 us a call (median; 25 us p95) on the 2-core test machine.
    """

    def __init__(self) -> None:
        self._start()

    def _start(self) -> None:
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._done = threading.Event()
        self._result: tuple[bool, Any] = (False, None)
        threading.Thread(target=self._serve, args=(self._requests, self._done), daemon=True,
                         name="wmr-mpc-deadline").start()

    def _serve(self, requests: queue.SimpleQueue, done: threading.Event) -> None:
        while True:
            fn, args = requests.get()
            try:
                result: tuple[bool, Any] = (True, fn(*args))
            except BaseException as err:  # handed to the caller's thread
                result = (False, err)
            if requests is not self._requests:  # abandoned while running: nobody waits for it
                return
            self._result = result
            done.set()

    def __call__(self, fn: Callable[..., Any], args: tuple, timeout: float) -> Any:
        """``fn(*args)`` in the worker; raises SolverTimeout after ``timeout`` s (and abandons the worker)."""
        self._done.clear()
        self._requests.put((fn, args))
        if not self._done.wait(timeout):
            self._start()  # the old worker is left to its call
            raise SolverTimeout(f"no return within {timeout:g} s")
        ok, value = self._result
        if not ok:
            raise value
        return value


def cache_dir() -> Path:
    """Folder for compiled code: $WMR_MPC_CACHE, else $XDG_CACHE_HOME/wmr-mpc, else ~/.cache/wmr-mpc."""
    root = os.environ.get("WMR_MPC_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "wmr-mpc")
    return Path(root)


def compile_function(f: ca.Function, flags: tuple[str, ...] = ("-O2",)) -> ca.Function:
    """C code of ``f``, compiled once into the cache folder and loaded with ``casadi.external``.

    The cache key is a hash of the Function's serialisation, the flags and the
    machine's architecture, so a changed problem never loads stale code. The
    flags are portable (no ``-march=native``): a shared cache cannot hand a
    machine code for another CPU. The library is built under a temporary name
    and renamed into place, so concurrent builds never load a half-written
    file; a SHA-256 of the built library is kept beside it and checked before
    every load, so a damaged (truncated, emptied, overwritten) library is
    rebuilt instead of crashing the process.
    """
    key = hashlib.sha256((f.serialize() + " ".join(flags) + platform.machine()).encode()).hexdigest()[:16]
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    name = f"{f.name()}_{key}"
    lib, digest = folder / f"{name}.so", folder / f"{name}.so.sha256"
    if not _intact(lib, digest):
        _build(f, folder, name, lib, digest, flags)
    try:
        return ca.external(f.name(), str(lib))
    except RuntimeError:  # intact but not loadable (another libc, ...): build it here once more
        _build(f, folder, name, lib, digest, flags)
        return ca.external(f.name(), str(lib))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _intact(lib: Path, digest: Path) -> bool:
    """True when the library exists and matches the checksum written when it was built."""
    try:
        return lib.stat().st_size > 0 and digest.read_text().strip() == _sha256(lib)
    except OSError:
        return False


def _build(f: ca.Function, folder: Path, name: str, lib: Path, digest: Path, flags: tuple[str, ...]) -> None:
    """Generate, compile under temporary names, then rename the library and its checksum into place."""
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    gen.add(f)
    tmp = gen.generate(str(folder) + os.sep)
    tmp_lib = folder / f"{name}.{os.getpid()}.so"
    try:
        subprocess.run(["gcc", *flags, "-fPIC", "-shared", str(tmp), "-o", str(tmp_lib), "-lm"],
                       check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as err:
        detail = getattr(err, "stderr", b"") or b""
        raise RuntimeError(f"codegen=True needs a working C compiler (gcc) to build {tmp}: {err} "
                           f"{detail.decode(errors='replace')[:500]}") from err
    tmp_digest = folder / f"{name}.{os.getpid()}.sha256"
    tmp_digest.write_text(_sha256(tmp_lib) + "\n")
    os.replace(tmp_lib, lib)
    os.replace(tmp_digest, digest)
