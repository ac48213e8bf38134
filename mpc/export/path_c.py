"""The path-following MPC as C: :func:`export_path` writes the folder of a ``PathFollowingMPC(..., solver="rti")``.

Its RTI is the RTI of the tracking export on a :class:`mpc.path_problem.PathFollowingProblem` (the progress s
and s' as the last two states, s'' as the last input; the path's table a CasADi interpolant, which the
generated code carries): :func:`mpc.export.rti_c.export_rti` writes it under the name ``<name>_rti``. Around
it the folder holds

- ``<name>.c`` (``path_step.c.in`` of this package): ``PathFollowingMPC._step`` in C: the progress carried
  from step to step, the heading moved by 2 pi k next to the plan's, and on the first step (or one that is not
  the next sample) the initial plan: the output point projected on the path
  (:func:`models.path_projection.project_on_path`: its grid of points as a table, its Newton steps on the
  path's spline), the path driven at the projected speed (:func:`models.path_dynamics.path_dynamics`), seeded
  as the plan of the sample before;
- ``<name>_table.c`` / ``.h``: the path's table (:func:`mpc.path_problem.path_table_rows`' interpolant: its rows
  and slopes, and its grid), once: CasADi writes an interpolant's data into each generated file of a Function
  that looks it up (six of the RTI's), :func:`share_tables` moves those arrays here and points the files at it
  (route_follow, N = 20: 59 MB of C -> 17 MB);
- ``<name>_path.c`` / ``.h``: the generated Functions of that (the output point, the path's jet and tangent
  angle, the path dynamics), ``<name>_path_config.h``: the constants and the grid;
- ``<name>.h``: the API of the tracking export (the robot's sizes: ``x`` the robot's state, ``u`` its
  torques, ``info`` its predicted states and torques) and ``<name>_progress(mem, progress)``, the (s, s') the
  next step starts from;
- ``<name>_plant.c`` and ``main.c``: the example's closed loop from the path's start (its "final position
  error" is the distance to the path's start point: the example's reference is that point);
- the build files and ``export.json`` (``"progress": true``: :class:`mpc.export.CompiledController` then has a
  ``progress``).
"""

from __future__ import annotations

import hashlib
import json
import re
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from models.path_dynamics import path_dynamics
from models.path_projection import NEWTON_STEPS, PROJECTION_GRID_STEP

from ..backends.skeleton import WARM_START_JITTER
from .rti_c import (
    C_NAME,
    EXPORT_FORMAT,
    PLANT_SUBSTEPS,
    api_declarations,
    c_array,
    c_double,
    export_rti,
    generate_c,
    write_build_files,
)

__all__ = ["SHARED_TABLE_MIN", "export_path", "share_tables"]

#: Entries of a generated constant array from which :func:`share_tables` moves it into the table file.
SHARED_TABLE_MIN = 1000
#: A constant array of CasADi's generated code: ``static const casadi_real casadi_cK[n] = {...};``.
_CONSTANT_ARRAY = re.compile(r"static const casadi_real (casadi_c\d+)\[(\d+)\] = \s*\{([^}]*)\};\n")


def export_path(controller: Any, folder: str | Path, name: str = "wmr_mpcc") -> Path:
    """Write the C export of ``controller`` (a ``PathFollowingMPC(..., solver="rti")``) into ``folder``
    (``PathFollowingMPC.export_c``); see the module docstring. The RTI step inside is
    :func:`mpc.export.export_rti`'s (which refuses, by name, what the C step cannot carry out).
    """
    from .example import main_source, plant_functions  # (the C text of the example)

    if type(getattr(controller, "problem", None)).__name__ != "PathFollowingProblem":
        raise ValueError(f"export_path exports PathFollowingMPC(..., solver='rti'); got {type(controller).__name__} "
                         "(a tracking RTI: NonlinearMPC.export_c, mpc.export.export_rti)")
    if not isinstance(name, str) or not C_NAME.match(name) or len(name) > 37:
        raise ValueError(f"name={name!r}: expected a C identifier of at most 37 characters (the RTI step inside "
                         "is <name>_rti)")
    folder = Path(folder)
    core = f"{name}_rti"
    export_rti(controller, folder, name=core, wrapped=True)
    manifest = json.loads((folder / "export.json").read_text())
    model, path, problem = controller.model, controller.path, controller.problem
    n, N, dt = model.nx, problem.config.horizon, problem.config.dt
    functions = _path_functions(name, controller)
    generate_c(folder, f"{name}_path", functions)
    table = share_tables(folder, f"{name}_table", [f for f in manifest["sources"] if f != f"{core}.c"])
    template = resources.files("mpc.export").joinpath("path_step.c.in").read_text()
    config = _path_config(name, controller, manifest["version"])
    digest = hashlib.sha256(manifest["version"].encode())
    for f in functions:
        digest.update(f.serialize().encode())
    digest.update(template.encode())
    digest.update(config.encode())
    version = f"wmr_mpc-mpcc-c format {EXPORT_FORMAT} {digest.hexdigest()[:16]}"
    (folder / f"{name}_path_config.h").write_text(config.replace("@VERSION@", json.dumps(version)))
    (folder / f"{name}.c").write_text(template.replace("@core@", core).replace("@name@", name)
                                      .replace("@NAME@", name.upper()))
    (folder / f"{name}.h").write_text(_api_header(name, n, model.nu, N, version))
    # the example: the robot's RK4 plant, and the path's start (driven at rest) as the reference
    t = ca.SX.sym("t")
    jet = ca.DM.zeros(model.flat_order + 1)
    jet[1] = 1e-4
    start = path_dynamics(path, model)(jet)[0]
    generate_c(folder, f"{name}_plant", [*plant_functions(name, model, dt, PLANT_SUBSTEPS),
                                        ca.Function(f"{name}_reference", [t], [start + 0 * t], ["t"], ["x_ref"])])
    i, j = model.position_indices
    (folder / "main.c").write_text(main_source(name, int(i), int(j), int(model.heading_index), float(dt)))
    sources = [*manifest["sources"], f"{name}.c", f"{name}_path.c", *table]
    write_build_files(folder, name, sources, "path-following controller (MPCC)")
    limit = np.asarray(problem.torque_limit[:model.nu], dtype=float)
    manifest.update({"controller_name": "mpcc-rti-c", "name": name, "version": version, "nx": n, "nu": model.nu,
                     "sources": sources, "core": core, "progress": True,
                     "state_labels": list(model.state_labels),
                     "torque_limit": [float(v) for v in limit], "path_length": float(path.length),
                     "path_closed": bool(path.closed)})
    (folder / "export.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return folder


def share_tables(folder: Path, stem: str, generated: list[str]) -> list[str]:
    """Write each constant array of at least :data:`SHARED_TABLE_MIN` entries that the ``generated`` files
    (CasADi's code, in ``folder``) hold once, into ``stem.c`` (``const double <stem>_<k>[n]``, the numbers
    as Python writes them: the same doubles, CasADi writes 17 digits) and ``stem.h`` (their declarations), and
    point the files at it (their array's definition replaced by the header and ``#define casadi_cK
    <stem>_<k>``). Returns ``[stem.c]``, or ``[]`` where no file holds such an array (nothing written).
    """
    shared: dict[str, tuple[str, int, np.ndarray]] = {}  # the array's text -> (its symbol, size, values)

    def redirect(match: re.Match) -> str:
        local, size, body = match.group(1), int(match.group(2)), match.group(3)
        if body not in shared:
            values = np.array([float(v) for v in body.split(",")]) if size >= SHARED_TABLE_MIN else None
            if values is None or values.size != size or not np.all(np.isfinite(values)):
                return match.group(0)  # (a small array, or one with a literal c_array does not write)
            shared[body] = (f"{stem}_{len(shared)}", size, values)
        symbol = shared[body][0]
        return f'#include "{stem}.h"\n#undef {local}\n#define {local} {symbol}\n'

    for source in generated:
        (folder / source).write_text(_CONSTANT_ARRAY.sub(redirect, (folder / source).read_text()))
    if not shared:
        return []
    declarations = [f"extern const double {symbol}[{size}];" for symbol, size, _ in shared.values()]
    (folder / f"{stem}.h").write_text(
        f"/* {stem}.h: the constant arrays of the generated Functions, once (written by mpc.export). */\n"
        f"#ifndef {stem.upper()}_H\n#define {stem.upper()}_H\n" + "\n".join(declarations) + "\n#endif\n")
    definitions = [f"const double {symbol}[{size}] = {{\n"
                   + ",\n".join(c_array(values[k:k + 8])[1:-1] for k in range(0, size, 8)) + "};"
                   for symbol, size, values in shared.values()]
    (folder / f"{stem}.c").write_text(f'/* {stem}.c: the path\'s table (written by mpc.export). */\n'
                                      f'#include "{stem}.h"\n' + "\n".join(definitions) + "\n")
    return [f"{stem}.c"]


def _path_functions(name: str, controller: Any) -> list[ca.Function]:
    """The Functions of the initial plan, with the operations of PathFollowingMPC._initial_plan and
    project_on_path: the output state, the path's jet [p, p', p''] (vectorised, columns first), its tangent
    angle, and the path dynamics jet -> (state, torque)."""
    model, path = controller.model, controller.path
    x, s = ca.SX.sym("x", model.nx), ca.SX.sym("s")
    along = path_dynamics(path, model)
    q = ca.SX.sym("q", along.size1_in(0))
    state, torque = along(q)
    return [ca.Function(f"{name}_path_output", [x], [model.output_from_state(x)], ["x"], ["out"]),
            ca.Function(f"{name}_path_jet", [s], [ca.vec(path.derivatives(2)(s))], ["s"], ["D"]),
            ca.Function(f"{name}_path_tangent", [s], [path.tangent_angle(s)], ["s"], ["theta"]),
            ca.Function(f"{name}_path_along", [q], [state, torque], ["jet"], ["x", "u"])]


def _path_config(name: str, controller: Any, core_version: str) -> str:
    """``<name>_path_config.h``: sizes, indices, the projection's grid (its arc lengths and points, as
    project_on_path builds them) and the layout's constants (``@VERSION@`` left for the version string)."""
    model, path, problem = controller.model, controller.path, controller.problem
    lay = controller.backend.transcription.layout
    xi, si = controller.backend.transcription.xi, controller.backend.transcription.si
    if not all((xi[k] == k * lay.stage + np.arange(lay.nx)).all() for k in range(lay.N + 1)) or \
            not all((si[k] == k * lay.stage + lay.nx + np.arange(lay.nu)).all() for k in range(lay.N)):
        raise ValueError("export_c: the path-following step expects the stage-wise layout [x_k, u_k] of the "
                         "multiple shooting; this transcription's differs")
    L = path.length
    grid = np.linspace(0.0, L, max(int(np.ceil(L / PROJECTION_GRID_STEP)), 2) + 1)  # (project_on_path's)
    positions = np.asarray(path.position.map(grid.size)(grid.reshape(1, -1))).T
    speed = [k for k, label in enumerate(model.state_labels) if label == "v"]
    lines = [f"/* {name}_path_config.h: the constants of the path-following step (written by mpc.export). */",
             f"#define {name.upper()}_PATH_VERSION @VERSION@", f"/* the RTI step: {core_version} */",
             f"#define P_NX {model.nx}", f"#define P_NU {model.nu}", f"#define P_HORIZON {lay.N}",
             f"#define CORE_NX {lay.nx}", f"#define CORE_NU {lay.nu}", f"#define P_NW {lay.nw}",
             f"#define P_STAGE {lay.stage}", f"#define P_DT {c_double(problem.config.dt)}",
             f"#define P_JITTER {c_double(WARM_START_JITTER)}", f"#define JET_N {model.flat_order + 1}",
             f"#define HEADING {int(model.heading_index)}", f"#define POS_I {int(model.position_indices[0])}",
             f"#define POS_J {int(model.position_indices[1])}", f"#define SPEED_INDEX {speed[0] if speed else -1}",
             f"#define PATH_CLOSED {int(bool(path.closed))}", f"#define PATH_LENGTH {c_double(L)}",
             f"#define NEWTON_STEPS {NEWTON_STEPS}", f"#define GRID_N {grid.size}",
             f"#define GRID_H {c_double(grid[1] - grid[0])}",
             f"static const double CORE_U_SCALE[CORE_NU] = {c_array(problem.u_scale)};",
             f"static const double GRID_S[GRID_N] = {c_array(grid)};",
             f"static const double GRID_XY[2 * GRID_N] = {c_array(positions)};"]
    return "\n".join(lines) + "\n"


def _api_header(name: str, nx: int, nu: int, horizon: int, version: str) -> str:
    up = name.upper()
    declarations = api_declarations(name, nx, nu, horizon, "QP iterations of the RTI step").replace(
        f"const char *{name}_last_message",
        f"int {name}_progress(const {name}_mem *mem, double *progress);\nconst char *{name}_last_message")
    return f"""/* {name}.h: the exported path-following controller, MPCC ({version}).

   {name}_mem *m = {name}_create();        (all memory; NULL when out of memory)
   {name}_info info; double u[{up}_NU];
   int err = {name}_step(m, x, t, u, &info);  (x: the robot's {up}_NX states, t: s; u: torques over [t, t + dt))
   The progress along the path is the controller's own state: the first step (after create / reset, or a
   step that is not the next sample) projects the robot on the path. {name}_progress(m, p) writes (s, s'),
   where the next step starts along the path (returns 1 before a first step).
   err != 0: bad input (NULL pointer, non-finite state, t not finite or before the last step's): nothing
   was done, info.message (and {name}_last_message(m)) says why. err == 0: info.status is {up}_SOLVED, or
   {up}_FAILED_FALLBACK with u the next input of the shifted previous plan (info.failures counts them).
   No step allocates memory. One mem per thread. */
""" + declarations
