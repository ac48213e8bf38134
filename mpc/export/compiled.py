"""The Python binding of an exported controller: :class:`CompiledController` (ctypes), and the build.

``CompiledController(folder)`` loads the shared library of a folder written by
:func:`mpc.export.export_rti`, :func:`mpc.export.export_path` or :func:`mpc.export.export_lmpc`
(building it first when it is missing)
and keeps the controller contract (:class:`mpc.Controller`): ``step(x, t, disturbance=None) ->
StepResult`` with the same statuses as the Python controller, ``reset()``, ``failures``. A folder of
another export format, or a library whose version string is not the folder's, is refused.

:func:`compile_controller` exports a Python RTI or LinearMPC into the private cache (one folder per
version string: a changed problem never loads stale code) and returns its compiled twin: what the
registry's solvers ``rti-c`` and ``lmpc-c`` build. :func:`build_export` compiles OSQP's sources (the
same in every LMPC export of one OSQP version) once per compiler, flags and OSQP headers into the
private cache (``osqp_objects``) and copies them from there.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import struct
import subprocess
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ..casadi_tools import check_private, private_cache_dir
from ..contract import Status, StepResult
from ..errors import SolverFailure
from .lmpc_c import export_lmpc
from .path_c import export_path
from .rti_c import C_FLAGS, C_STATUSES, EXPORT_FORMAT, export_rti

__all__ = ["CompiledController", "build_export", "compile_controller"]

_STATUS = tuple(Status[name] for name in C_STATUSES)
#: The head of ``<name>_info``: status, iterations, failures, error (ints), cost (double).
_INFO_HEAD = struct.Struct("=iiiid")
_FLOAT = np.dtype(np.float64)
_c_double = ctypes.c_double
_LIBRARY_LOCKS: dict[str, Any] = {}
_LOCKS_LOCK = threading.Lock()


def _library_lock(path: str) -> Any:
    """The one (reentrant) lock of the loaded library ``path`` (its instances share a workspace; a garbage
    collection may free one inside another's call)."""
    with _LOCKS_LOCK:
        return _LIBRARY_LOCKS.setdefault(path, threading.RLock())


def build_export(folder: str | Path, flags: tuple[str, ...] = C_FLAGS, cc: str | None = None) -> Path:
    """Compile the library of an export folder (``lib<name>.so``) with ``flags``; returns its path.

    The sources are compiled in parallel (one compiler per file), linked under a temporary name
    and renamed into place, so a concurrent loader never sees a half-written library.

    Raises
    ------
    RuntimeError
        When the compiler fails (its output in the message).
    """
    folder = Path(folder)
    manifest = _manifest(folder)
    name, sources = manifest["name"], list(manifest["sources"])
    compiler = cc or os.environ.get("CC", "cc")
    includes = [f"-I{d}" for d in manifest.get("includes", [])]  # (the LMPC's: OSQP's headers)

    shared = _shared_object_key(folder, manifest, compiler, flags)

    def compile_one(source: str) -> str:
        obj = f"{source[:-2]}.o"  # (the Makefile's names: make then only builds what is left)
        cached = None if shared is None or not source.startswith("osqp/src/") else \
            shared / f"{hashlib.sha256((folder / source).read_bytes()).hexdigest()[:24]}.o"
        if cached is not None and cached.exists():
            shutil.copyfile(cached, folder / obj)
            return obj
        proc = subprocess.run([compiler, *flags, *includes, "-fPIC", "-c", source, "-o", obj], cwd=folder,
                              capture_output=True, text=True)
        if proc.returncode:
            raise RuntimeError(f"{compiler} failed on {folder / source}:\n{proc.stderr[-3000:]}")
        if cached is not None:  # (written under a temporary name and renamed: concurrent builds see whole files)
            partial = cached.with_name(f".{cached.name}.{os.getpid()}.{threading.get_ident()}.tmp")
            shutil.copyfile(folder / obj, partial)
            os.replace(partial, cached)
        return obj

    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        objects = list(pool.map(compile_one, sources))
    lib = folder / f"lib{name}.so"
    partial = folder / f".lib{name}.so.{os.getpid()}.tmp"
    proc = subprocess.run([compiler, "-shared", "-o", partial.name, *objects, "-lm"], cwd=folder,
                          capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"{compiler} failed to link {lib}:\n{proc.stderr[-3000:]}")
    os.replace(partial, lib)
    return lib


def _shared_object_key(folder: Path, manifest: dict[str, Any], compiler: str, flags: tuple[str, ...]) -> Path | None:
    """The private cache's folder of OSQP's compiled sources for this compiler, these flags and OSQP's headers
    (the same for every LMPC export of one OSQP version: compiled once); None for an export without OSQP."""
    osqp_dir = folder / "osqp"
    if not (osqp_dir / "osqp_configure.h").is_file():
        return None
    digest = hashlib.sha256(f"{compiler} {' '.join(flags)} {manifest.get('includes')}".encode())
    for header in sorted(osqp_dir.rglob("*.h")):
        if header.parent != osqp_dir or header.name == "osqp_configure.h":  # (not the workspace's own header)
            digest.update(str(header.relative_to(folder)).encode())
            digest.update(header.read_bytes())
    root = private_cache_dir() / "osqp_objects"
    root.mkdir(mode=0o700, exist_ok=True)
    check_private(root, directory=True)
    target = root / digest.hexdigest()[:20]
    target.mkdir(mode=0o700, exist_ok=True)
    return target


def _manifest(folder: Path) -> dict[str, Any]:
    path = folder / "export.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{folder} is not an export folder (no export.json; write one with export_c)") from None
    if not isinstance(manifest, dict) or manifest.get("format") != EXPORT_FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else None
        raise ValueError(f"{path}: export format {found!r}, this version of mpc reads format {EXPORT_FORMAT}; "
                         "export the controller again")
    return manifest


class CompiledController:
    """An exported controller stepped through its C library (see the module docstring).

    Parameters
    ----------
    folder : str or Path
        An export folder (:func:`mpc.export.export_rti`); its library is built when missing.
    on_failure : {"fallback", "raise"}
        On a failed step: return the C step's fallback (status FAILED_FALLBACK), or raise
        :class:`mpc.SolverFailure` after it (the C controller has counted it and kept its guess).
    flags : tuple of str
        Compiler flags of a build (default: ``-std=c99 -O2 -Wall -Wextra -Werror``).
    model : Robot, optional
        The robot it was exported for (reported as ``model``; the runner checks it against a scenario's).

    Attributes
    ----------
    name : str
    folder : Path
    manifest : dict
        ``export.json``.
    failures : int
    """

    needs_state = True

    def __init__(self, folder: str | Path, on_failure: str = "fallback", flags: tuple[str, ...] = C_FLAGS,
                 model: Any = None) -> None:
        if on_failure not in ("fallback", "raise"):
            raise ValueError(f"on_failure={on_failure!r}: expected one of ('fallback', 'raise')")
        self.folder = Path(folder)
        self.manifest = m = _manifest(self.folder)
        self.on_failure, self.model = on_failure, model
        self.name = str(m.get("controller_name", "nmpc-rti-c"))  # (the RTI's first folders had no such key)
        c_name = m["name"]
        lib_path = self.folder / f"lib{c_name}.so"
        if not lib_path.exists():
            build_export(self.folder, flags)
        lib = ctypes.CDLL(str(lib_path.resolve()))
        nx, nu, N = int(m["nx"]), int(m["nu"]), int(m["horizon"])
        self._nx, self._nu, self._N = nx, nu, N

        class Info(ctypes.Structure):
            _fields_ = [("status", ctypes.c_int), ("iterations", ctypes.c_int), ("failures", ctypes.c_int),
                        ("error", ctypes.c_int), ("cost", ctypes.c_double), ("t", ctypes.c_double),
                        ("x_pred", ctypes.c_double * ((N + 1) * nx)), ("u_pred", ctypes.c_double * (N * nu)),
                        ("message", ctypes.c_char * 256)]

        version = getattr(lib, f"{c_name}_version")
        version.restype = ctypes.c_char_p
        found = version().decode()
        if found != m["version"]:
            raise ValueError(f"{lib_path}: library version {found!r} is not the folder's {m['version']!r} "
                             "(built from another export); delete the library to rebuild it")
        create = getattr(lib, f"{c_name}_create")
        create.restype = ctypes.c_void_p
        self._free = getattr(lib, f"{c_name}_free")
        self._free.argtypes = [ctypes.c_void_p]
        self._reset = getattr(lib, f"{c_name}_reset")
        self._reset.argtypes = [ctypes.c_void_p]
        # (no argtypes: step's arguments are passed as ctypes objects built here, which ctypes takes as they
        # are, rather than converted from Python numbers on every call)
        self._c_step = getattr(lib, f"{c_name}_step_disturbance")
        self._c_step.restype = ctypes.c_int
        self._lib = lib
        self._mem = create()
        if not self._mem:
            raise MemoryError(f"{c_name}_create returned NULL")
        self._info = Info()
        if Info.cost.offset != _INFO_HEAD.size - 8:
            raise RuntimeError(f"{c_name}_info's layout is not (int, int, int, int, double, ...)")
        self._x_shape = (nx,)
        self._message_raw, self._message = b"", ""
        self._x, self._d, self._u = np.zeros(nx), np.zeros(nu), np.zeros(nu)
        self._mem_arg = ctypes.c_void_p(self._mem)
        self._x_arg, self._d_arg, self._u_arg = (ctypes.c_void_p(a.ctypes.data) for a in (self._x, self._d, self._u))
        self._info_arg = ctypes.c_void_p(ctypes.addressof(self._info))
        raw = np.frombuffer(memoryview(self._info).cast("B"), dtype=np.uint8)  # (plain views of the struct)
        self._x_pred = raw[Info.x_pred.offset:Info.x_pred.offset + 8 * (N + 1) * nx].view(np.float64).reshape(N + 1, nx)
        self._u_pred = raw[Info.u_pred.offset:Info.u_pred.offset + 8 * N * nu].view(np.float64).reshape(N, nu)
        self._progress = None
        if m.get("progress"):  # (a path-following export: the progress along the path it carries)
            self._progress = getattr(lib, f"{c_name}_progress")
            self._progress.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
            self._progress_out = np.zeros(2)
        self.failures = 0
        # the LMPC's library has one OSQP workspace for all its instances (they take turns): one lock per library
        self._lock: Any = _library_lock(str(lib_path.resolve())) if m.get("shared_workspace") else threading.Lock()

    def __del__(self) -> None:
        mem, self._mem = getattr(self, "_mem", None), None
        if mem:
            if self.manifest.get("shared_workspace"):
                with self._lock:
                    self._free(mem)
            else:
                self._free(mem)

    def __getstate__(self) -> dict:
        raise TypeError("CompiledController holds a loaded library and cannot be pickled; load the folder again "
                        "in the other process")

    @property
    def progress(self) -> np.ndarray | None:
        """(s, s') the next step starts from along the path (a path-following export; None before a first
        step, or without a path)."""
        if self._progress is None:
            return None
        with self._lock:
            if self._progress(self._mem, self._progress_out.ctypes.data):
                return None
            return self._progress_out.copy()

    def reset(self) -> None:
        """Forget the plan, the active set, the clock and the failure count."""
        with self._lock:
            self._reset(self._mem)
            self.failures = 0

    def step(self, x: np.ndarray, t: float, disturbance: np.ndarray | None = None) -> StepResult:
        """Inputs to hold over [t, t + dt) for the measured state ``x`` (``disturbance``: an input-disturbance
        estimate, N m). Bad input raises ValueError with the C step's message (nothing is changed)."""
        with self._lock:
            t_start = time.perf_counter()
            if type(x) is np.ndarray and x.dtype == _FLOAT and x.shape == self._x_shape:
                self._x[:] = x  # (the closed loop's case: no conversion)
            else:
                arr = np.asarray(x, dtype=float)
                if arr.shape != self._x_shape:
                    raise ValueError(f"x must have shape ({self._nx},); got {arr.shape}")
                self._x[:] = arr
            if type(t) is not float and (isinstance(t, bool) or not isinstance(t, (int, np.floating, np.integer))):
                raise ValueError(f"t must be a finite number of seconds; got {t!r}")
            d_arg = None
            if disturbance is not None:
                d = np.asarray(disturbance, dtype=float)
                if d.shape != (self._nu,):
                    raise ValueError(f"disturbance must have shape ({self._nu},); got {d.shape}")
                self._d[:] = d
                d_arg = self._d_arg
            err = self._c_step(self._mem_arg, self._x_arg, _c_double(t), d_arg, self._u_arg, self._info_arg)
            status_code, iterations, failures, _, cost = _INFO_HEAD.unpack_from(self._info)
            raw = self._info.message
            if err:
                raise ValueError(raw.decode())
            if raw != self._message_raw:  # (a step's message mostly repeats the last one's: decoded once)
                self._message_raw, self._message = raw, raw.decode()
            status = _STATUS[status_code]
            self.failures = failures
            if not status.ok and self.on_failure == "raise":
                raise SolverFailure(f"{self.name} failed at t={float(t):.4f} s: {self._message}")
            u = self._u.copy()  # (copies: the next step overwrites the C memory)
            solve_time = time.perf_counter() - t_start
            return StepResult(u=u, status=status, solve_time=solve_time, iterations=iterations,
                              x_pred=self._x_pred.copy(), u_pred=self._u_pred.copy(), cost=cost, t=float(t),
                              message=self._message, failures=failures)


def compile_controller(controller: Any, on_failure: str = "fallback",
                       flags: tuple[str, ...] = C_FLAGS) -> CompiledController:
    """The compiled twin of a Python RTI or LinearMPC ``controller``: exported into the private cache (one
    folder per export version and compiler flags, built once) and loaded (see :class:`CompiledController`)."""
    from ..backends.osqp import OSQPBackend

    lmpc = isinstance(getattr(controller, "backend", None), OSQPBackend)
    path = type(getattr(controller, "problem", None)).__name__ == "PathFollowingProblem"
    export, c_name = ((export_lmpc, "wmr_lmpc") if lmpc else (export_path, "wmr_mpcc") if path
                      else (export_rti, "wmr_rti"))
    root = private_cache_dir() / "exports"
    root.mkdir(mode=0o700, exist_ok=True)
    check_private(root, directory=True)
    tmp = Path(tempfile.mkdtemp(dir=root))
    try:
        export(controller, tmp, name=c_name)
        version = _manifest(tmp)["version"]
        key = hashlib.sha256(f"{version} {' '.join(flags)}".encode()).hexdigest()[:20]
        target = root / key
        if not (target / f"lib{c_name}.so").exists():
            build_export(tmp, flags)
            if target.exists():  # a folder without its library (an interrupted build)
                shutil.rmtree(target, ignore_errors=True)
            try:
                os.replace(tmp, target)
            except OSError:  # another process put it there first
                if not (target / f"lib{c_name}.so").exists():
                    raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return CompiledController(target, on_failure=on_failure, flags=flags, model=getattr(controller, "model", None))
