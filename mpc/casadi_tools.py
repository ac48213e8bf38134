"""General CasADi helpers: buffered calls and compiled code with its on-disk cache."""

from __future__ import annotations

import hashlib
import os
import platform
import queue
import shutil
import stat
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .errors import SolverTimeout, UnsafeCacheError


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
    not reuse what the abandoned call holds (rebuild the solver). Cost: a
    thread hand-over per call.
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
    """Folder for compiled code: $WMR_MPC_CACHE, else $XDG_CACHE_HOME/wmr-mpc, else ~/.cache/wmr-mpc.

    A relative $XDG_CACHE_HOME is ignored (the XDG specification requires an absolute path), so the
    cache is never the current directory by accident; without a home folder (``~`` does not expand)
    an :class:`UnsafeCacheError` asks for $WMR_MPC_CACHE. The folder may not exist yet; it is
    created and checked by :func:`private_cache_dir`.
    """
    root = os.environ.get("WMR_MPC_CACHE")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    if os.path.isabs(xdg):
        return Path(xdg, "wmr-mpc")
    home = os.path.expanduser("~")
    if not os.path.isabs(home):
        raise UnsafeCacheError("no home folder to keep the codegen cache in (~ does not expand): set WMR_MPC_CACHE")
    return Path(home, ".cache", "wmr-mpc")


def check_private(path: str | os.PathLike[str], directory: bool = False, uid: int | None = None) -> os.stat_result:
    """``os.lstat(path)`` when ``path`` is this user's own folder or regular file that nobody else can write.

    Refused with an :class:`UnsafeCacheError` naming ``path``: a symbolic link (never followed), a
    folder where a regular file is expected or the reverse, an owner other than ``uid`` (default:
    ``os.geteuid()``, this process's user; root too trusts only its own files), or a mode that lets
    the group or others write (``mode & 0o022``). A missing ``path`` raises FileNotFoundError.
    """
    uid = os.geteuid() if uid is None else uid
    st = os.lstat(path)
    kind = "folder" if directory else "regular file"
    if stat.S_ISLNK(st.st_mode):
        raise UnsafeCacheError(f"{path} is a symbolic link: the codegen cache takes only a {kind} of its own "
                               "(remove the link; the cache is rebuilt)")
    if not (stat.S_ISDIR(st.st_mode) if directory else stat.S_ISREG(st.st_mode)):
        raise UnsafeCacheError(f"{path} is not a {kind}: the codegen cache cannot use it")
    if st.st_uid != uid:
        raise UnsafeCacheError(f"{path} is owned by uid {st.st_uid}, not by uid {uid} (this user): the codegen "
                               "cache loads and writes only its own files (remove it, or set WMR_MPC_CACHE)")
    if st.st_mode & 0o022:
        raise UnsafeCacheError(f"{path} is writable by its group or others (mode {oct(stat.S_IMODE(st.st_mode))}): "
                               "the codegen cache must be private to this user (chmod go-w, or set WMR_MPC_CACHE)")
    return st


def private_cache_dir() -> Path:
    """:func:`cache_dir` with symbolic links resolved, created 0700 (missing parents too), and checked.

    The folder must pass :func:`check_private`; each of its parents must be a folder owned by root
    or this user that the group and others cannot write, unless it has the sticky bit (as /tmp:
    there nobody else can rename or remove what is this user's). Otherwise another user could
    replace the folder or a file in it; an :class:`UnsafeCacheError` names the path.
    """
    folder = Path(os.path.realpath(cache_dir()))
    missing = []
    path = folder
    while not os.path.lexists(path):
        missing.append(path)
        path = path.parent
    for path in reversed(missing):
        try:
            os.mkdir(path, 0o700)
        except FileExistsError:  # made meanwhile (by another build, or by someone else: checked below)
            pass
    uid = os.geteuid()
    for parent in folder.parents:
        st = os.lstat(parent)
        mode = stat.S_IMODE(st.st_mode)
        if not stat.S_ISDIR(st.st_mode):
            raise UnsafeCacheError(f"{parent} (a parent of the cache folder {folder}) is not a folder")
        if st.st_uid not in (0, uid):
            raise UnsafeCacheError(f"{parent} (a parent of the cache folder {folder}) is owned by uid {st.st_uid}, "
                                   f"neither root nor this user (uid {uid}): they could replace the cache folder; "
                                   "set WMR_MPC_CACHE to a folder of your own")
        if mode & 0o022 and not mode & stat.S_ISVTX:
            raise UnsafeCacheError(f"{parent} (a parent of the cache folder {folder}) is writable by its group or "
                                   f"others without the sticky bit (mode {oct(mode)}): they could replace the cache "
                                   "folder; set WMR_MPC_CACHE to a folder of your own")
    check_private(folder, directory=True, uid=uid)
    return folder


def library_path(f: ca.Function, flags: tuple[str, ...] = ("-O2",)) -> Path:
    """Where :func:`compile_function` keeps the library of ``f`` built with ``flags`` (it may not exist yet)."""
    key = hashlib.sha256((f.serialize() + " ".join(flags) + platform.machine()).encode()).hexdigest()[:16]
    return cache_dir() / f"{f.name()}_{key}.so"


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

    A library loaded runs code in this process, so the cache holds only what
    this user wrote: the folder is :func:`private_cache_dir` (0700, nobody
    else can write it or replace it), and the library, its checksum and its C
    source, where present, must pass :func:`check_private` (no symbolic link
    is followed, no file of another user or writable by others is loaded or
    overwritten). The build runs in a fresh private folder inside the cache;
    the checksum is written through an exclusive, no-follow file of mode
    0600, and the results are renamed into place (the library 0700, the
    source and checksum 0600).

    Raises
    ------
    UnsafeCacheError
        (a RuntimeError) when the folder, a parent of it or one of those files
        is not private to this user; the message names the path.
    RuntimeError
        When no working C compiler (gcc) builds the code.
    """
    folder = private_cache_dir()
    name = library_path(f, flags).stem
    lib, digest, source = folder / f"{name}.so", folder / f"{name}.so.sha256", folder / f"{name}.c"
    for path in (lib, digest, source):
        try:
            check_private(path)
        except FileNotFoundError:
            pass
    if not _intact(lib, digest):
        _build(f, folder, name, flags)
    try:
        return ca.external(f.name(), str(lib))
    except RuntimeError:  # intact but not loadable (another libc, ...): build it here once more
        _build(f, folder, name, flags)
        return ca.external(f.name(), str(lib))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _intact(lib: Path, digest: Path) -> bool:
    """True when the library exists and matches the checksum written when it was built."""
    try:
        return lib.stat().st_size > 0 and digest.read_text().strip() == _sha256(lib)
    except OSError:
        return False


def _write_new(path: Path, data: bytes) -> None:
    """Write ``data`` to a new file of mode 0600: never an existing file, never through a symbolic link."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    with os.fdopen(fd, "wb") as out:
        out.write(data)


def _build(f: ca.Function, folder: Path, name: str, flags: tuple[str, ...]) -> None:
    """Generate and compile in a fresh private folder, then rename the source, library and checksum into place."""
    # 0700 under a new name, so nothing can be planted in it (and a name without ``name``: CasADi refuses a
    # prefix that contains the file's name)
    work = Path(tempfile.mkdtemp(prefix=".build-", dir=folder))
    try:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(f)
        tmp_source = Path(gen.generate(str(work) + os.sep))
        tmp_lib = work / f"{name}.so"
        try:
            subprocess.run(["gcc", *flags, "-fPIC", "-shared", str(tmp_source), "-o", str(tmp_lib), "-lm"],
                           check=True, capture_output=True)
        except (OSError, subprocess.CalledProcessError) as err:
            detail = getattr(err, "stderr", b"") or b""
            raise RuntimeError(f"codegen=True needs a working C compiler (gcc) to build {folder / (name + '.c')}: "
                               f"{err} {detail.decode(errors='replace')[:500]}") from err
        os.chmod(tmp_source, 0o600)
        os.chmod(tmp_lib, 0o700)
        tmp_digest = work / f"{name}.so.sha256"
        _write_new(tmp_digest, (_sha256(tmp_lib) + "\n").encode())
        os.replace(tmp_source, folder / f"{name}.c")
        os.replace(tmp_lib, folder / f"{name}.so")
        os.replace(tmp_digest, folder / f"{name}.so.sha256")
    finally:
        shutil.rmtree(work, ignore_errors=True)
