"""The linearised MPC as C: :func:`export_lmpc` writes a folder that builds a library without Python.

The folder holds

- ``<name>_fn.c`` / ``.h``: CasADi's generated code of the LMPC's data Functions
  (:class:`mpc.backends.osqp.qp.LTVQP`: the stage data of the whole horizon, the new last stage with
  the shifted warm start, the divergence checks, the dynamics linearised along the rollout of the
  shifted plan; with general rows (obstacles, path constraints, ``wheel_speed_limit``, the torque-rate
  limit) the plan's rollouts and the rows' linearisation, whose values go into A's and whose right-hand
  sides into the upper bounds, the sparsity fixed); the reference is evaluated inside them from the same
  expression as in Python; with a drive (``input_delay``, ``actuator_time_constant``,
  ``torque_rate_limit``) also the prediction over the delay and the cold start's commands
  (:mod:`.drive_c`: the Functions and the drive's C). The API takes the robot's state;
- ``osqp/``: OSQP's own C sources and the workspace of this controller's QP written by
  ``osqp.OSQP.codegen`` (embedded mode 2: matrix updates, no allocation), set up in Python from the
  same templates as the Python LMPC's (so its ordering and scaling are the Python solver's); a table
  of the workspace's variables is appended to the workspace, so that ``<name>_create`` saves the
  freshly set-up state and the step restores it where Python sets OSQP up afresh (``reset``, an
  update error). The workspace is one per library: instances of one library take turns in it (the
  step swaps the state of another instance out and its own in), so they are independent but not to
  be stepped from two threads at once;
- ``<name>.c``: the hand-written step mirroring :mod:`mpc.backends.skeleton` and
  :class:`mpc.backends.osqp.OSQPBackend` (joined by ``_step_text``: ``lmpc_step.c.in``, the skeleton's step and
  the memory, with ``lmpc_solve.c.in``, OSQPBackend's solve, at its ``@solve@`` mark and
  ``lmpc_rollout.c.in``, the solve along the rollout, at that one's ``@rollout@``), with ``<name>_config.h``
  (the constants);
- ``<name>.h``: the API (the RTI export's: ``<name>_create`` / ``_step`` / ``_step_disturbance`` /
  ``_reset`` / ``_free``, the same info struct);
- ``<name>_plant.c`` / ``.h`` and ``main.c``: the closed-loop example (:mod:`.example`);
- ``Makefile``, ``CMakeLists.txt`` and ``export.json``.

OSQP's sources are third-party C: each gets a preamble switching off the warnings it raises under
``-Wall -Wextra`` (:data:`OSQP_PREAMBLE`), in those files only.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import tempfile
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import osqp

from ..actuation import DeadTime
from ..backends.osqp import OSQPBackend
from ..backends.osqp.backend import MAX_BOUND_EXCESS, OSQP_STATUS_NAMES
from ..backends.osqp.qp import OSQP_INFTY
from ..backends.skeleton import WARM_START_JITTER
from .drive_c import DRIVE_C, cold_start_function, dead_time_function, drive_lines, drive_of
from .rti_c import (
    C_ERRORS,
    C_NAME,
    C_STATUSES,
    EXPORT_FORMAT,
    api_declarations,
    c_array,
    c_double,
    generate_c,
    write_build_files,
    write_example,
)

__all__ = ["LMPC_EXPORTED_OPTIONS", "OSQP_PREAMBLE", "export_lmpc"]

#: The LinearMPC options the C step carries out (with ``polish`` only False); another is refused by name.
LMPC_EXPORTED_OPTIONS = ("eps_abs", "eps_rel", "max_iter", "check_termination", "polish", "warm_start",
                         "adaptive_rho_interval", "scaling", "max_linearisation_error", "max_state_error",
                         "far_linearisation")
#: Prepended to each of OSQP's C files: the warnings its sources raise under -Wall -Wextra, switched off there.
OSQP_PREAMBLE = ("/* OSQP's sources (third-party): the warnings they raise under -Wall -Wextra switched off, in\n"
                 "   OSQP's files only (added by mpc.export). */\n#if defined(__GNUC__)\n"
                 + "".join(f'#pragma GCC diagnostic ignored "-W{w}"\n' for w in (
                     "parentheses", "unused-function", "empty-body", "unused-parameter",
                     "missing-field-initializers", "unused-variable", "unused-but-set-variable", "sign-compare"))
                 + "#endif\n")
#: Include folders of the build, relative to the export folder.
INCLUDES = ("osqp/inc/public", "osqp/inc/private", "osqp")
_GLOBAL = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*) ([A-Za-z_][A-Za-z0-9_]*)(\[\d+\])?\s*(=|;)", re.M)


def _refuse_unexportable(controller: Any) -> OSQPBackend:
    """The controller's OSQP backend, or a ValueError naming what the export cannot carry out."""
    backend = getattr(controller, "backend", None)
    if not isinstance(backend, OSQPBackend):
        raise ValueError(f"export_lmpc exports LinearMPC; this controller's backend is {type(backend).__name__}")
    unknown = sorted(set(backend.values) - set(LMPC_EXPORTED_OPTIONS))
    if unknown:
        raise ValueError(f"export_c cannot export the LinearMPC option(s) {unknown}: the C step carries out only "
                         f"{LMPC_EXPORTED_OPTIONS}")
    if backend.values["polish"]:
        raise ValueError("export_c: LinearMPC option polish=True is not exported (OSQP's embedded code does not "
                         "polish); export a controller with polish=False")
    if getattr(controller, "on_failure", "fallback") != "fallback":
        raise ValueError(f"export_c: on_failure={controller.on_failure!r} is not exported (the C step always "
                         "falls back and reports it; mpc.CompiledController(folder, on_failure='raise') raises)")
    if type(controller.problem).__name__ != "TrackingProblem":
        raise ValueError(f"export_c exports the tracking problem; this controller's is "
                         f"{type(controller.problem).__name__} (path following is not exported)")
    if not len(controller.problem.angle_indices):
        raise ValueError("export_c: a model without angle states is not exported (the angle branch is built in)")
    return backend


def export_lmpc(controller: Any, folder: str | Path, name: str = "wmr_lmpc") -> Path:
    """Write the C export of ``controller`` (a :class:`mpc.LinearMPC`) into ``folder``.

    Parameters
    ----------
    controller : LinearMPC
        A configuration the C step cannot carry out is refused (ValueError naming it).
    folder : str or Path
        Created if needed; the export's files are overwritten, nothing else is touched.
    name : str
        Prefix of the C symbols and files (a C identifier).

    Returns
    -------
    Path
        The folder.
    """
    if not isinstance(name, str) or not C_NAME.match(name):
        raise ValueError(f"name={name!r}: expected a C identifier of at most 41 characters")
    backend = _refuse_unexportable(controller)
    problem = controller.problem
    lay = backend.export_layout()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    keys = ("window", "tail", "divergence", "rollout_linearisation") + (
        ("plan_rollouts", "general_rows") if lay["mc"] else ())
    drive = drive_of(controller)
    sources_of = {key: lay[key] for key in keys}
    if drive is not None:  # the prediction over the delay and the cold start (mpc.actuation.DeadTime)
        sources_of.update(cold_start=cold_start_function(problem), dead_time=dead_time_function(problem, drive))
    # the same expression graphs as Python evaluates (CasADi's cse option rewrites some: ulps apart on the lag's)
    functions = {key: ca.Function(f"{name}_{key}", f.sx_in(), f.call(f.sx_in()), f.name_in(), f.name_out())
                 for key, f in sources_of.items()}
    generate_c(folder, f"{name}_fn", list(functions.values()))
    osqp_sources = _write_osqp(folder, name, backend, lay)
    template = _step_text()
    work = {k: max(int(getattr(f, k)()) for f in functions.values()) for k in ("sz_arg", "sz_res", "sz_iw", "sz_w")}
    digest = hashlib.sha256(b"lmpc-c manifest 2")  # (the manifest's layout: a cached folder of another is not reused)
    for f in functions.values():
        digest.update(f.serialize().encode())
    digest.update(template.encode())
    digest.update((folder / "osqp" / f"{name}_workspace.c").read_bytes())
    digest.update(_config_header(name, backend, problem, lay, work, "", drive).encode())
    version = f"wmr_mpc-lmpc-c format {EXPORT_FORMAT} {digest.hexdigest()[:16]}"
    (folder / f"{name}_config.h").write_text(_config_header(name, backend, problem, lay, work, version, drive))
    (folder / f"{name}.h").write_text(_api_header(name, problem.nx_robot, lay, version))
    (folder / f"{name}.c").write_text(template.replace("@name@", name).replace("@NAME@", name.upper()))
    write_example(folder, name, controller)
    sources = [f"{name}.c", f"{name}_fn.c", *osqp_sources]
    write_build_files(folder, name, sources, "linearised MPC", tuple(INCLUDES))
    manifest = {"format": EXPORT_FORMAT, "controller_name": "lmpc-c", "name": name, "version": version,
                "nx": problem.nx_robot, "nu": lay["nu"], "horizon": lay["horizon"], "dt": problem.config.dt,
                "sources": sources, "includes": list(INCLUDES), "statuses": list(C_STATUSES), "errors": C_ERRORS,
                "model": type(problem.model).__name__, "state_labels": list(problem.model.state_labels),
                "angle_indices": [int(i) for i in problem.angle_indices],
                "torque_limit": [float(v) for v in problem.torque_limit], "shared_workspace": True,
                "input_delay": float(problem.config.input_delay),
                "actuator_time_constant": _listed(problem.actuator.time_constant),
                "torque_rate_limit": _listed(problem.actuator.rate_limit)}
    (folder / "export.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return folder


def _step_text() -> str:
    """The text of ``<name>.c`` before its names are put in: the step's C texts of this package joined at their
    marks (``@solve@``, ``@rollout@``), with the drive's C (:data:`.drive_c.DRIVE_C`) at ``@drive@``."""
    texts = resources.files("mpc.export")
    solve = texts.joinpath("lmpc_solve.c.in").read_text().replace("@rollout@",
                                                                  texts.joinpath("lmpc_rollout.c.in").read_text())
    return texts.joinpath("lmpc_step.c.in").read_text().replace("@solve@", solve).replace("@drive@", DRIVE_C)


def _write_osqp(folder: Path, name: str, backend: OSQPBackend, lay: dict[str, Any]) -> list[str]:
    """OSQP's sources and this QP's workspace (``osqp.OSQP.codegen``) in ``folder/osqp``; their paths.

    The workspace is written from a solver set up as :meth:`OSQPBackend.reset` sets one up (the same
    templates and settings), before any solve: the state a step restores when Python sets OSQP up afresh.
    """
    P_csc, q, A_csc = lay["P"], lay["q"], lay["A"]
    solver = osqp.OSQP()
    solver.setup(P_csc, q, A_csc, np.zeros(lay["nrows"]), np.zeros(lay["nrows"]), **backend.solver_options)
    target = folder / "osqp"
    if target.exists():
        shutil.rmtree(target)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        out = Path(tmp) / "osqp"
        solver.codegen(str(out), parameters="matrices", extension_name=None, prefix=f"{name}_")
        for extra in ("emosqp.c", "Makefile"):  # (OSQP's own example and build: the export has its own)
            (out / extra).unlink(missing_ok=True)
        for path in out.rglob("*"):  # the generation date: a folder of the same controller is the same bytes
            if path.suffix in (".c", ".h"):
                text = re.sub(r"autogenerated by OSQP on [^\n]*", "autogenerated by OSQP (mpc.export)",
                              path.read_text())
                if path.suffix == ".c":
                    text = OSQP_PREAMBLE + text
                path.write_text(text)
        ws = out / f"{name}_workspace.c"
        ws.write_text(ws.read_text() + _state_table(name, ws.read_text()))
        shutil.move(str(out), str(target))
    return sorted(str(p.relative_to(folder)) for p in target.rglob("*.c"))


def _state_table(name: str, workspace: str) -> str:
    """C appended to the workspace: the table of its variables, and the functions saving and loading them."""
    names = [m.group(2) for m in _GLOBAL.finditer(workspace) if m.group(2).startswith(f"{name}_")]
    if f"{name}_solver" not in names:  # pragma: no cover - an OSQP whose workspace is laid out otherwise
        raise RuntimeError("osqp.OSQP.codegen wrote a workspace without its solver variable")
    rows = ",\n".join(f"    {{&{n}, sizeof {n}}}" for n in names)
    return f"""
/* ---- added by mpc.export: every variable of this workspace, to save and restore its state ---- */
#include <string.h>
typedef struct {{ void *at; size_t size; }} {name}_region;
static const {name}_region {name}_REGIONS[] = {{
{rows}
}};
#define {name.upper()}_N_REGIONS (sizeof {name}_REGIONS / sizeof {name}_REGIONS[0])
size_t {name}_osqp_state_size(void);
void {name}_osqp_save(unsigned char *to);
void {name}_osqp_load(const unsigned char *from);
size_t {name}_osqp_state_size(void)
{{
    size_t i, n = 0;
    for (i = 0; i < {name.upper()}_N_REGIONS; ++i) n += {name}_REGIONS[i].size;
    return n;
}}
void {name}_osqp_save(unsigned char *to)
{{
    size_t i;
    for (i = 0; i < {name.upper()}_N_REGIONS; ++i) {{
        memcpy(to, {name}_REGIONS[i].at, {name}_REGIONS[i].size);
        to += {name}_REGIONS[i].size;
    }}
}}
void {name}_osqp_load(const unsigned char *from)
{{
    size_t i;
    for (i = 0; i < {name.upper()}_N_REGIONS; ++i) {{
        memcpy({name}_REGIONS[i].at, from, {name}_REGIONS[i].size);
        from += {name}_REGIONS[i].size;
    }}
}}
"""


def _listed(values: Any) -> list[float] | None:
    return None if values is None else [float(v) for v in np.ravel(values)]


def _ints(values: Any) -> str:
    return c_array(np.asarray(values, dtype=int).ravel(), "int")


def _doubles(values: Any) -> str:
    items = [c_double(float(v)) for v in np.ravel(values)]
    return "{" + ", ".join(items or ["0"]) + "}"


def _config_header(name: str, backend: OSQPBackend, problem: Any, lay: dict[str, Any], work: dict[str, int],
                   version: str, drive: DeadTime | None) -> str:
    v = backend.values
    limit = problem.torque_limit
    uniform = bool(np.all(limit == limit[0]))
    angles = [int(i) for i in problem.angle_indices]
    sl = lay["slices"]
    P, A = lay["P"], lay["A"]
    n_angle_rows = int(np.asarray(lay["angle_row_states"]).size)
    lines = [f"/* {name}_config.h: the constants of this export (written by mpc.export). */",
             f"#define {name.upper()}_VERSION {json.dumps(version)}",
             f"#define NX {lay['nx']}", f"#define NU {lay['nu']}", f"#define HORIZON {lay['horizon']}",
             f"#define NW {lay['nw']}", f"#define NROWS {lay['nrows']}", f"#define NSTAGE {lay['nstage']}",
             f"#define RPS {lay['rps']}", f"#define N_TERM {lay['n_term']}",
             f"#define NTERMINAL {lay['nx'] + lay['n_term']}",
             f"#define NS_SOFT {lay['ns']}", f"#define N_SOFT_ROWS0 {np.asarray(lay['soft_rows0']).size}",
             f"#define HAS_TORQUE {int(lay['has_torque'])}", f"#define FIXED_P {int(lay['fixed_P'])}",
             *(f"#define {key.upper()}_START {int(a)}\n#define {key.upper()}_STOP {int(b)}"
               for key, (a, b) in sl.items()),
             f"#define N_AX {lay['ax_pos'].size}", f"#define NNZ_A {A.nnz}", f"#define NNZ_P {P.nnz}",
             f"static const int AX_POS[N_AX > 0 ? N_AX : 1] = {_ints(lay['ax_pos'])};",
             f"static const int AX_SRC[N_AX > 0 ? N_AX : 1] = {_ints(lay['ax_src'])};",
             f"static const int A_P[NW + 1] = {_ints(A.indptr)};", f"static const int A_I[NNZ_A] = {_ints(A.indices)};",
             f"static const int P_P[NW + 1] = {_ints(P.indptr)};", f"static const int P_I[NNZ_P] = {_ints(P.indices)};",
             f"static const double AX0[NNZ_A] = {_doubles(lay['Ax'])};",
             f"static const double PX0[NNZ_P] = {_doubles(lay['Px'])};",
             f"static const double Q0[NW] = {_doubles(lay['q'])};",
             f"static const int XI[(HORIZON + 1) * NX] = {_ints(lay['xi'])};",
             f"static const int SI[HORIZON * NU] = {_ints(lay['si'])};",
             f"static const int DS_ROWS[HORIZON * NU] = {_ints(lay['ds_rows']) if lay['has_torque'] else '{0}'};",
             f"static const int SOFT_ROWS0[N_SOFT_ROWS0 > 0 ? N_SOFT_ROWS0 : 1] = {_ints(lay['soft_rows0'])};",
             f"static const int SOFT_IJ[NS_SOFT > 0 ? NS_SOFT : 1] = {_ints(lay['soft_ij'])};",
             f"static const double SOFT_LO[NS_SOFT > 0 ? NS_SOFT : 1] = {_doubles(lay['soft_lo'])};",
             f"static const double SOFT_HI[NS_SOFT > 0 ? NS_SOFT : 1] = {_doubles(lay['soft_hi'])};",
             f"#define N_ANGLE_ROWS {n_angle_rows}",
             "static const int ANGLE_ROWS[N_ANGLE_ROWS > 0 ? HORIZON * N_ANGLE_ROWS : 1] = "
             f"{_ints(lay['angle_rows'])};",
             "static const int ANGLE_ROW_STATES[N_ANGLE_ROWS > 0 ? N_ANGLE_ROWS : 1] = "
             f"{_ints(lay['angle_row_states'])};",
             f"#define N_ANGLES {len(angles)}",
             f"static const int ANGLE_INDEX[N_ANGLES] = {_ints(angles)};",
             f"static const double SCALE[NX] = {_doubles(lay['scale'])};",
             f"static const double U_SCALE[NU] = {_doubles(problem.u_scale)};",
             f"static const double TORQUE_LIMIT[NU] = {_doubles(limit)};",
             f"#define UNIFORM_LIMIT {int(uniform)}", f"#define BOUNDED {int(bool(np.any(np.isfinite(limit))))}",
             f"#define DT {c_double(problem.config.dt)}", f"#define WARM_START_JITTER {c_double(WARM_START_JITTER)}",
             f"#define SOFT_PENALTY {c_double(problem.config.soft_penalty)}",
             f"#define EPS_ABS {c_double(v['eps_abs'])}", f"#define EPS_REL {c_double(v['eps_rel'])}",
             f"#define MAX_BOUND_EXCESS {c_double(MAX_BOUND_EXCESS)}",
             f"#define MAX_STATE_ERROR {c_double(v['max_state_error'])}",
             f"#define MAX_LINEARISATION_ERROR {c_double(v['max_linearisation_error'])}",
             f"#define FAR_ROLLOUT {int(v['far_linearisation'] == 'rollout')}",
             f"#define WARM_START {int(bool(v['warm_start']))}",
             *_general_rows_lines(lay), *drive_lines(problem, drive),
             f"#define LMPC_INFTY {c_double(OSQP_INFTY)}",
             *(f"#define WORK_{k[3:].upper()} {max(n, 1)}" for k, n in work.items()),
             *_status_names_lines()]
    return "\n".join(lines) + "\n"


def _status_names_lines() -> list[str]:
    """OSQP's status names by value (osqp.SolverStatus's, which the Python LMPC's messages give), for the C
    step's messages: ``OSQP_STATUS_NAMES[value]`` (NULL where no status has the value)."""
    names = OSQP_STATUS_NAMES
    table = ", ".join(json.dumps(names[k]) if k in names else "NULL" for k in range(max(names) + 1))
    return [f"#define N_OSQP_STATUS {max(names) + 1}",
            f"static const char *const OSQP_STATUS_NAMES[N_OSQP_STATUS] = {{{table}}};"]


def _general_rows_lines(lay: dict[str, Any]) -> list[str]:
    """The general rows' constants of ``<name>_config.h`` (MC 0 without them)."""
    n_jx, n0 = int(np.asarray(lay["jx_pos"]).size), int(np.asarray(lay["state_rows0"]).size)
    return [f"#define MC {lay['mc']}", f"#define N_JX {n_jx}", f"#define N_STATE_ROWS0 {n0}",
            f"static const int JX_POS[N_JX > 0 ? N_JX : 1] = {_ints(lay['jx_pos'])};",
            f"static const int JX_SRC[N_JX > 0 ? N_JX : 1] = {_ints(lay['jx_src'])};",
            f"static const int G_ROWS[MC > 0 ? HORIZON * MC : 1] = {_ints(lay['g_rows'])};",
            f"static const int T_ROWS[MC > 0 ? MC : 1] = {_ints(lay['t_rows'])};",
            f"static const int STATE_ROWS0[N_STATE_ROWS0 > 0 ? N_STATE_ROWS0 : 1] = {_ints(lay['state_rows0'])};"]


def _api_header(name: str, nx: int, lay: dict[str, Any], version: str) -> str:
    up = name.upper()
    nu, N = lay["nu"], lay["horizon"]
    return f"""/* {name}.h: the exported linearised MPC ({version}).

   {name}_mem *m = {name}_create();        (all memory; NULL when out of memory)
   {name}_info info; double u[{up}_NU];
   int err = {name}_step(m, x, t, u, &info);  (x: {up}_NX states, t: s; u: torques to hold over [t, t + dt))
   err != 0: bad input (NULL pointer, non-finite state, t not finite or before the last step's): nothing
   was done, info.message (and {name}_last_message(m)) says why. err == 0: info.status is {up}_SOLVED,
   {up}_SOLVED_INEXACT, or {up}_FAILED_FALLBACK / {up}_INFEASIBLE_FALLBACK with u the next input of the
   shifted previous plan (info.failures counts them).
   {name}_reset(m) forgets the plan and the failure count; {name}_free(m) frees everything.
   No step allocates memory. The mems of one library share OSQP's workspace (a step swaps it): step
   them from one thread. */
""" + api_declarations(name, nx, nu, N, 'ADMM iterations of the step (both solves, if two)')


