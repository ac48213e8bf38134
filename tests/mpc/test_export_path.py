"""The C export of the path-following MPC (MPCC, RTI; mpc.export.path_c): the binding's closed loop equals the
Python controller's (torques to 1e-9 N m, statuses, failures, the progress, the whole StepResult), through a
step that is not the next sample (the projection again) and a reset; no allocation in 1,000 steps; bad input
refused; the path's table once in the folder; the example builds and runs (make, CMake); the registry's
compiled MPCC (``mpcc`` / ``rti-c``) on route_follow and the car's export on car_route_follow give the
Python MPCC's torques.

The exports are of short horizons, built at -O0 (the registry's at -O2, in the private cache; CMake's at the
-O2 its CMakeLists.txt sets), the module's of a short path (the scenario routes' sizes are in the CHANGELOG).
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import re
import subprocess

import numpy as np
import pytest

from experiments.scenarios import SCENARIOS
from models import Plant, diff_drive, figure_eight, path_from_waypoints, time_optimal
from mpc import MPCConfig, NonlinearMPC
from mpc.export import CompiledController, build_export, export_path, export_rti
from mpc.export.path_c import SHARED_TABLE_MIN
from mpc.path_following import PathFollowingMPC
from mpc.path_problem import PATH_TABLE_OVERHANG
from mpc.registry import ControllerSpec

from .export_harness import assert_same_closed_loop, cmake_build, count_allocations

HORIZON = 4
LIMIT = 5e-3
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    path = path_from_waypoints([(0.0, 0.0), (0.4, 0.0), (0.4, 0.3)], smoothing=0.1, name="corner")
    model = diff_drive()
    ctrl = PathFollowingMPC(model, time_optimal(path, model, torque_limit=LIMIT),
                            MPCConfig(torque_limit=LIMIT, horizon=HORIZON), solver="rti")
    folder = ctrl.export_c(tmp_path_factory.mktemp("mpcc") / "ctl", name="ctl")
    build_export(folder, FLAGS)
    return ctrl, folder


def _start(model):
    return np.asarray(model.state_from_output([0.02, -0.03, 0.15, 0.05, 0.0])).ravel()


def test_the_compiled_loop_is_the_python_mpccs(exported):
    ctrl, folder = exported
    compiled = CompiledController(folder, model=ctrl.model)
    assert compiled.name == "mpcc-rti-c" and compiled.progress is None
    dt = ctrl.config.dt
    plant = Plant(ctrl.model, dt, "rk4", 4)
    x = _start(ctrl.model)
    ctrl.reset()
    clock, worst, steps = 0.0, 0.0, 0
    for k in range(90):
        if k == 40:
            clock += 2 * dt  # not the next sample: both project the robot on the path again
        if k == 65:
            along = ctrl.progress[0]
            ctrl.reset()
            compiled.reset()
            x = _start(ctrl.model)
        d = np.array([2e-4, -1e-4]) if 20 <= k < 30 else None  # an input-disturbance estimate
        py, c = ctrl.step(x, clock, d), compiled.step(x, clock, d)
        assert c.status == py.status and c.failures == py.failures and c.iterations == py.iterations
        worst = max(worst, float(np.abs(c.u - py.u).max()))
        assert np.abs(c.u_pred - py.u_pred).max() <= 1e-9
        assert np.abs(c.x_pred - py.x_pred).max() <= 1e-9
        assert c.cost == pytest.approx(py.cost, rel=1e-9, abs=1e-12)
        assert np.abs(compiled.progress - ctrl.progress).max() <= 1e-9
        steps += py.status.ok
        x = plant.step(x, py.u)
        clock += dt
    assert worst <= 1e-9
    assert steps == 90  # (every step solved: the comparison is not of fallbacks)
    assert along > 0.3  # it went round the corner (the progress is the arc length)


def test_no_allocation_in_a_thousand_steps(exported, tmp_path):
    _, folder = exported
    created, calls, solved = count_allocations(folder, tmp_path / "count")
    assert created > 0  # the counter sees create's allocations
    assert calls == 0
    assert solved > 0


def test_bad_input_is_refused_and_changes_nothing(exported):
    ctrl, folder = exported
    compiled = CompiledController(folder, model=ctrl.model)
    x = _start(ctrl.model)
    first = compiled.step(x, 0.0)
    with pytest.raises(ValueError, match="not finite"):
        compiled.step(np.r_[np.nan, x[1:]], ctrl.config.dt)
    with pytest.raises(ValueError, match="before the previous step"):
        compiled.step(x, -1.0)
    with pytest.raises(ValueError, match="disturbance"):
        compiled.step(x, ctrl.config.dt, disturbance=np.array([np.inf, 0.0]))
    again = compiled.step(x, ctrl.config.dt)  # the next sample of the first step, as if nothing came between
    ctrl.reset()
    ctrl.step(x, 0.0)
    assert np.abs(again.u - ctrl.step(x, ctrl.config.dt).u).max() <= 1e-9 and first.status.ok
    name = json.loads((folder / "export.json").read_text())["name"]
    step = getattr(ctypes.CDLL(str((folder / f"lib{name}.so").resolve())), f"{name}_step")
    step.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p, ctypes.c_void_p]
    assert step(None, None, ctypes.c_double(0.0), None, None) == -1  # ERR_NULL, no crash


def test_the_example_builds_and_runs(exported):
    _, folder = exported
    subprocess.run(["make", "ctl_main", "CFLAGS=" + " ".join(FLAGS)], cwd=folder, check=True, capture_output=True)
    out = subprocess.run([str(folder / "ctl_main"), "60"], capture_output=True, text=True, check=True).stdout
    assert "median" in out and "failures: 0" in out


def test_the_ipopt_mpcc_is_refused_by_name(exported, tmp_path):
    ctrl, _ = exported
    ipopt = PathFollowingMPC(ctrl.model, ctrl.path, MPCConfig(torque_limit=LIMIT, horizon=HORIZON), solver="ipopt")
    with pytest.raises(ValueError, match="solver='rti'"):
        ipopt.export_c(tmp_path / "ipopt")
    assert not (tmp_path / "ipopt" / "export.json").exists()


def test_each_export_function_refuses_the_other_controller_by_name(exported, tmp_path):
    ctrl, _ = exported
    with pytest.raises(ValueError, match="PathFollowingMPC.export_c"):
        export_rti(ctrl, tmp_path / "rti")
    tracking = NonlinearMPC(ctrl.model, figure_eight(), MPCConfig(horizon=HORIZON), solver="rti")
    with pytest.raises(ValueError, match="NonlinearMPC.export_c"):
        export_path(tracking, tmp_path / "path")
    with pytest.raises(ValueError, match="at most 37 characters"):
        ctrl.export_c(tmp_path / "long", name="x" * 38)
    assert not any(tmp_path.rglob("export.json"))


def test_the_export_builds_with_cmake_and_its_example_runs(exported):
    """The folder's CMakeLists.txt builds the libraries and the example (at -O2: the path's table in one file
    of its own, the generated Functions one file each)."""
    _, folder = exported
    assert cmake_build(folder)  # (cmake is on CI's PATH)
    build = folder / "cmake-build"
    assert (build / "libctl.a").exists() and (build / "libctl.so").exists()
    out = subprocess.run([str(build / "ctl_main"), "60"], capture_output=True, text=True, check=True).stdout
    assert "median" in out and "failures: 0" in out


def test_the_table_is_in_the_folder_once(exported):
    """The path's table is one pair of arrays in <name>_table.c (rows and slopes, and the integer grid of the
    lookup), the rows path_table_rows' (its slope bit for bit, its row at mid-sample), and every generated
    Function that looks the table up points at them: no other file holds a large array."""
    ctrl, folder = exported
    text = (folder / "ctl_table.c").read_text()
    values, grid = (np.array([float(v) for v in body.split(",")])
                    for body in re.findall(r"\] = \{\n(.*?)\};", text, re.S))
    rows = ctrl.problem.table_rows
    m = rows.numel_out(0)
    table = values.reshape(grid.size, 2 * m)
    assert np.array_equal(grid, np.arange(grid.size))
    lo, hi = -PATH_TABLE_OVERHANG, ctrl.path.length + PATH_TABLE_OVERHANG  # (an open path's table reaches beyond)
    h = (hi - lo) / (grid.size - 1)
    for k in (0, 17, grid.size // 2, grid.size - 2):
        s = lo + h * (k + 0.5)
        row, slope = (np.asarray(v).ravel() for v in rows(s))
        assert np.array_equal(table[k, m:], slope)
        assert np.abs(table[k, :m] + table[k, m:] * (s - (lo + h * k)) - row).max() <= 1e-12 * (1 + np.abs(row).max())
    pointing = [f.name for f in folder.glob("*.c") if '#include "ctl_table.h"' in f.read_text()]
    assert len(pointing) == 7  # the table's own file and the six Functions that look it up
    for f in folder.glob("*.c"):
        if f.name != "ctl_table.c":
            sizes = [int(n) for n in re.findall(r"static const casadi_real casadi_c\d+\[(\d+)\]", f.read_text())]
            assert max(sizes, default=0) < SHARED_TABLE_MIN, f.name


def _scenario_mpcc(name, **options):
    """The scenario's MPCC (RTI) at the tests' horizon, and the scenario."""
    scenario = SCENARIOS[name]
    config = dataclasses.replace(scenario.mpc_config(), horizon=HORIZON)
    return PathFollowingMPC(scenario.controller_model(), scenario.path(), config, solver="rti",
                            options=options), scenario


def test_the_registry_runs_route_follow_with_the_compiled_mpcc():
    """ControllerSpec("mpcc", "rti-c") is the MPCC exported and compiled (mpc.export.compile_controller, -O2);
    route_follow's closed loop with it gives the Python MPCC's torques and statuses."""
    python, scenario = _scenario_mpcc("route_follow")
    spec = ControllerSpec("mpcc", "rti-c")
    assert spec.compiled and spec.follows_path and not ControllerSpec("mpcc", "rti").compiled
    compiled = spec.build(scenario.controller_model(), scenario.path(), python.config)
    assert isinstance(compiled, CompiledController) and compiled.name == "mpcc-rti-c"
    record = assert_same_closed_loop(python, scenario, compiled, duration=1.5)
    assert all(status.ok for status in record.status)  # (solved steps compared, not fallbacks)


def test_the_car_mpccs_export_equals_the_python_mpcc(tmp_path):
    """car_route_follow: the car's MPCC exported (the steering bounds soft: the sparse QP condensed, solved by
    the C step's active set) gives the Python MPCC's torques. The Python RTI's QP is qrqp's here, solved to
    the end: HPIPM's ("auto") stops at a dual residual of 1e-8, 4e-5 N m from the exact optimum."""
    python, scenario = _scenario_mpcc("car_route_follow", qp_solver="qrqp")
    folder = python.export_c(tmp_path / "car", name="ctl")
    build_export(folder, FLAGS)
    record = assert_same_closed_loop(python, scenario, folder, duration=1.5)
    assert all(status.ok for status in record.status)
