"""The drive through the C export (mpc.export): a dead time (whole and fractional samples), an actuator lag
and both. The compiled closed loop equals the Python RTI's (whose skeleton keeps the commands in flight and
predicts over the delay with mpc.actuation.DeadTime), reset forgets the commands in flight as Python's does,
and a step with a delay allocates nothing (the torque-rate limit: test_export_rate.py; path following:
test_export_path.py).

Each export is compiled once per module at a short horizon and at -O0 (as in test_export.py).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from experiments import start_state
from experiments.scenarios import SCENARIOS, run_scenario
from models.integrate import discrete_map
from mpc import CompiledController, NonlinearMPC

from .export_harness import assert_same_closed_loop, count_allocations, export_scenarios

HORIZON = 3
DURATION = 2.0  # s: the offset start's transient, with the delayed / lagged drive
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")
DT = 0.033
#: name -> (scenario, the drive it declares): the issue's two, and both at once with a fractional delay
#: (the oldest command held over half a sample first, then the lag advanced over the two holds of a sample).
CASES = {
    "delay": ("delay", {}),
    "actuator_lag": ("actuator_lag", {}),
    "delay_and_lag": ("actuator_lag", {"input_delay": 1.5 * DT}),
}


def _scenario(case: str):
    name, drive = CASES[case]
    return dataclasses.replace(SCENARIOS[name], **drive)


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, tuple[NonlinearMPC, Any, Path]]:
    return export_scenarios(tmp_path_factory.mktemp("drive_exports"), {case: _scenario(case) for case in CASES},
                            HORIZON, FLAGS)


@pytest.mark.parametrize("case", list(CASES))
def test_the_compiled_closed_loop_with_a_drive_equals_the_python_rti(exports, case):
    ctrl, scenario, folder = exports[case]
    py = assert_same_closed_loop(ctrl, scenario, folder, DURATION)
    # the drive matters: a controller that ignores it commands other torques on the same plant
    blind = NonlinearMPC(scenario.controller_model(), scenario.path(),
                         dataclasses.replace(scenario.mpc_config(compensated=False), horizon=HORIZON), solver="rti")
    other = run_scenario(scenario, blind, duration=DURATION)
    assert np.abs(np.asarray(other.u_command) - np.asarray(py.u_command)).max() > 1e-6


def test_the_manifest_and_the_header_carry_the_robots_state_and_the_drive(exports):
    ctrl, _, folder = exports["delay_and_lag"]
    manifest = json.loads((folder / "export.json").read_text())
    assert manifest["nx"] == ctrl.model.nx < ctrl.problem.actuator.nx  # (the lag's torques are internal)
    assert manifest["input_delay"] == pytest.approx(1.5 * DT)
    assert manifest["actuator_time_constant"] == pytest.approx(list(ctrl.problem.actuator.time_constant))
    assert f"#define CTL_NX {ctrl.model.nx}" in (folder / "ctl.h").read_text()


def _round(controllers, x, t0, d, plant):
    """Eight closed-loop steps from ``x`` at ``t0`` stepping every controller; their torques, stage by stage."""
    out = []
    for k in range(8):
        results = [c.step(x, t0 + k * DT, disturbance=d) for c in controllers]
        out.append(results)
        x = np.asarray(plant(x, results[0].u + d)).ravel()
    return out


@pytest.mark.parametrize("case", ["delay", "delay_and_lag"])
def test_reset_forgets_the_commands_in_flight_as_python_does(exports, case):
    """Steps, a reset, steps from another state: the same torques and plans (a reset that kept the commands
    in flight or the lag's torque would predict another start state), with a disturbance estimate."""
    ctrl, scenario, folder = exports[case]
    compiled = CompiledController(folder)
    model, reference = scenario.controller_model(), scenario.path()
    plant = discrete_map(model, DT, "rk4", 4)
    d = np.array([2e-4, -1e-4])
    t_first, t_second = 1.0, 1.0 + 8 * DT
    starts = [start_state(model, reference, offset, t0) for offset, t0 in
              (((0.02, -0.02, 0.05), t_first), ((-0.01, 0.01, -0.03), t_second))]
    rounds = []
    for x, t0 in zip(starts, (t_first, t_second)):
        ctrl.reset()
        compiled.reset()
        steps = _round([ctrl, compiled], x, t0, d, plant)
        for a, b in steps:
            assert np.abs(a.u - b.u).max() <= 1e-9 and a.status == b.status
            assert np.abs(a.x_pred - b.x_pred).max() <= 1e-9
        rounds.append(np.array([a.u for a, _ in steps]))
    # the reset matters: without it the second round (a warm continuation with the first round's
    # commands in flight) commands other torques
    ctrl.reset()
    _round([ctrl], starts[0], t_first, d, plant)
    kept = np.array([a.u for a, in _round([ctrl], starts[1], t_second, d, plant)])
    assert np.abs(kept - rounds[1]).max() > 1e-7


def test_no_step_with_a_delay_allocates_memory(exports, tmp_path):
    _, _, folder = exports["delay_and_lag"]
    created, calls, solved = count_allocations(folder, tmp_path / "count")
    assert created > 0  # the counter sees create's allocations
    assert calls == 0
    assert solved == 1000


def test_the_example_of_an_export_with_a_drive_builds_and_runs(exports):
    """main.c with the drive's Functions (its plant acts at once: a run, not a check of the loop)."""
    _, _, folder = exports["delay_and_lag"]
    subprocess.run(["make", "ctl_main", "CFLAGS=" + " ".join(FLAGS)], cwd=folder, check=True, capture_output=True)
    out = subprocess.run([str(folder / "ctl_main"), "100"], capture_output=True, text=True, check=True).stdout
    assert "median" in out and "failures: 0" in out
    # the start's 7 cm offset is gone to a few tenths of a millimetre (the plant's missing drive leaves that)
    assert float(out.split("final position error:")[1].split()[0]) < 2e-3
