"""Offset-free tracking: every MPC takes an input-disturbance estimate d (the plant feels u + d).

With d the prediction is x+ = F(x, u + d) and the feedforward target u_ff - d, so in the torque the
plant feels, v = u + d, the problem is the nominal one with the input bounds moved by d. Checks:

- without active bounds the answer is exactly the nominal one minus d (an identity of the problem);
- with active bounds every backend keeps |u| <= limit, the NLP solvers agree with IPOPT and the
  condensed RTI QP (DAQP) with the sparse one (qrqp);
- in closed loop against a plant with a constant torque offset, giving the MPC that offset removes
  the steady tracking error it leaves without it.
"""

import numpy as np
import pytest

from experiments.runner import start_state
from models import Plant, diff_drive, figure_eight, sample_reference
from mpc import LinearMPC, MPCConfig, NonlinearMPC

MODEL, REF = diff_drive(), figure_eight()
X0 = start_state(MODEL, REF, (0.01, -0.01, 0.05))
D = np.array([2e-4, -1e-4])  # N m: 16 % and 8 % of the peak feedforward

MAKERS = {
    "ipopt": lambda c: NonlinearMPC(MODEL, REF, c, solver="ipopt"),
    "fatrop": lambda c: NonlinearMPC(MODEL, REF, c, solver="fatrop"),
    "sqp": lambda c: NonlinearMPC(MODEL, REF, c, solver="sqp"),
    "rti": lambda c: NonlinearMPC(MODEL, REF, c, solver="rti"),
    "rti-condensed": lambda c: NonlinearMPC(MODEL, REF, c, solver="rti", options={"active_set_iter": 0}),
    "rti-sparse": lambda c: NonlinearMPC(MODEL, REF, c, solver="rti",
                                         options={"bounded_qp": "sparse", "active_set_iter": 0}),
    "lmpc": lambda c: LinearMPC(MODEL, REF, c),
}


@pytest.mark.parametrize("name", list(MAKERS))
def test_without_active_bounds_the_answer_is_the_nominal_one_minus_d(name):
    config = MPCConfig(torque_limit=np.inf)
    nominal = MAKERS[name](config).step(X0, 0.0)
    shifted = MAKERS[name](config).step(X0, 0.0, disturbance=D)
    assert shifted.status.ok
    np.testing.assert_allclose(shifted.u_pred, nominal.u_pred - D, rtol=0, atol=1e-9)
    np.testing.assert_allclose(shifted.x_pred, nominal.x_pred, rtol=0, atol=1e-9)


LIMIT = 1.3e-3  # the first step needs more than that on the right wheel once d = 2e-4 is taken off


@pytest.mark.parametrize("name", list(MAKERS))
def test_with_active_bounds_every_backend_holds_them(name):
    free = MAKERS["ipopt"](MPCConfig(torque_limit=np.inf)).step(X0, 0.0, disturbance=D)
    assert free.u[0] > LIMIT  # the bound is active
    result = MAKERS[name](MPCConfig(torque_limit=LIMIT)).step(X0, 0.0, disturbance=D)
    assert result.status.ok, result.message
    assert np.abs(result.u_pred).max() <= LIMIT * (1 + 1e-9)
    assert result.u[0] == pytest.approx(LIMIT, rel=1e-3)  # on the bound, not at limit - d


@pytest.mark.parametrize("name", ["fatrop", "sqp"])
def test_with_active_bounds_the_nlp_solvers_agree_with_ipopt(name):
    config = MPCConfig(torque_limit=LIMIT)
    result = MAKERS[name](config).step(X0, 0.0, disturbance=D)
    reference = MAKERS["ipopt"](config).step(X0, 0.0, disturbance=D)
    np.testing.assert_allclose(result.u_pred, reference.u_pred, rtol=0, atol=1e-8)


def test_with_active_bounds_the_three_rti_qp_methods_agree():
    """The active-set Riccati method, the condensed QP (DAQP) and the sparse QP (hpipm): one optimum."""
    config = MPCConfig(torque_limit=LIMIT)
    riccati = MAKERS["rti"](config).step(X0, 0.0, disturbance=D)
    condensed = MAKERS["rti-condensed"](config).step(X0, 0.0, disturbance=D)
    sparse = MAKERS["rti-sparse"](config).step(X0, 0.0, disturbance=D)
    assert "active-set Riccati" in riccati.message
    assert "condensed" in condensed.message and "KKT" in sparse.message
    np.testing.assert_allclose(riccati.u_pred, condensed.u_pred, rtol=0, atol=1e-12)
    np.testing.assert_allclose(condensed.u_pred, sparse.u_pred, rtol=0, atol=1e-10)


def test_a_bad_disturbance_is_refused():
    ctrl = MAKERS["rti"](MPCConfig())
    with pytest.raises(ValueError, match="disturbance must have 2 entries"):
        ctrl.step(X0, 0.0, disturbance=np.zeros(3))
    with pytest.raises(ValueError, match="disturbance must be finite"):
        ctrl.step(X0, 0.0, disturbance=[np.nan, 0.0])


def closed_loop_error(ctrl, plant_offset, told, steps=300):
    """RMS position error over the last 100 samples against a plant that feels u + plant_offset."""
    dt = ctrl.config.dt
    plant = Plant(MODEL, dt, method="rk4", steps=4)
    x = start_state(MODEL, REF)
    errors = []
    for k in range(steps):
        u = ctrl.step(x, k * dt, disturbance=told).u
        x = plant.step(x, u + plant_offset)
        ref = sample_reference(MODEL, REF, [(k + 1) * dt]).output[0]
        out = np.asarray(MODEL.output_from_state(x)).ravel()
        errors.append(np.hypot(*(out[:2] - ref[:2])))
    return float(np.sqrt(np.mean(np.square(errors[-100:]))))


@pytest.mark.parametrize("name", ["rti", "lmpc"])
def test_a_known_input_disturbance_leaves_no_tracking_error(name):
    blind = closed_loop_error(MAKERS[name](MPCConfig()), D, None)
    told = closed_loop_error(MAKERS[name](MPCConfig()), D, D)
    nominal = closed_loop_error(MAKERS[name](MPCConfig()), np.zeros(2), None)
    assert blind > 1e-4            # 0.1 mm: the offset the disturbance leaves
    assert told < 0.05 * blind
    assert abs(told - nominal) < 1e-6  # as good as without a disturbance
