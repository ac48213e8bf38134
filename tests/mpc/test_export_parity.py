"""The compiled controllers fail as the Python ones do (issue 23's contract): on each failure class (a QP proven
infeasible, an iteration cap, data beyond double range, NaN in the QP data) the RTI's and the LMPC's C steps
report the Python step's status and failure count and fall back to its input and plan (to 1e-9); the LMPC's C
message, cut where it is longer than the info holds, ends "...".

The exports are built at a short horizon and -O0 through :func:`mpc.export.compile_controller`, whose cache
keeps them between runs (one folder per export version and flags).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
from collections import Counter
from functools import cache
from typing import Any

import numpy as np
import pytest

from experiments import start_state
from experiments.scenarios import SCENARIOS
from models.integrate import discrete_map
from mpc import CompiledController, LinearMPC, NonlinearMPC, Status
from mpc.export import compile_controller

from .export_harness import assert_same_closed_loop

HORIZON = 3
DT = 0.033
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")
#: The diff drive's torque bound (N m) and rate limit (N m/s, 3.3e-6 N m a sample) that the cold start cannot
#: meet: its last command is the feedforward, 2.6e-5 N m on the left wheel.
TIGHT = {"torque_limit": 1e-5, "torque_rate_limit": 1e-4}
#: name -> (kind, scenario, what it changes, options).
CASES: dict[str, tuple[str, str, dict[str, Any], dict[str, Any]]] = {
    # active_set_iter = 0: every step with an inequality active goes to the condensed QP with the rate rows
    "rti_rate": ("rti", "rate_limit", TIGHT, {"active_set_iter": 0}),
    "rti_box": ("rti", "saturation", {}, {}),  # the condensed QP onto the inputs, its bounds alone
    "rti_path": ("rti", "car_saturation", {}, {}),  # the sparse QP condensed with its path rows
    "rti_capped": ("rti", "saturation", {}, {"active_set_iter": 0, "max_qp_iter": 1}),
    "lmpc_rate": ("lmpc", "rate_limit", TIGHT, {}),
    "lmpc_capped": ("lmpc", "saturation", {}, {"max_iter": 25}),
}


@cache
def _pair(case: str) -> tuple[Any, CompiledController, Any]:
    """(the Python controller, its compiled twin, the scenario) of ``case``."""
    kind, name, change, options = CASES[case]
    scenario = dataclasses.replace(SCENARIOS[name], **change)
    config = dataclasses.replace(scenario.mpc_config(), horizon=HORIZON)
    model, reference = scenario.controller_model(), scenario.path()
    ctrl = (NonlinearMPC(model, reference, config, solver="rti", options=options) if kind == "rti"
            else LinearMPC(model, reference, config, options=options))
    return ctrl, compile_controller(ctrl, flags=FLAGS), scenario


def _assert_same_step(a, b) -> None:
    """One step's results: the same status and failure count, the input and the plan to 1e-9 (the same
    non-finite entries)."""
    assert (a.status, a.failures) == (b.status, b.failures), (a.message, b.message)
    assert np.abs(a.u - b.u).max() <= 1e-9
    assert np.abs(a.u_pred - b.u_pred).max() <= 1e-9
    finite = np.isfinite(a.x_pred)
    assert np.array_equal(finite, np.isfinite(b.x_pred))
    assert np.array_equal(a.x_pred[~finite], b.x_pred[~finite], equal_nan=True)
    assert np.abs(a.x_pred[finite] - b.x_pred[finite]).max() <= 1e-9


def _run_with(case: str, bad: dict[int, np.ndarray], steps: int = 8) -> list:
    """Both controllers from a reset over ``steps`` samples of the offset start, the measured state replaced by
    ``bad[k]`` at step k (the plant goes on from the true state); each step compared. The Python steps."""
    ctrl, compiled, scenario = _pair(case)
    model, reference = scenario.controller_model(), scenario.path()
    plant = discrete_map(model, DT, "rk4", 4)
    x = start_state(model, reference, scenario.initial_offset, 0.0)
    ctrl.reset()
    compiled.reset()
    out = []
    for k in range(steps):
        measured = bad.get(k, x)
        a, b = ctrl.step(measured, k * DT), compiled.step(measured, k * DT)
        _assert_same_step(a, b)
        out.append(a)
        x = np.asarray(plant(x, a.u)).ravel()
    return out


@pytest.mark.parametrize("case", ["rti_rate", "lmpc_rate"])
def test_a_rate_limit_the_cold_start_cannot_meet_is_infeasible_in_both(case):
    """The cold start's last command (the feedforward) is further from the torque bound than one sample's rate
    step: no first input meets both (the interval [ff - r dt, ff + r dt] misses [-limit, limit]), so the QP is
    infeasible; both say INFEASIBLE_FALLBACK on it and follow the same closed loop after."""
    ctrl, compiled, scenario = _pair(case)
    feedforward = np.asarray(ctrl.problem.horizon_reference(0.0)[1])[:, 0]
    step = TIGHT["torque_rate_limit"] * DT
    assert (np.abs(feedforward) - TIGHT["torque_limit"] > step).any()  # (the closed form: infeasible)
    py = assert_same_closed_loop(ctrl, scenario, compiled, 1.0)
    assert py.status[0] is Status.INFEASIBLE_FALLBACK
    assert py.failures >= 1 and Counter(py.status)[Status.SOLVED] >= 20  # (then the limits can be met)


@pytest.mark.parametrize("case", ["rti_box", "rti_rate", "rti_path"])
def test_data_beyond_double_range_fail_in_both_and_are_not_called_infeasible(case):
    """A measured position of 1e200 m: the QPs' data stay finite but their solutions do not. DAQP (Python) calls
    such a QP infeasible where the C step's methods solve it and its rollout overflows; its constraints hold at
    a point, so it is not proven infeasible: FAILED_FALLBACK in both, on every QP kind, with the same fallback."""
    ctrl, _, scenario = _pair(case)
    bad = np.zeros(ctrl.model.nx)
    bad[:2] = 1e200, -1e200
    steps = _run_with(case, {4: bad, 5: bad})
    assert [s.status for s in steps[4:6]] == [Status.FAILED_FALLBACK] * 2
    assert steps[5].failures - steps[3].failures == 2
    assert "QP" in steps[4].message  # (the bounded QP's failure, not the data check's)


@pytest.mark.parametrize("case", ["rti_box", "rti_path"])
def test_nan_in_the_qp_data_fails_in_both(case):
    """A speed of 1e300 m/s makes the linearisation NaN: both report FAILED_FALLBACK and hold the shifted plan;
    the next steps rebuild the plan from the measurement in both. (The car's kept plan is NaN in every state,
    the diff drive's in some: the plan jump is NaN in both, in the Python Functions, the driver's numpy max
    and the exported loop's max_nan alike.)"""
    ctrl, _, _ = _pair(case)
    bad = np.zeros(ctrl.model.nx)
    bad[ctrl.model.state_labels.index("v")] = 1e300
    steps = _run_with(case, {4: bad}, 8)
    assert steps[4].status is Status.FAILED_FALLBACK and "non-finite QP data" in steps[4].message
    assert steps[4].failures == steps[3].failures + 1
    # the fallback holds the previous plan's next input (its plan shifted by one sample)
    assert np.abs(steps[4].u - steps[3].u_pred[1]).max() <= 1e-12
    if len(steps) > 5:  # the next measurement is finite: the plan rebuilt from it, solved again
        assert steps[5].status.ok and "plan rebuilt from the measurement" in steps[5].message


@pytest.mark.parametrize("case", ["rti_capped", "lmpc_capped"])
def test_an_iteration_cap_gives_the_same_statuses_failures_and_fallbacks(case):
    """The QP solvers' iteration cap: the RTI's at one iteration (DAQP, cold after each failure, and the C step's
    box method both need more for each of this loop's bounded QPs: every one fails in both; at a cap that one
    method meets and the other does not the statuses differ, as the methods count differently), the LMPC's ADMM
    at 25 iterations (the same OSQP in both: some steps solved, some inexact, some beyond the bounds and failed)."""
    ctrl, compiled, scenario = _pair(case)
    py = assert_same_closed_loop(ctrl, scenario, compiled, 2.0)
    counts = Counter(py.status)
    if case == "rti_capped":
        assert counts[Status.FAILED_FALLBACK] == py.failures >= 30
    else:
        assert counts[Status.SOLVED] > 0 and counts[Status.SOLVED_INEXACT] > 0
        assert counts[Status.FAILED_FALLBACK] == py.failures > 0


#: A program with the LMPC step's source included that writes a step's message with write_message into buffers
#: of the info's size and of 16 bytes, from parts that fit and parts that do not, and prints them.
MESSAGE_PROBE = r"""
#include "NAME.c"
int main(void)
{
    char info[sizeof(((NAME_info *)0)->message)], small[16];
    static char what[400];
    memset(what, 'w', sizeof what - 1);
    write_message(info, sizeof info, "OSQP_SOLVED", "", "the state is far", "", "; clipped", "");
    printf("%s\n", info);
    write_message(info, sizeof info, "OSQP_SOLVED", "along the rollout", NULL, "", "", "; rate");
    printf("%s\n", info);
    write_message(info, sizeof info, NULL, "non-finite data", NULL, "", "", "");
    printf("%s\n", info);
    write_message(small, sizeof small, "OSQP_SOLVED", "", NULL, "", "", "");
    printf("%s\n", small);
    write_message(small, sizeof small, "OSQP_SOLVED", "", "the state is far", "", "", "");
    printf("%s\n", small);
    write_message(info, sizeof info, NULL, what, "the state is far", "; over", "; clipped", "; rate");
    printf("%s\n", info);
    return 0;
}
"""


def test_an_lmpc_message_longer_than_the_info_is_cut_and_marked(tmp_path):
    """write_message (the C step's message) joins OSQP's status, what was done, its reason and the notes; a
    message the info cannot hold keeps its first 252 characters and ends '...'."""
    _, compiled, _ = _pair("lmpc_capped")
    folder = compiled.folder
    manifest = json.loads((folder / "export.json").read_text())
    probe = tmp_path / "message_probe.c"
    probe.write_text(MESSAGE_PROBE.replace("NAME", manifest["name"]))
    includes = [f"-I{folder / d}" for d in (".", *manifest.get("includes", []))]
    objects = [str(folder / (f[:-2] + ".o")) for f in manifest["sources"]
               if f != f"{manifest['name']}.c"]
    exe = tmp_path / "message_probe"
    subprocess.run(["cc", "-std=c99", "-O1", "-Wall", "-Wextra", "-Werror", *includes, "-o", str(exe), str(probe),
                    *objects, "-lm"], check=True)
    fits, both, alone, short, cut, long = subprocess.run([str(exe)], capture_output=True, text=True,
                                                         check=True).stdout.splitlines()
    assert fits == "OSQP_SOLVED: the state is far; clipped"
    assert both == "OSQP_SOLVED (along the rollout); rate" and alone == "non-finite data"
    assert short == "OSQP_SOLVED"  # (11 characters: they fit in 16 bytes)
    assert cut == "OSQP_SOLVED:..." and len(cut) == 15
    assert len(long) == 255 and long == "w" * 252 + "..."


@pytest.mark.parametrize("far_bound", [10.0, 1e5, 1e8, 1e200])
def test_a_feasibility_check_is_not_blurred_by_one_large_bound(far_bound):
    """The check that takes back DAQP's "infeasible" (Python's FAILED_FALLBACK where the constraints hold at a
    point) against the intersection of intervals: |z| <= 1 with rows a <= z <= b and z <= far_bound is feasible
    exactly when [max(-1, a), min(1, b)] is not empty (gaps of 1e-3: the check holds to DAQP's tolerance, ~1e-6
    of each row's bound), however large far_bound is beside the others (one common scale, the largest bound,
    called 1.5 <= z <= 2 feasible once far_bound was 1e8)."""
    from mpc.backends.rti.driver import _has_feasible_point

    C = np.array([[1.0], [1.0]])
    sense = np.zeros(3, dtype=np.int32)
    for a, b in [(1.5, 2.0), (0.5, 2.0), (-3.0, -1.001), (-3.0, -0.999), (1.001, 1.1), (-0.2, 0.2)]:
        expected = max(-1.0, a) <= min(1.0, b)
        assert _has_feasible_point(C, np.array([-1.0, a, -np.inf]), np.array([1.0, b, far_bound]), sense) \
            is expected, (a, b)
