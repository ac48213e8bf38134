"""Controllers as C code: the exports of the RTI (:func:`export_rti`) and of the LMPC (:func:`export_lmpc`),
and their Python binding.

:func:`export_rti` (``NonlinearMPC(..., solver="rti").export_c(folder)``) writes a folder of C
sources that builds a static and a shared library with no dependency beyond libc and libm, and an
example closed loop (``main.c``); :func:`export_path` (``PathFollowingMPC(..., solver="rti").export_c``) the
path-following MPC's step around it.
"""

from .compiled import CompiledController, build_export, compile_controller
from .lmpc_c import LMPC_EXPORTED_OPTIONS, export_lmpc
from .path_c import export_path
from .rti_c import C_ERRORS, C_STATUSES, EXPORT_FORMAT, EXPORTED_OPTIONS, export_rti

__all__ = ["C_ERRORS", "C_STATUSES", "EXPORTED_OPTIONS", "EXPORT_FORMAT", "CompiledController", "build_export",
           "LMPC_EXPORTED_OPTIONS", "compile_controller", "export_lmpc", "export_path", "export_rti"]
