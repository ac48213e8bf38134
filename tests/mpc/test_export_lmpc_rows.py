"""The LinearMPC's C export with general rows (an obstacle, the wheel-speed limit) and with the drive (dead time,
actuator lag, torque-rate limit): the compiled closed loop equals the Python LMPC's (torques to 1e-9 N m, the
same statuses and failure counts), on a run where the feature changes the torques (a rate limit also with a
fractional dead time and a lag); a step allocates nothing. (What is still refused: test_export_lmpc.py.)

Each export is compiled once per module at a short horizon, at -O0 (test_export_lmpc.exported).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from experiments.scenarios import SCENARIOS, run_scenario
from mpc import CompiledController, LinearMPC

from .export_harness import compile_with_step_included, count_allocations
from .test_export_lmpc import HORIZON, exported

#: case: (scenario, the config's changes, the changes that switch the feature off, duration in s). The obstacle
#: is passed after 7.6 s; 12 rad/s is below the offset start's wheel speeds.
CASES = {
    "obstacle": ("obstacle", {}, {"constraints": ()}, 9.0),
    "wheel_speed_limit": ("offset", {"wheel_speed_limit": 12.0}, {"wheel_speed_limit": np.inf}, 4.0),
    "delay": ("delay", {}, {"input_delay": 0.0}, 4.0),
    "actuator_lag": ("actuator_lag", {}, {"actuator_time_constant": None}, 4.0),
    "rate_limit": ("rate_limit", {}, {"torque_rate_limit": None}, 4.0),
    "rate_limit_delay_lag": ("rate_limit", {"input_delay": 0.05, "actuator_time_constant": 0.066},
                             {"torque_rate_limit": None}, 4.0),
}


def _controller(case: str, switched_off: bool = False) -> LinearMPC:
    scenario, changes, off, _ = CASES[case]
    s = SCENARIOS[scenario]
    config = dataclasses.replace(s.mpc_config(), horizon=HORIZON, **{**changes, **(off if switched_off else {})})
    return LinearMPC(s.controller_model(), s.path(), config)


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, tuple[LinearMPC, Path]]:
    return exported(tmp_path_factory.mktemp("lmpc_rows"), {case: _controller(case) for case in CASES})


@pytest.mark.parametrize("case", list(CASES))
def test_the_compiled_closed_loop_equals_the_python_lmpc_where_the_feature_acts(exports, case):
    ctrl, folder = exports[case]
    scenario = SCENARIOS[CASES[case][0]]
    duration = CASES[case][3]
    ctrl.reset()
    py = run_scenario(scenario, ctrl, duration=duration)
    c = run_scenario(scenario, CompiledController(folder), duration=duration)
    u_py, u_c = np.asarray(py.u_command), np.asarray(c.u_command)
    assert np.abs(u_c - u_py).max() <= 1e-9
    assert list(c.status) == list(py.status)
    assert c.failures == py.failures
    without = run_scenario(scenario, _controller(case, switched_off=True), duration=duration)
    assert np.abs(np.asarray(without.u_command) - u_py).max() > 1e-3  # (the feature changes the torques)


@pytest.mark.parametrize("case", ["rate_limit", "rate_limit_delay_lag"])
def test_the_torque_rate_limit_holds_in_the_compiled_loop(exports, case):
    """The commands sent change by at most torque_rate_limit dt a sample, and the limit is reached."""
    ctrl, folder = exports[case]
    scenario = SCENARIOS["rate_limit"]
    c = run_scenario(scenario, CompiledController(folder), duration=4.0)
    step = np.asarray(ctrl.config.torque_rate_limit) * ctrl.config.dt
    change = np.abs(np.diff(np.asarray(c.u_command), axis=0))
    assert np.all(change <= step * (1 + 1e-9))
    assert np.sum(change >= step * (1 - 1e-9)) >= 5


def test_the_kidnapped_robot_near_an_obstacle_is_solved_along_the_rollout_as_in_python(exports):
    """0.9 m off the path: the general rows are linearised along the rollout of the shifted plan in both."""
    ctrl, folder = exports["obstacle"]
    ctrl.reset()
    compiled = CompiledController(folder)
    x = np.array([0.7, -0.5, 2.0, 0.0, 0.0])
    rollout = 0
    for k in range(20):
        t = k * ctrl.config.dt
        a, b = ctrl.step(x, t), compiled.step(x, t)
        assert np.abs(a.u - b.u).max() <= 1e-9 and a.status == b.status
        rollout += "rollout" in a.message and "rollout" in b.message
        x = np.asarray(ctrl.problem.F(x, a.u)).ravel()
    assert rollout >= 5


@pytest.mark.parametrize("case", ["obstacle", "delay", "actuator_lag", "rate_limit"])
def test_no_step_allocates_memory(exports, tmp_path, case):
    _, folder = exports[case]
    created, calls, solved = count_allocations(folder, tmp_path / "count")
    assert created > 0
    assert calls == 0
    assert solved > 900


@pytest.mark.parametrize("case", ["actuator_lag", "rate_limit_delay_lag"])
def test_the_example_with_the_step_included_compiles_without_a_warning_with_a_drive(exports, tmp_path, case):
    """main.c, whose plant has the drive (its own NX and NU), with ctl.c included in place of ctl.h, at -O1."""
    _, folder = exports[case]
    assert "#define NX CTL_NX" in (folder / "main.c").read_text()  # (the example's drive)
    done = compile_with_step_included(folder, "-O1", tmp_path / "unity.o")
    assert done.returncode == 0 and "warning" not in done.stderr, done.stderr
