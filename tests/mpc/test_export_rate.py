"""The torque-rate limit through the C export (mpc.export): the last command carried in the C memory (a state
of the prediction), the active-set passes' rate codes (+-2) and bounds, the rate rows of the condensed sparse
QP and the skeleton's hold of the first input. The compiled closed loop equals the Python RTI's, reset forgets
the last command as Python's does, the C fallback QP has the optimum of Python's osqp and of a second method,
and a rate-limited step allocates nothing.

Each export is compiled once per module at a short horizon and at -O0 (as in test_export.py).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from experiments import start_state
from experiments.scenarios import SCENARIOS, run_scenario
from models.integrate import discrete_map
from mpc import CompiledController, NonlinearMPC
from mpc.export import build_export

from .export_harness import assert_same_closed_loop, count_allocations, export_scenarios

HORIZON = 3
DURATION = 3.0  # s: the offset start's transient, where the rate limit holds the torques
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")
DT = 0.033
#: name -> (scenario, what it changes): the issue's rate limit (unbounded torques: codes +-2 alone), with a
#: delay, and the car with torque bounds and a rate limit (codes +-1 and +-2).
CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "rate_limit": ("rate_limit", {}),
    "delay_and_rate": ("rate_limit", {"input_delay": 2 * DT}),
    "car_rate": ("car_saturation", {"torque_rate_limit": (0.02, 0.004)}),
}
#: The diff drive with torque bounds and the rate limit (the fallback QP's test).
RATE_AND_BOUNDS: tuple[str, dict[str, Any]] = ("rate_limit", {"torque_limit": 1e-3})


def _scenario(case: str):
    name, change = CASES[case] if case in CASES else RATE_AND_BOUNDS
    return dataclasses.replace(SCENARIOS[name], **change)


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, tuple[NonlinearMPC, Any, Path]]:
    return export_scenarios(tmp_path_factory.mktemp("rate_exports"), {case: _scenario(case) for case in CASES},
                            HORIZON, FLAGS)


@pytest.mark.parametrize("case", list(CASES))
def test_the_compiled_closed_loop_with_a_rate_limit_equals_the_python_rti(exports, case):
    ctrl, scenario, folder = exports[case]
    py = assert_same_closed_loop(ctrl, scenario, folder, DURATION)
    # the limit matters: the torques move by r dt in some samples, and a controller without it commands others
    step = np.asarray(scenario.mpc_config().torque_rate_limit, dtype=float) * DT
    moves = np.abs(np.diff(np.asarray(py.u_command), axis=0))
    assert (moves <= step + 1e-12).all() and (moves >= step * (1 - 1e-9)).any()
    free = NonlinearMPC(scenario.controller_model(), scenario.path(),
                        dataclasses.replace(scenario.mpc_config(), horizon=HORIZON, torque_rate_limit=None),
                        solver="rti")
    other = run_scenario(scenario, free, duration=DURATION)
    assert np.abs(np.asarray(other.u_command) - np.asarray(py.u_command)).max() > 1e-5


def test_the_manifest_carries_the_rate_limit(exports):
    ctrl, _, folder = exports["car_rate"]
    manifest = json.loads((folder / "export.json").read_text())
    assert manifest["torque_rate_limit"] == pytest.approx([0.02, 0.004])
    assert manifest["nx"] == ctrl.model.nx < ctrl.problem.actuator.nx  # (the last command is internal)


@pytest.mark.parametrize("case", ["rate_limit", "delay_and_rate"])
def test_reset_forgets_the_last_command_as_python_does(exports, case):
    """Steps, a reset, steps from another state: the same torques and plans (a reset that kept the last
    command would hold the first input against it), with a disturbance estimate."""
    ctrl, scenario, folder = exports[case]
    compiled = CompiledController(folder)
    model, reference = scenario.controller_model(), scenario.path()
    plant = discrete_map(model, DT, "rk4", 4)
    d = np.array([2e-4, -1e-4])
    starts = [(start_state(model, reference, offset, t0), t0) for offset, t0 in
              (((0.02, -0.02, 0.05), 1.0), ((-0.01, 0.01, -0.03), 1.0 + 8 * DT))]
    rounds = []
    for x0, t0 in starts:
        ctrl.reset()
        compiled.reset()
        x, us = x0, []
        for k in range(8):
            a, b = (c.step(x, t0 + k * DT, disturbance=d) for c in (ctrl, compiled))
            assert np.abs(a.u - b.u).max() <= 1e-9 and a.status == b.status
            assert np.abs(a.x_pred - b.x_pred).max() <= 1e-9
            us.append(a.u)
            x = np.asarray(plant(x, a.u + d)).ravel()
        rounds.append(np.array(us))
    # the reset matters: continuing warm from the first round's last command holds other torques
    compiled.reset()
    x = starts[0][0]
    for k in range(8):
        x = np.asarray(plant(x, compiled.step(x, starts[0][1] + k * DT, disturbance=d).u + d)).ravel()
    kept = compiled.step(starts[1][0], starts[1][1], disturbance=d)
    assert np.abs(kept.u - rounds[1][0]).max() > 1e-7


def test_the_c_fallback_qp_has_the_optimum_of_osqp_and_of_an_exact_active_set_method(tmp_path):
    """With active_set_iter = 0 every step with a bound active goes to the sparse QP: Python's osqp (its
    tolerance, 1e-9), CasADi's qrqp (an exact active-set method) and the C step's condensed active-set method
    solve the same strictly convex QP, rate rows and torque bounds active."""
    scenario = _scenario("rate_and_bounds")  # (RATE_AND_BOUNDS)
    config = dataclasses.replace(scenario.mpc_config(), horizon=HORIZON)
    model, reference = scenario.controller_model(), scenario.path()
    osqp, qrqp = (NonlinearMPC(model, reference, config, solver="rti", options={"active_set_iter": 0, **o})
                  for o in ({}, {"qp_solver": "qrqp"}))
    folder = osqp.export_c(tmp_path / "qp", name="ctl")
    build_export(folder, FLAGS)
    compiled = CompiledController(folder)
    plant = discrete_map(model, DT, "rk4", 4)
    x = start_state(model, reference, (0.05, -0.05, 0.2), 0.0)
    step = float(np.asarray(config.torque_rate_limit).max()) * DT
    qp_steps = on_rate = 0
    for k in range(60):
        ro, rq, rc = (c.step(x, k * DT) for c in (osqp, qrqp, compiled))
        assert ro.status.ok and rq.status.ok and rc.status.ok
        if "sparse QP" in rc.message:
            qp_steps += 1
            assert np.abs(rc.u_pred - rq.u_pred).max() <= 1e-12
            assert np.abs(rc.u_pred - ro.u_pred).max() <= 1e-8
            on_rate += bool((np.abs(np.diff(rc.u_pred, axis=0)) >= step * (1 - 1e-9)).any())
        x = np.asarray(plant(x, rc.u)).ravel()
    assert qp_steps >= 30 and on_rate >= 5


def test_no_rate_limited_step_allocates_memory(exports, tmp_path):
    _, _, folder = exports["car_rate"]
    created, calls, solved = count_allocations(folder, tmp_path / "count")
    assert created > 0  # the counter sees create's allocations
    assert calls == 0
    # (the harness's loop from the offset start, its own RK4 plant: a few steps' sparse QPs end at the iteration
    # limit, degenerate rate rows, where the Python RTI's osqp fails too; their fallback allocates nothing)
    assert solved >= 990
