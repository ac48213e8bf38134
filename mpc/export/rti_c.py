"""The RTI controller as C: :func:`export_rti` writes a folder that builds a library without Python.

The folder holds

- ``<name>_fn_<function>.c`` / ``.h`` (and ``<name>_functions.h``, which includes the headers):
  CasADi's generated code of the RTI's Functions, one file each
  (:func:`mpc.backends.rti.build_functions`: the fused steps, fresh and shifted, with and without
  inputs clamped, the preparation Functions, one active-set Riccati pass, the condensed QP and its
  rollout or the sparse QP with its KKT check, the replan); the reference is evaluated inside them
  from the same expression as in Python; with a drive (``input_delay``, ``actuator_time_constant``,
  ``torque_rate_limit``) also the prediction over the delay and the cold start's commands in flight and last
  command (:func:`.drive_c.dead_time_function`, :func:`.drive_c.cold_start_function`, the LMPC export's too);
- ``<name>.c``: the hand-written step mirroring :mod:`mpc.backends.skeleton` and :mod:`mpc.backends.rti.driver`
  (:func:`step_text`: ``rti_step.c.in`` of this package, the memory and the skeleton's step, with
  ``rti_solve.c.in``, RTIBackend's solve and keep, ``qp_step.c.in``, the bounded QPs, and ``loop_step.c.in``,
  the loop form, at their marks), with ``<name>_config.h`` (the constants of this controller) and
  ``<name>_slots.h`` (the table of the generated Functions);
- ``<name>.h``: the API (``<name>_create`` / ``_step`` / ``_step_disturbance`` / ``_reset`` / ``_free``);
- ``<name>_plant.c`` / ``.h`` and ``main.c``: the closed loop against an RK4 plant of the same robot
  (the example, not part of the library);
- ``Makefile`` and ``CMakeLists.txt`` (a static and a shared library, the example), and
  ``export.json`` (sizes, format version and the library's version string, read by
  :class:`mpc.export.CompiledController`).

The fused steps (``whole`` / ``whole_shifted``, most steps, and the clamped ``whole_clamped[_shifted]``) and
the active-set pass (``resolve``) are exported in loop form where :func:`mpc.export.loop_c.uncovered` allows (a
tracking problem without a drive, path constraints or open model parameters; soft state bounds included): loops
over stages calling small per-stage kernels (``loop_step.c.in``, included into the step at its loop mark)
compute the same outputs in the same layouts (an unclamped step's QP data, the preparations' outputs, too), and
those Functions and the preparations are not generated. Kept as CasADi Functions: the bounded QPs, the replan,
the reference, the drive's; and every Function of a configuration the loop form does not cover (obstacles and
other path constraints, wheel-speed rows, path following, a drive's states, a torque-rate limit).

The sparse QP (path constraints active) is condensed onto the inputs and slacks
(:mod:`mpc.backends.rti.sparse_qp`, which the Python RTI solves with DAQP where it is small; under
``bounded_qp="sparse"`` Python takes a CasADi conic plugin); that QP and the input-bounded QP condensed onto the
inputs (DAQP in Python) are solved in the step's C by primal active-set methods, the sparse one, where its
primal method does not end optimal, by Goldfarb and Idnani's dual one (the same optima: the QPs are strictly convex).
"""

from __future__ import annotations

import hashlib
import json
import re
import tempfile
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from models.actuation import Drive

from ..actuation import DeadTime
from ..backends.rti import (
    CLAMPED_QP_DATA,
    FUSED_OUTPUTS,
    PREP_OUTPUTS,
    RTI_KKT_TOL,
    RTIBackend,
    build_functions,
)
from ..backends.rti.sparse_qp import sparse_qp_functions
from ..backends.skeleton import WARM_START_JITTER
from .c_text import c_array, c_double
from .drive_c import DRIVE_C, cold_start_function, dead_time_function, drive_lines, drive_of
from .loop_c import LOOP_KERNELS, LOOP_REPLACES, loop_form, uncovered

#: Version of the folder's layout and of the C API (export.json's "format"; the binding refuses another).
EXPORT_FORMAT = 1
#: Status codes of the C API, in the order of their values (0, 1, ...); the names of mpc.Status.
C_STATUSES = ("SOLVED", "SOLVED_INEXACT", "FAILED_FALLBACK", "INFEASIBLE_FALLBACK")
#: Error codes a C call returns (0: no error).
C_ERRORS = {"ERR_NULL": -1, "ERR_STATE": -2, "ERR_TIME": -3, "ERR_DISTURBANCE": -4}
#: The RTI options an export knows how to carry out; another option is refused by name.
EXPORTED_OPTIONS = ("bounded_qp", "qp_solver", "max_qp_iter", "active_set_iter", "codegen", "reuse_jacobians",
                    "reuse_drift", "reinit_distance")
#: RK4 substeps per sample of the example's plant.
PLANT_SUBSTEPS = 4
#: Flags the folder's Makefile and CMakeLists.txt build with.
C_FLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror")
#: CasADi's generated code declares every Function with one calling convention, whose parameters
#: a Function may not use: that one warning is switched off in the generated file (nowhere else).
_GENERATED_PREAMBLE = ('/* CasADi-generated code: one calling convention for every Function, whose parameters\n'
                       '   a Function may leave unused (the only warning switched off, here only). */\n'
                       '#if defined(__GNUC__)\n#pragma GCC diagnostic ignored "-Wunused-parameter"\n#endif\n')

C_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,40}$")
# slot name -> attribute of RTIFunctions
_SLOTS = ("whole", "whole_clamped", "whole_shifted", "whole_clamped_shifted", "prep", "prep_shifted", "resolve",
          "condense", "rollout", "replan", "horizon_reference",
          "sparse_condense", "sparse_rollout", "dead_time", "cold_start")


def _refuse_unexportable(controller: Any) -> RTIBackend:
    """The controller's RTI backend, or a ValueError naming what the export cannot carry out."""
    backend = getattr(controller, "backend", None)
    if not isinstance(backend, RTIBackend):
        raise ValueError(f"export_c exports NonlinearMPC(..., solver='rti'); this controller's backend is "
                         f"{type(backend).__name__} (solver {getattr(controller, 'solver', None)!r})")
    kind = type(controller.problem).__name__
    if kind not in ("TrackingProblem", "PathFollowingProblem"):
        raise ValueError(f"export_c exports the tracking and the path-following problems; this controller's is "
                         f"{kind}")
    # (a subclass's own options, the path-following problem's weights and table, are built into its problem)
    own = set(type(backend).options) - set(RTIBackend.options)
    unknown = sorted(set(backend.values) - set(EXPORTED_OPTIONS) - own)
    if unknown:
        raise ValueError(f"export_c cannot export the RTI option(s) {unknown}: the C step carries out only "
                         f"{EXPORTED_OPTIONS}")
    if getattr(controller, "on_failure", "fallback") != "fallback":
        raise ValueError(f"export_c: on_failure={controller.on_failure!r} is not exported (the C step always "
                         "falls back and reports it; mpc.CompiledController(folder, on_failure='raise') raises)")
    # (the drive: input_delay, actuator_time_constant and torque_rate_limit are all carried out)
    if not len(controller.problem.angle_indices) and kind == "TrackingProblem":
        raise ValueError("export_c: a model without angle states is not exported (the angle branch is built in)")
    return backend


def renamed_function(f: ca.Function, name: str) -> ca.Function:
    """``f`` under another name: an SX Function re-traced with common-subexpression elimination (the same
    operations on the same operands, each computed once: the same numbers, a third of the code), an MX one
    (the sparse QP) wrapped."""
    if f.is_a("SXFunction"):
        args = f.sx_in()
        return ca.Function(name, args, f.call(args), f.name_in(), f.name_out(), {"cse": True})
    mx = [ca.MX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    return ca.Function(name, mx, f.call(mx), f.name_in(), f.name_out())


def export_rti(controller: Any, folder: str | Path, name: str = "wmr_rti", wrapped: bool = False) -> Path:
    """Write the C export of ``controller`` (a ``NonlinearMPC(..., solver="rti")``) into ``folder``.

    Parameters
    ----------
    controller : NonlinearMPC
        With solver "rti"; a configuration the C step cannot carry out is refused (ValueError naming it).
    folder : str or Path
        Created if needed; the export's files are overwritten, nothing else is touched.
    name : str
        Prefix of the C symbols and files (a C identifier).
    wrapped : bool
        True: this RTI step alone, without the example (what :func:`mpc.export.path_c.export_path` wraps for
        a ``PathFollowingMPC(..., solver="rti")``, which is exported by it, not here).

    Returns
    -------
    Path
        The folder.
    """
    if not isinstance(name, str) or not C_NAME.match(name):
        raise ValueError(f"name={name!r}: expected a C identifier of at most 41 characters")
    backend = _refuse_unexportable(controller)
    problem = controller.problem
    if type(problem).__name__ == "PathFollowingProblem" and not wrapped:
        raise ValueError("export_rti: a path-following controller is exported with its own step around the RTI's: "
                         "PathFollowingMPC.export_c(folder) (mpc.export.export_path)")
    fns = build_functions(problem, {**backend.values, "codegen": False}, backend.options)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    present = {key: getattr(fns, key) for key in _SLOTS[:11] if getattr(fns, key) is not None}
    n_rows = 0
    if fns.condense is None:  # path constraints (or bounded_qp="sparse"): the sparse QP, condensed
        present["sparse_condense"], present["sparse_rollout"], n_rows = sparse_qp_of(fns, problem.s_bound)
    drive = drive_of(controller)
    if drive is not None:
        present.update(dead_time=dead_time_function(problem, drive), cold_start=cold_start_function(problem))
    loop_lines = ["#define HAS_LOOP 0"]
    if uncovered(controller) is None:  # the fused steps and the pass in loop form, not the fused Functions
        loop = loop_form(controller, fns)
        present = {key: f for key, f in present.items() if key not in LOOP_REPLACES}
        present.update(loop.kernels)
        loop_lines = loop.config
    renamed = {key: renamed_function(f, f"{name}_{key}") for key, f in present.items()}
    sources = [f"{name}.c"]
    for key, f in renamed.items():  # one file per Function: a parallel build, and no 5 MB file for the compiler
        generate_c(folder, f"{name}_fn_{key}", [f])
        sources.append(f"{name}_fn_{key}.c")
    (folder / f"{name}_functions.h").write_text(
        f"/* {name}_functions.h: the generated Functions (written by mpc.export). */\n"
        + "".join(f'#include "{name}_fn_{key}.h"\n' for key in renamed))

    ms = fns.transcription
    lay = ms.layout
    template = step_text()
    # the version: a digest of everything the library is built from (the Functions, the step, the constants)
    digest = hashlib.sha256()
    for key in sorted(renamed):
        digest.update(renamed[key].serialize().encode())
    digest.update(template.encode())
    digest.update(_config_header(name, backend, problem, fns, present, "", n_rows, drive).encode())
    digest.update("\n".join(loop_lines).encode())
    version = f"wmr_mpc-rti-c format {EXPORT_FORMAT} {digest.hexdigest()[:16]}"
    config = _config_header(name, backend, problem, fns, present, version, n_rows, drive) + "\n".join(loop_lines) + "\n"
    (folder / f"{name}_config.h").write_text(config)
    (folder / f"{name}_slots.h").write_text(_slots_header(name, renamed))
    (folder / f"{name}.h").write_text(_api_header(name, problem.nx_robot, lay, version))
    (folder / f"{name}.c").write_text(template.replace("@name@", name).replace("@NAME@", name.upper()))
    if not wrapped:
        write_example(folder, name, controller)
    write_build_files(folder, name, sources, "RTI controller")
    manifest = {"format": EXPORT_FORMAT, "controller_name": "nmpc-rti-c", "name": name, "version": version,
                "nx": problem.nx_robot, "nu": lay.nu,
                "horizon": lay.N, "dt": problem.config.dt, "sources": sources,
                "statuses": list(C_STATUSES), "errors": C_ERRORS,
                "model": type(problem.model).__name__, "state_labels": list(problem.model.state_labels),
                "angle_indices": [int(i) for i in problem.angle_indices],
                "torque_limit": [float(v) for v in problem.torque_limit],
                "bounded_qp": "condensed" if "condense" in present else "sparse",
                "input_delay": float(problem.config.input_delay),
                "torque_rate_limit": None if problem.actuator.rate_limit is None else
                [float(v) for v in problem.actuator.rate_limit],
                "actuator_time_constant": None if problem.actuator.time_constant is None else
                [float(v) for v in problem.actuator.time_constant]}
    (folder / "export.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return folder


def sparse_qp_of(fns: Any, s_bound: np.ndarray) -> tuple[ca.Function, ca.Function, int]:
    """The C step's sparse QP condensed onto the inputs and slacks: ``(condense, rollout, n_rows)`` of
    :func:`mpc.backends.rti.sparse_qp.sparse_qp_functions`. The controller's own (``fns.condense_path`` /
    ``rollout_path``, which the Python RTI solves with DAQP) where it has them, else built here; both without
    common-subexpression elimination, which :func:`renamed_function` applies when it re-traces them (the same
    Function as one built with it, in a third of the time)."""
    if fns.condense_path is None or fns.rollout_path is None:
        return sparse_qp_functions(fns.transcription, s_bound, fns.H_sp, fns.A_sp, fns.gains_size, cse=False)
    lay = fns.transcription.layout
    nz = lay.N * (lay.nu + lay.nslack)
    # (the controller builds them where some path row has a finite side: C is n_rows x nz, n_rows >= 1)
    n_rows, rest = divmod(fns.condense_path.numel_out(fns.condense_path.index_out("C")), nz)
    if rest or n_rows != fns.condense_path.numel_out(fns.condense_path.index_out("d")):
        raise AssertionError(f"sparse QP: C of {fns.condense_path.size_out('C')} is not the path rows' over "
                             f"{nz} variables")
    return fns.condense_path, fns.rollout_path, n_rows


def step_text() -> str:
    """The text of ``<name>.c`` before its names are put in: ``rti_step.c.in`` (the memory, the skeleton's step)
    with the step's other C texts of this package at their marks: ``loop_step.c.in`` (the loop form) at
    ``@loop@``, ``qp_step.c.in`` (the bounded QPs' solvers) at ``@qp@``, ``rti_solve.c.in`` (RTIBackend.solve
    and keep) at ``@solve@``, and the drive's C (:data:`.drive_c.DRIVE_C`) at ``@drive@``."""
    texts = resources.files("mpc.export")
    return (texts.joinpath("rti_step.c.in").read_text()
            .replace("@loop@", texts.joinpath("loop_step.c.in").read_text())
            .replace("@qp@", texts.joinpath("qp_step.c.in").read_text())
            .replace("@solve@", texts.joinpath("rti_solve.c.in").read_text())
            .replace("@drive@", DRIVE_C))


def _drive_lines(drive: DeadTime | None, problem: Any, rate: Any) -> list[str]:
    """The drive's constants of ``<name>_config.h``: :func:`.drive_c.drive_lines` (the LMPC export's too), after
    the RTI's rate constants (``rate`` the RTI's :class:`mpc.backends.rti.riccati.RateClamp`, or None): the last
    command's place in the prediction state and the bound on a scaled input's change, which the active-set codes
    use; without a drive (so without a rate limit) ``RATE_STEP``, which the step's message reads, is zero."""
    if rate is None:
        lines = ["#define LAST_INDEX 0", "static const double RATE_BOUND[1] = {0.0};"]
    else:
        lines = [f"#define LAST_INDEX {int(rate.last[0])}",
                 f"static const double RATE_BOUND[NU] = {c_array(rate.bound)};"]
    if drive is None:
        lines.append("static const double RATE_STEP[1] = {0.0};")
    return [*lines, *drive_lines(problem, drive)]


def _config_header(name: str, backend: RTIBackend, problem: Any, fns: Any, present: dict, version: str,
                   n_rows: int, drive: DeadTime | None = None) -> str:
    ms = fns.transcription
    lay = ms.layout
    v = backend.values
    limit = problem.torque_limit
    uniform = bool(np.all(limit == limit[0]))
    angles = [int(i) for i in problem.angle_indices]
    drift = np.asarray(fns.drift_index, dtype=int)
    lines = [f"/* {name}_config.h: the constants of this export (written by mpc.export). */",
             f"#define {name.upper()}_VERSION {json.dumps(version)}",
             f"#define NX {lay.nx}", f"#define NU {lay.nu}",
             f"#define HORIZON {lay.N}", f"#define NW {lay.nw}",
             f"#define STAGE {lay.stage}", f"#define NG {ms.lbg.size}",
             f"#define NNZ_A {fns.A_sp.nnz()}", f"#define NNZ_H {fns.H_sp.nnz()}",
             f"#define N_REF {fns.prep.nnz_out(PREP_OUTPUTS.index('reference'))}",
             f"#define N_ANGLES {len(angles)}",
             f"static const int ANGLE_INDEX[{max(len(angles), 1)}] = {c_array(angles, 'int')};",
             f"static const double U_SCALE[NU] = {c_array(problem.u_scale)};",
             f"static const double S_BOUND[NU] = {{{', '.join(c_double(b) for b in problem.s_bound)}}};",
             f"static const double TORQUE_LIMIT[NU] = {{{', '.join(c_double(b) for b in limit)}}};",
             f"#define UNIFORM_LIMIT {int(uniform)}", f"#define BOUNDED {int(bool(np.any(np.isfinite(limit))))}",
             f"#define DT {c_double(problem.config.dt)}", f"#define WARM_START_JITTER {c_double(WARM_START_JITTER)}",
             f"#define REINIT_DISTANCE {c_double(v['reinit_distance'])}",
             f"#define REUSE_DRIFT {c_double(v['reuse_drift'])}",
             f"#define REUSE {int(bool(v['reuse_jacobians']))}",
             f"#define ACTIVE_SET_ITER {int(v['active_set_iter'])}", f"#define MAX_QP_ITER {int(v['max_qp_iter'])}",
             f"#define RTI_KKT_TOL {c_double(RTI_KKT_TOL)}",
             f"#define HAS_CLAMPED {int(fns.resolve is not None)}",
             f"#define HAS_CONDENSE {int('condense' in present)}",
             f"#define N_DRIFT_INDEX {drift.size}",
             f"static const int DRIFT_INDEX[{max(drift.size, 1)}] = {c_array(drift, 'int')};",
             f"#define DRIFT_MAXLEN {max(lay.N - 1, 1)}",
             f"#define SQ_N {lay.N * (lay.nu + lay.nslack)}", f"#define SQ_M {n_rows}",
             *_drive_lines(drive, problem, fns.rate)]
    for i, out in enumerate(FUSED_OUTPUTS):
        lines.append(f"#define FO_{out.upper()} {i}")
    lines.append(f"#define FO_PATH_EXCESS {len(FUSED_OUTPUTS)}")
    for i, out in enumerate(CLAMPED_QP_DATA):
        lines.append(f"#define FO_CL_{out.upper()} {len(FUSED_OUTPUTS) + 1 + i}")
    for i, out in enumerate(PREP_OUTPUTS):
        lines.append(f"#define PO_{out.upper()} {i}")
    return "\n".join(lines) + "\n"


def _slots_header(name: str, renamed: dict[str, ca.Function]) -> str:
    lines = [f"/* {name}_slots.h: the generated Functions the step calls (written by mpc.export). */"]
    for i, key in enumerate(renamed):
        lines.append(f"#define SLOT_{key.upper()} {i}")
    for key in (*_SLOTS, *LOOP_KERNELS):
        if key not in renamed:
            lines.append(f"#define SLOT_{key.upper()} (-1)")
    lines.append(f"#define N_SLOTS {len(renamed)}")
    lines.append(f"#define MAX_OUT {max(f.n_out() for f in renamed.values())}")
    for i, f in enumerate(renamed.values()):
        lines.append(f"static const int OUT_SIZE_{i}[] = {c_array([f.nnz_out(k) for k in range(f.n_out())], 'int')};")
    rows = []
    for i, f in enumerate(renamed.values()):
        n = f.name()
        rows.append(f"    {{{n}, {n}_work, {n}_checkout, {n}_release, {n}_incref, {n}_decref, {f.n_in()}, "
                    f"{f.n_out()}, OUT_SIZE_{i}}}")
    lines.append("static const slot_def SLOTS[N_SLOTS] = {\n" + ",\n".join(rows) + "\n};")
    return "\n".join(lines) + "\n"


def api_declarations(name: str, nx: int, nu: int, horizon: int, iterations: str) -> str:
    """The part of an exported controller's header after its opening comment, the same for every export:
    the sizes, statuses and error codes, the info struct (``iterations`` the comment on its iteration
    count) and the API's functions."""
    up = name.upper()
    statuses = "\n".join(f"#define {up}_{s} {i}" for i, s in enumerate(C_STATUSES))
    errors = "\n".join(f"#define {up}_{k} ({v})" for k, v in C_ERRORS.items())
    return f"""#ifndef {up}_H
#define {up}_H

#ifdef __cplusplus
extern "C" {{
#endif

#define {up}_NX {nx}
#define {up}_NU {nu}
#define {up}_HORIZON {horizon}

{statuses}

{errors}

typedef struct {name}_mem {name}_mem;

typedef struct {{
    int status;                                  /* {up}_SOLVED, ... (valid when the call returned 0) */
    int iterations;                              /* {iterations} */
    int failures;                                /* failed steps since create / reset */
    int error;                                   /* the call's return code */
    double cost;                                 /* the QP's cost (NaN on a fallback) */
    double t;                                    /* the step's time */
    double x_pred[({up}_HORIZON + 1) * {up}_NX]; /* predicted states, row k = stage k, the measurement's angle branch */
    double u_pred[{up}_HORIZON * {up}_NU];       /* predicted torques, row k = stage k (N m) */
    char message[256];
}} {name}_info;

{name}_mem *{name}_create(void);
int {name}_step({name}_mem *mem, const double *x, double t, double *u, {name}_info *info);
int {name}_step_disturbance({name}_mem *mem, const double *x, double t, const double *disturbance, double *u,
                         {name}_info *info);
int {name}_reset({name}_mem *mem);
void {name}_free({name}_mem *mem);
const char *{name}_version(void);
const char *{name}_last_message(const {name}_mem *mem);

#ifdef __cplusplus
}}
#endif

#endif
"""


def _api_header(name: str, nx_robot: int, lay: Any, version: str) -> str:
    up = name.upper()
    return f"""/* {name}.h: the exported RTI controller ({version}).

   {name}_mem *m = {name}_create();        (all memory; NULL when out of memory)
   {name}_info info; double u[{up}_NU];
   int err = {name}_step(m, x, t, u, &info);  (x: {up}_NX states, t: s; u: torques to hold over [t, t + dt))
   err != 0: bad input (NULL pointer, non-finite state, t not finite or before the last step's): nothing
   was done, info.message (and {name}_last_message(m)) says why. err == 0: info.status is {up}_SOLVED, or
   {up}_FAILED_FALLBACK with u the next input of the shifted previous plan (info.failures counts them).
   {name}_reset(m) forgets the plan and the failure count; {name}_free(m) frees everything.
   No step allocates memory. One mem per thread. */
""" + api_declarations(name, nx_robot, lay.nu, lay.N, 'QP iterations (Riccati passes, active-set iterations)')


def write_example(folder: Path, name: str, controller: Any) -> None:
    """``<name>_plant.c`` (RK4 plant and the reference state, generated) and ``main.c`` (the closed loop), the
    plant driven by the controller's drive (:func:`example_drive`)."""
    from .example import main_source, plant_functions  # (the C text of the example)

    problem = controller.problem
    model, dt = problem.model, problem.config.dt
    drive = example_drive(problem)
    t = ca.SX.sym("t")
    X_ref, _ = problem.horizon_reference(t)
    # the robot's reference state (a lag's augmented reference also holds the torque after it)
    generate_c(folder, f"{name}_plant", [*plant_functions(name, model, dt, PLANT_SUBSTEPS, drive),
                                        ca.Function(f"{name}_reference", [t], [X_ref[:model.nx, 0]], ["t"],
                                                    ["x_ref"])])
    i, j = model.position_indices
    (folder / "main.c").write_text(main_source(name, int(i), int(j), int(model.heading_index), float(dt), drive))


def example_drive(problem: Any) -> Drive | None:
    """The example plant's :class:`models.actuation.Drive`: the controller's input delay and actuator time
    constant (None without either). Its torque-rate limit is the controller's to keep, as in a scenario whose
    drive does not slew (``drive_slews=False``, the default): the plant applies what is commanded."""
    config, act = problem.config, problem.actuator
    if not (config.input_delay > 0 or act.time_constant is not None):
        return None
    return Drive(problem.model.nu, config.dt, input_delay=config.input_delay,
                 actuator_time_constant=act.time_constant)


def generate_c(folder: Path, stem: str, functions: list[ca.Function]) -> None:
    """CasADi's code of ``functions`` as ``stem.c`` and ``stem.h`` in ``folder`` (its internal names prefixed
    with ``stem``; the one warning of CasADi's calling convention switched off in the .c)."""
    gen = ca.CodeGenerator(f"{stem}.c", {"with_header": True, "prefix": f"{stem}_"})
    for f in functions:
        gen.add(f)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        gen.generate(tmp + "/")
        text = (Path(tmp) / f"{stem}.c").read_text()
        (folder / f"{stem}.c").write_text(_GENERATED_PREAMBLE + text)
        (folder / f"{stem}.h").write_text((Path(tmp) / f"{stem}.h").read_text())


def write_build_files(folder: Path, name: str, sources: list[str], title: str,
                      includes: tuple[str, ...] = ()) -> None:
    """The export's ``Makefile`` and ``CMakeLists.txt``: a static and a shared library of ``sources`` and the
    example ``<name>_main``; ``title`` names the controller in their first line, ``includes`` are the
    folders (relative to ``folder``) of headers the sources need beside their own."""
    flags = " ".join(C_FLAGS)
    objects = " ".join(f[:-2] + ".o" for f in sources)
    include_line = f"INCLUDES = {' '.join(f'-I{d}' for d in includes)}\n" if includes else ""
    include_flags = " $(INCLUDES)" if includes else ""
    cmake_includes = f"include_directories({' '.join(includes)})\n" if includes else ""
    (folder / "Makefile").write_text(f"""# lib{name}.a, lib{name}.so and the example {name}_main (by mpc.export).
CC ?= cc
CFLAGS ?= {flags}
{include_line}OBJ = {objects}

all: lib{name}.a lib{name}.so {name}_main

%.o: %.c
\t$(CC) $(CFLAGS){include_flags} -fPIC -c $< -o $@

lib{name}.a: $(OBJ)
\t$(AR) rcs $@ $(OBJ)

lib{name}.so: $(OBJ)
\t$(CC) -shared -o $@ $(OBJ) -lm

{name}_main: main.o {name}_plant.o lib{name}.a
\t$(CC) -o $@ main.o {name}_plant.o lib{name}.a -lm

clean:
\trm -f $(OBJ) main.o {name}_plant.o lib{name}.a lib{name}.so {name}_main

.PHONY: all clean
""")
    (folder / "CMakeLists.txt").write_text(f"""# The exported {title} {name} (written by mpc.export).
cmake_minimum_required(VERSION 3.10)
project({name} C)
set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
add_compile_options(-O2 -Wall -Wextra -Werror)
{cmake_includes}add_library({name}_objects OBJECT {" ".join(sources)})
add_library({name}_static STATIC $<TARGET_OBJECTS:{name}_objects>)
add_library({name}_shared SHARED $<TARGET_OBJECTS:{name}_objects>)
set_target_properties({name}_static {name}_shared PROPERTIES OUTPUT_NAME {name})
target_link_libraries({name}_shared m)
add_executable({name}_main main.c {name}_plant.c)
target_link_libraries({name}_main {name}_static m)
""")
