"""The LMPC far from its reference: linearised along the model's rollout of its shifted plan, and back."""

import numpy as np
import pytest

from experiments.runner import run_closed_loop, start_state
from models import Plant, diff_drive, figure_eight, sample_reference
from mpc import LinearMPC, NonlinearMPC, Status

MODEL, REF = diff_drive(), figure_eight()
DT = 0.033
ALONG_ROLLOUT = "linearised along the model's rollout of the shifted plan"


def kidnapped(ctrl, seconds, jump=300, move=(7.0, 0.0, 0.0)):
    """Per-step results and position errors of a robot moved by ``move`` (axle x, y, heading) at step ``jump``."""
    plant = Plant(MODEL, DT, method="rk4", steps=2)
    x, results, errors = start_state(MODEL, REF), [], []
    for k in range(jump + int(seconds / DT)):
        if k == jump:
            axle = np.asarray(MODEL.axle_from_state(x)).ravel()
            axle[:3] += move
            x = np.asarray(MODEL.state_from_axle(axle)).ravel()
        results.append(ctrl.step(x, k * DT))
        x = plant.step(x, results[-1].u)
        errors.append(np.hypot(*(np.asarray(MODEL.axle_from_state(x)).ravel()[:2] - REF.sample([(k + 1) * DT])[0, :2])))
    return results, np.array(errors)


def test_the_lmpc_comes_back_from_seven_metres():
    """Moved 7 m mid-run (t = 9.9 s): linearised along the reference it never returned (10 failed steps, 67 m
    off after 60 s with this plant); linearised along the rollout of its shifted plan it is back within 1 mm
    (in 22 s) with no failed step, and then along the reference again."""
    jump = 300
    results, errors = kidnapped(LinearMPC(MODEL, REF), 60.0, jump)
    along = np.array([ALONG_ROLLOUT in r.message for r in results])
    assert sum(not r.status.ok for r in results) == 0
    assert errors[jump] > 6.5 and errors[-1] < 1e-3 and errors[-30:].max() < 1e-3
    assert not along[:jump].any() and along[jump]
    assert "from the reference (max_state_error" in results[jump].message  # why it left the reference
    # solved along the rollout, not flagged: the expansion holds there
    assert all(r.status is Status.SOLVED for r in results[jump:])
    # back along the reference: the rollout steps are one stretch after the jump, and the message said so
    last = int(np.flatnonzero(along)[-1])
    assert along[jump:last + 1].all() and last < len(results) - 300
    assert "back in the reference linearisation's region" in results[last].message
    # far_linearisation="reference" keeps the expansion along the reference: flagged, and it does not come back
    results, errors = kidnapped(LinearMPC(MODEL, REF, options={"far_linearisation": "reference"}), 3.0, jump)
    assert not any(ALONG_ROLLOUT in r.message for r in results)
    assert all(r.status is not Status.SOLVED for r in results[jump:]) and errors[-1] > 6.0


def test_the_half_metre_two_radian_kidnap_comes_back_along_the_rollout():
    """0.5 m and 2 rad (just beyond max_state_error = 0.48 m): back within 1 mm in 10 s, no failed step."""
    results, errors = kidnapped(LinearMPC(MODEL, REF), 10.0, move=(0.5, 0.0, 2.0))
    assert sum(not r.status.ok for r in results) == 0
    assert ALONG_ROLLOUT in results[300].message
    assert errors[300:305].max() > 0.4 and errors[-30:].max() < 1e-3


def test_a_step_along_the_rollout_reports_the_nmpc_cost_of_its_plan():
    """The QP is solved for the step from the rollout; its cost plus the rollout's is the NMPC's cost of the plan."""
    ctrl, t = LinearMPC(MODEL, REF), 2.0
    pr, N = ctrl.problem, ctrl.config.horizon
    x = sample_reference(MODEL, REF, [t]).state[0] + [1.0, 0.0, 0.0, 0.0, 0.0]  # 1 m off
    result = ctrl.step(x, t)
    assert result.status is Status.SOLVED and ALONG_ROLLOUT in result.message
    X, U = (np.asarray(a) for a in pr.horizon_reference(t))
    residuals = [pr.stage_residual(result.x_pred[k], result.u_pred[k] / pr.u_scale, X[:, k], U[:, k])
                 for k in range(N)] + [pr.terminal_residual(result.x_pred[N], X[:, N], t + N * DT)]
    cost = sum(float(np.sum(np.asarray(r) ** 2)) for r in residuals)
    assert result.cost == pytest.approx(cost, rel=1e-6)


def test_along_the_rollout_everywhere_the_lmpc_tracks_like_the_converged_nmpc():
    """Every step linearised along the rollout (max_state_error tiny) is a Gauss-Newton step on the NMPC's
    problem at the shifted plan: from the offset start its inputs are IPOPT's to a twentieth of the LMPC's
    along the reference. Near the reference the default LMPC never leaves the reference: bit for bit."""
    x0 = start_state(MODEL, REF, (0.05, -0.05, 0.2))

    def inputs(ctrl):
        record = run_closed_loop(ctrl, MODEL, REF, 300, DT, x0=x0, plant_method="rk4", plant_steps=4)
        assert record.failures == 0
        return record.u_command

    nmpc = inputs(NonlinearMPC(MODEL, REF, solver="ipopt"))
    lmpc = inputs(LinearMPC(MODEL, REF))
    everywhere = inputs(LinearMPC(MODEL, REF, options={"max_state_error": 1e-12}))
    assert np.abs(everywhere - nmpc).max() < 0.05 * np.abs(lmpc - nmpc).max()
    assert np.array_equal(lmpc, inputs(LinearMPC(MODEL, REF, options={"far_linearisation": "reference"})))


def test_a_far_step_says_why_it_left_the_reference_and_counts_both_solves():
    """Capped at three ADMM iterations, 3 m off a reference five times too fast: the QP fails along the reference
    (its torques beyond the bound), then along the rollout; the failure names both, and the step's iterations
    are those of the two solves."""
    fast = REF.time_scaled(5)
    ctrl = LinearMPC(MODEL, fast, options={"max_iter": 3})
    x = sample_reference(MODEL, fast, [0.0]).state[0] + [3.0, 3.0, 0.0, 0.0, 0.0]
    result = ctrl.step(x, 0.0)
    assert result.status is Status.FAILED_FALLBACK and result.iterations == 6
    assert ALONG_ROLLOUT in result.message and "from the reference (max_state_error" in result.message
    assert "the QP along it: OSQP_MAX_ITER_REACHED" in result.message
    assert np.abs(result.u).max() <= 5e-3
