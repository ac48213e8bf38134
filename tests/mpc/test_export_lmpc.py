"""The LinearMPC exported as C (mpc.export.export_lmpc): the compiled closed loop equals the Python LMPC's
(torques to 1e-9 N m, statuses, failure counts), the solve along the rollout and the fallback too, instances
of one library stay independent, a step allocates nothing, bad input at the C API is an error code.

Each export is compiled once per module at a short horizon, at -O0 (the numbers do not depend on the
optimisation level: no fast-math, and -std=c99 contracts no multiply-add).
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from experiments import start_state
from experiments.scenarios import SCENARIOS, run_scenario
from mpc import CompiledController, LinearMPC
from mpc.export import build_export, export_lmpc

from .export_harness import compile_with_step_included, count_allocations

HORIZON = 3
DURATION = 4.0
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")
SCENARIO_NAMES = ("offset", "saturation", "car_offset")


def _controller(name: str, **options) -> LinearMPC:
    s = SCENARIOS[name]
    config = dataclasses.replace(s.mpc_config(), horizon=HORIZON)
    return LinearMPC(s.controller_model(), s.path(), config, options=options)


def exported(root: Path, controllers: dict[str, LinearMPC]) -> dict[str, tuple[LinearMPC, Path]]:
    """Each controller exported (as ``ctl``) into ``root / key`` and built with FLAGS: key -> (controller, folder)."""
    out = {}
    for key, ctrl in controllers.items():
        folder = ctrl.export_c(root / key, name="ctl")
        build_export(folder, FLAGS)
        out[key] = (ctrl, folder)
    return out


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, tuple[LinearMPC, Path]]:
    return exported(tmp_path_factory.mktemp("lmpc_exports"), {name: _controller(name) for name in SCENARIO_NAMES})


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_the_compiled_closed_loop_equals_the_python_lmpc(exports, name):
    ctrl, folder = exports[name]
    scenario = SCENARIOS[name]
    py = run_scenario(scenario, ctrl, duration=DURATION)
    compiled = CompiledController(folder)
    assert compiled.name == "lmpc-c"
    c = run_scenario(scenario, compiled, duration=DURATION)
    assert np.abs(np.asarray(c.u_command) - np.asarray(py.u_command)).max() <= 1e-9
    assert list(c.status) == list(py.status)
    assert c.failures == py.failures
    if name == "saturation":  # the bound is active
        limit = np.asarray(scenario.mpc_config().resolved(scenario.controller_model()).torque_limit)
        assert np.any(np.isclose(np.abs(np.asarray(py.u_command)), limit, rtol=1e-9))


def test_soft_state_bounds_on_the_heading_follow_the_reference_branch_as_in_python(tmp_path):
    """Soft bounds on y, the heading and v (the heading's rows moved into the reference's unwrapped branch)."""
    s = SCENARIOS["offset"]
    lower = np.array([-np.inf, -np.inf, -1.0, -np.inf, -np.inf])
    upper = np.array([np.inf, 0.35, 7.0, 0.5, np.inf])
    config = dataclasses.replace(s.mpc_config(), horizon=HORIZON, state_lower=lower, state_upper=upper,
                                 soft_penalty=1e4)
    ctrl = LinearMPC(s.controller_model(), s.path(), config)
    folder = ctrl.export_c(tmp_path / "soft", name="ctl")
    build_export(folder, FLAGS)
    py = run_scenario(s, ctrl, duration=DURATION)
    c = run_scenario(s, CompiledController(folder), duration=DURATION)
    assert np.abs(np.asarray(c.u_command) - np.asarray(py.u_command)).max() <= 1e-9
    assert list(c.status) == list(py.status) and c.failures == py.failures
    free = run_scenario(s, _controller("offset"), duration=DURATION)  # (the bounds change the torques)
    assert np.abs(np.asarray(free.u_command) - np.asarray(py.u_command)).max() > 1e-3


def test_a_kidnapped_robot_is_solved_along_the_rollout_as_in_python_and_instances_are_independent(exports):
    """0.9 m off the path (beyond max_state_error): both solve along the rollout of the shifted plan. A second
    instance of the same library, stepped in between on another state, changes nothing (OSQP's workspace
    is swapped), and a reset one equals a fresh one."""
    ctrl, folder = exports["offset"]
    ctrl.reset()
    first, second = CompiledController(folder), CompiledController(folder)
    other = _controller("offset")
    x = np.array([0.7, -0.5, 2.0, 0.0, 0.0])
    rollout = 0
    for k in range(30):
        t = k * ctrl.config.dt
        a, b = ctrl.step(x, t), first.step(x, t)
        c, d = other.step(x + 0.01, t), second.step(x + 0.01, t)
        assert np.abs(a.u - b.u).max() <= 1e-9 and a.status == b.status
        assert np.abs(c.u - d.u).max() <= 1e-9 and c.status == d.status
        rollout += "rollout" in a.message and "rollout" in b.message
        x = np.asarray(ctrl.problem.F(x, a.u)).ravel()
    assert rollout >= 10
    ctrl.reset()
    first.reset()
    x = np.array([0.05, -0.05, 0.2, 0.0, 0.0])
    for k in range(5):
        a, b = ctrl.step(x, k * ctrl.config.dt), first.step(x, k * ctrl.config.dt)
        assert np.abs(a.u - b.u).max() <= 1e-12


@pytest.mark.parametrize("name", ["saturation", "car_offset"])
def test_a_disturbance_estimate_moves_the_bounds_as_in_python(exports, name):
    """step(x, t, disturbance=d): the plan holds u + d inside the moved bounds (offset-free tracking)."""
    ctrl, folder = exports[name]
    compiled = CompiledController(folder)
    ctrl.reset()
    scenario = SCENARIOS[name]
    model = scenario.controller_model()
    x = start_state(model, scenario.path(), (0.05, -0.05, 0.2))
    limit = np.asarray(ctrl.problem.torque_limit)
    d = 0.3 * (limit if np.all(np.isfinite(limit)) else np.full(model.nu, 1e-3))
    for k in range(30):
        t = k * ctrl.config.dt
        a, b = ctrl.step(x, t, disturbance=d), compiled.step(x, t, disturbance=d)
        assert np.abs(a.u - b.u).max() <= 1e-9 and a.status == b.status
        x = np.asarray(ctrl.problem.F(x, a.u + d)).ravel()  # (the plant feels u + d)


def test_a_failed_step_falls_back_like_the_python_lmpc(exports):
    ctrl, folder = exports["offset"]
    compiled = CompiledController(folder)
    ctrl.reset()
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    for k in range(3):
        a, b = ctrl.step(x, k * 0.033), compiled.step(x, k * 0.033)
        assert np.abs(a.u - b.u).max() <= 1e-12
    bad = np.array([1e200, -1e200, 0.0, 0.0, 0.0])
    a, b = ctrl.step(bad, 3 * 0.033), compiled.step(bad, 3 * 0.033)
    assert a.status == b.status and not a.status.ok
    assert a.failures == b.failures == compiled.failures == 1
    assert np.abs(a.u - b.u).max() <= 1e-12
    compiled.reset()
    assert compiled.failures == 0


def _api(folder: Path):
    lib = ctypes.CDLL(str(folder / "libctl.so"))
    lib.ctl_create.restype = ctypes.c_void_p
    lib.ctl_step.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p, ctypes.c_void_p]
    lib.ctl_last_message.argtypes = [ctypes.c_void_p]
    lib.ctl_last_message.restype = ctypes.c_char_p
    lib.ctl_free.argtypes = [ctypes.c_void_p]
    return lib


def test_bad_input_at_the_c_api_is_an_error_code_with_a_message(exports, tmp_path):
    _, folder = exports["offset"]
    manifest = json.loads((folder / "export.json").read_text())
    lib = _api(folder)
    mem = lib.ctl_create()
    x, u = np.zeros(5), np.zeros(2)
    info = ctypes.create_string_buffer(8192)  # larger than ctl_info
    errors = manifest["errors"]
    assert lib.ctl_step(None, x.ctypes.data, 0.0, u.ctypes.data, info) == errors["ERR_NULL"]
    assert lib.ctl_step(mem, None, 0.0, u.ctypes.data, info) == errors["ERR_NULL"]
    assert lib.ctl_step(mem, x.ctypes.data, 0.0, u.ctypes.data, None) == errors["ERR_NULL"]
    assert b"NULL" in lib.ctl_last_message(mem)
    x[2] = math.nan
    assert lib.ctl_step(mem, x.ctypes.data, 0.0, u.ctypes.data, info) == errors["ERR_STATE"]
    assert b"x[2]" in lib.ctl_last_message(mem)
    x[2] = 0.0
    assert lib.ctl_step(mem, x.ctypes.data, math.nan, u.ctypes.data, info) == errors["ERR_TIME"]
    assert lib.ctl_step(mem, x.ctypes.data, 1.0, u.ctypes.data, info) == 0
    assert lib.ctl_step(mem, x.ctypes.data, 0.5, u.ctypes.data, info) == errors["ERR_TIME"]
    assert b"before the previous step" in lib.ctl_last_message(mem)
    lib.ctl_free(mem)
    lib.ctl_free(None)
    compiled = CompiledController(folder)
    with pytest.raises(ValueError, match="disturbance"):
        compiled.step(np.zeros(5), 0.0, disturbance=np.array([math.nan, 0.0]))
    other = tmp_path / "other"
    shutil.copytree(folder, other)
    (other / "export.json").write_text(json.dumps({**manifest, "version": "wmr_mpc-lmpc-c format 1 0000"}))
    with pytest.raises(ValueError, match="library version"):
        CompiledController(other)


def test_export_refuses_what_it_cannot_carry_out(exports, tmp_path):
    from mpc import MPCConfig, NonlinearMPC

    s = SCENARIOS["offset"]
    with pytest.raises(ValueError, match="LinearMPC"):
        export_lmpc(NonlinearMPC(s.controller_model(), s.path(), MPCConfig(horizon=2), solver="rti"), tmp_path)
    with pytest.raises(ValueError, match="polish"):
        _controller("offset", polish=True).export_c(tmp_path)
    ctrl, _ = exports["offset"]
    ctrl.on_failure = "raise"
    try:
        with pytest.raises(ValueError, match="on_failure"):
            ctrl.export_c(tmp_path)
    finally:
        ctrl.on_failure = "fallback"
    with pytest.raises(ValueError, match="C identifier"):
        ctrl.export_c(tmp_path, name="no-dash")


def test_no_step_allocates_memory(exports, tmp_path):
    _, folder = exports["saturation"]
    created, calls, solved = count_allocations(folder, tmp_path / "count")
    assert created > 0
    assert calls == 0
    assert solved > 900  # (OSQP's max_iter steps are SOLVED_INEXACT)


def test_the_example_builds_with_its_makefile_and_runs(exports):
    _, folder = exports["offset"]
    subprocess.run(["make", "CFLAGS=" + " ".join(FLAGS)], cwd=folder, check=True, capture_output=True)
    assert (folder / "libctl.a").exists() and (folder / "libctl.so").exists()
    out = subprocess.run([str(folder / "ctl_main"), "300"], capture_output=True, text=True, check=True).stdout
    assert "median" in out and "p95" in out and "failures: 0" in out
    assert float(out.split("final position error:")[1].split()[0]) < 1e-2


def test_the_step_is_its_c_texts_joined_at_their_marks(exports):
    """The step's C texts (mpc/export/lmpc_*.c.in) are each under the house's 600 lines, and the written step
    holds each one whole (its names put in), with no mark left."""
    from importlib import resources

    _, folder = exports["offset"]
    step = (folder / "ctl.c").read_text()
    assert "@" not in step
    texts = resources.files("mpc.export")
    pieces = {key: texts.joinpath(f"lmpc_{key}.c.in").read_text() for key in ("step", "solve", "rollout")}
    for key, text in pieces.items():
        assert text.count("\n") < 600, key
        for part in re.split(r"@(?:solve|rollout|drive)@", text):  # (each text's runs between its marks)
            assert part.replace("@name@", "ctl").replace("@NAME@", "CTL") in step, key


@pytest.mark.parametrize("level", ["-O1", "-O3"])
def test_the_example_with_the_step_included_compiles_without_a_warning_at(exports, tmp_path, level):
    """main.c with ctl.c included in place of ctl.h at -O1 and -O3, where GCC's -Wformat-truncation looks at
    the step's messages (with a drive: test_export_lmpc_rows.py)."""
    _, folder = exports["car_offset"]
    done = compile_with_step_included(folder, level, tmp_path / "unity.o")
    assert done.returncode == 0 and "warning" not in done.stderr, done.stderr


def test_the_registry_names_the_compiled_lmpc_lmpc_c():
    """(Built through the registry by tests/experiments/test_campaign_compiled.py.)"""
    from mpc.registry import CONTROLLERS, VARIANTS, ControllerSpec

    spec = ControllerSpec("lmpc", "lmpc-c")
    assert spec.compiled and VARIANTS["lmpc-c"] == spec and not ControllerSpec("lmpc").compiled
    assert "lmpc-c" in CONTROLLERS["lmpc"].solvers
    assert ControllerSpec("nmpc", "rti").with_solver("lmpc-c").solver == "rti"  # (not an NMPC solver)
