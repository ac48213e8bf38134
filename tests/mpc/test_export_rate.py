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

from .export_harness import count_allocations

HORIZON = 3
DURATION = 3.0  # s: the offset start's transient, where the rate limit holds the torques
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")
DT = 0.033
#: name -> (scenario, what it changes): the issue's rate limit (unbounded torques: codes +-2 alone), with a
#: delay, with torque bounds too (codes +-1 and +-2) and the car with both.
CASES = {
    "rate_limit": ("rate_limit", {}),
    "delay_and_rate": ("rate_limit", {"input_delay": 2 * DT}),
    "rate_and_bounds": ("rate_limit", {"torque_limit": 1e-3}),
    "car_rate": ("car_saturation", {"torque_rate_limit": (0.05, 0.02)}),
}


def _scenario(case: str):
    name, change = CASES[case]
    return dataclasses.replace(SCENARIOS[name], **change)


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, tuple[NonlinearMPC, Any, Path]]:
    root = tmp_path_factory.mktemp("rate_exports")
    out = {}
    for case in CASES:
        scenario = _scenario(case)
        config = dataclasses.replace(scenario.mpc_config(), horizon=HORIZON)
        ctrl = NonlinearMPC(scenario.controller_model(), scenario.path(), config, solver="rti")
        folder = ctrl.export_c(root / case, name="ctl")
        build_export(folder, FLAGS)
        out[case] = (ctrl, scenario, folder)
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_the_compiled_closed_loop_with_a_rate_limit_equals_the_python_rti(exports, case):
    ctrl, scenario, folder = exports[case]
    py = run_scenario(scenario, ctrl, duration=DURATION)
    c = run_scenario(scenario, CompiledController(folder), duration=DURATION)
    assert np.abs(np.asarray(c.u_command) - np.asarray(py.u_command)).max() <= 1e-9
    assert list(c.status) == list(py.status)
    assert c.failures == py.failures
