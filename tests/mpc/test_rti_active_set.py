"""The RTI's active-set Riccati method for input-bounded QPs, checked against DAQP on the condensed QP.

The method clamps inputs on their bounds in the Riccati recursion and updates the clamped set from the
primal (a free input beyond a bound) and dual (a clamped input's multiplier of the wrong sign) signs;
when the set does not change, the sweep is the bounded QP's optimum. DAQP on the condensed QP
(``active_set_iter=0``) is an independent solver of the same QP.
"""

import numpy as np
import pytest

from experiments.runner import start_state
from experiments.scenarios import OFFSET
from models import Plant, diff_drive, figure_eight
from mpc import MPCConfig, NonlinearMPC

MODEL, REF = diff_drive(), figure_eight()
DT = 0.033


def saturated_run(limit, steps, disturbance=None, options=None):
    """Steps of the active-set RTI and of the condensed-QP RTI from the same states (the first one's loop)."""
    config = MPCConfig(torque_limit=limit)
    fast = NonlinearMPC(MODEL, REF, config, solver="rti", options=options or {})
    daqp = NonlinearMPC(MODEL, REF, config, solver="rti", options={"active_set_iter": 0})
    plant = Plant(MODEL, DT, method="rk4", steps=2)
    x = start_state(MODEL, REF, OFFSET)
    pairs = []
    for k in range(steps):
        a, b = fast.step(x, k * DT, disturbance=disturbance), daqp.step(x, k * DT, disturbance=disturbance)
        pairs.append((a, b))
        x = plant.step(x, a.u)
    return pairs


@pytest.mark.parametrize("limit, disturbance", [
    (1e-3, None),
    ((1.1e-3, 0.9e-3), np.array([1e-4, -5e-5])),  # per-input bounds, moved by a disturbance estimate
    ((1e-3, np.inf), None),  # one input unbounded: never clamped
], ids=["scalar", "per-input-with-disturbance", "one-unbounded"])
def test_the_active_set_riccati_method_finds_the_condensed_qps_optimum(limit, disturbance):
    pairs = saturated_run(limit, 300, disturbance)
    bound = np.broadcast_to(np.asarray(limit, float), (2,))
    clamped = passes = 0
    for a, b in pairs:
        assert a.status.ok and b.status.ok, (a.message, b.message)
        assert "condensed" in b.message or "inactive" in b.message
        np.testing.assert_allclose(a.u_pred, b.u_pred, rtol=0, atol=1e-12 * bound[0])
        np.testing.assert_allclose(a.x_pred, b.x_pred, rtol=0, atol=1e-12)
        if disturbance is None:  # clamped inputs sit on the bound (with d: u = (limit + d) - d, round-off)
            assert "put on it" not in a.message
        assert np.all(np.abs(a.u_pred) <= bound)
        clamped += "active-set Riccati" in a.message
        passes += a.iterations > 1
    assert clamped >= 50 and passes >= 3  # the bound is active, and the set changed within steps


def test_an_active_set_that_does_not_settle_goes_to_the_bounded_qp():
    """One pass allowed: a step whose first active set is wrong solves the condensed QP, and says so."""
    config = MPCConfig(torque_limit=1e-3)
    x = start_state(MODEL, REF, OFFSET)
    one = NonlinearMPC(MODEL, REF, config, solver="rti", options={"active_set_iter": 1}).step(x, 0.0)
    default = NonlinearMPC(MODEL, REF, config, solver="rti").step(x, 0.0)
    off = NonlinearMPC(MODEL, REF, config, solver="rti", options={"active_set_iter": 0}).step(x, 0.0)
    assert one.message.startswith("active set not settled in 1 Riccati passes; condensed QP"), one.message
    assert default.message.startswith("active-set Riccati") and default.iterations > 1, default.message
    assert off.message.startswith("condensed QP"), off.message
    for result in (one, off):
        np.testing.assert_allclose(result.u_pred, default.u_pred, rtol=0, atol=1e-15)


def test_prepared_steps_equal_fused_steps_with_bounds_active():
    """prepare(t) then step (the clamped pass runs in the feedback phase) gives the fused step's plan."""
    config = MPCConfig(torque_limit=1e-3)
    fused = NonlinearMPC(MODEL, REF, config, solver="rti")
    split = NonlinearMPC(MODEL, REF, config, solver="rti")
    plant = Plant(MODEL, DT, method="rk4", steps=2)
    x, clamped = start_state(MODEL, REF, OFFSET), 0
    for k in range(120):
        split.prepare(k * DT)
        a, b = fused.step(x, k * DT), split.step(x, k * DT)
        assert a.message == b.message
        np.testing.assert_allclose(b.u_pred, a.u_pred, rtol=0, atol=1e-16)
        clamped += "active-set" in a.message
        x = plant.step(x, a.u)
    assert clamped >= 20


@pytest.mark.parametrize("scenario, steps", [("car_saturation", 200), ("obstacle", 300)])
def test_with_path_constraints_the_active_set_solution_is_taken_where_they_hold(scenario, steps):
    """Soft path rows (the car's steering bounds; a disc): the active-set solution when the linearised rows
    hold with zero slack (then it is the QP's optimum), the sparse QP (condensed with its path rows, DAQP)
    when they do not; the same inputs as the sparse QP (the daqp conic plugin) alone."""
    from experiments.scenarios import SCENARIOS

    sc = SCENARIOS[scenario]
    model, ref, config = sc.controller_model(), sc.path(), sc.mpc_config()
    fast = NonlinearMPC(model, ref, config, solver="rti")
    sparse = NonlinearMPC(model, ref, config, solver="rti", options={"active_set_iter": 0, "bounded_qp": "sparse"})
    plant = Plant(model, sc.dt, method="rk4", steps=2)
    x, messages = start_state(model, ref, sc.initial_offset), []
    for k in range(steps):
        a, b = fast.step(x, k * sc.dt), sparse.step(x, k * sc.dt)
        assert a.status.ok and b.status.ok, (a.message, b.message)
        np.testing.assert_allclose(a.u_pred, b.u_pred, rtol=0, atol=1e-10)  # N m (DAQP's accuracy)
        messages.append(a.message)
        x = plant.step(x, a.u)
    settled = sum(m.startswith("active-set Riccati") for m in messages)
    assert settled >= 10
    if scenario == "obstacle":  # passing the disc the rows are active: the sparse QP, and the message says so
        assert any("path constraints active; sparse QP condensed with its path rows" in m for m in messages)
