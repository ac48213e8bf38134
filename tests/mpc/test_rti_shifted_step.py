"""The RTI's shifted step: the previous step's dynamics Jacobians and horizon reference, shifted by one stage.

Checked against the fresh preparation (every Jacobian and reference sample evaluated): with a kept plan
equal to the previous linearisation point the two are the same computation (stage k of the shifted plan
is stage k + 1 of the previous one), so they agree to round-off; along a closed loop the reused
Jacobians differ from the fresh ones by no more than the plan's drift allows, and the loop tracks as
the fresh RTI does.
"""

import casadi as ca
import numpy as np
import pytest

from experiments.metrics import compute_metrics
from experiments.runner import run_closed_loop, sample_count, start_state
from experiments.scenarios import OFFSET
from models import Plant, car_like, diff_drive, figure_eight
from mpc import MPCConfig, NonlinearMPC, TrackingProblem

REF = figure_eight()
DT = 0.033


@pytest.mark.parametrize("model", [diff_drive(), car_like()], ids=["diff_drive", "car"])
def test_the_shifted_reference_is_the_reference_one_sample_later(model):
    """Over a whole lap (headings through +-pi): next_horizon_reference(t + dt, horizon_reference(t)) =
    horizon_reference(t + dt), angles in the same branch."""
    problem = TrackingProblem(model, REF, MPCConfig())
    X, U = problem.horizon_reference(0.0)
    worst = worst_u = 0.0
    for k in range(1, sample_count(30.0, DT)):
        X, U = problem.next_horizon_reference(k * DT, X, U)
        X_fresh, U_fresh = problem.horizon_reference(k * DT)
        worst = max(worst, float(np.abs(np.asarray(X - X_fresh)).max()))
        worst_u = max(worst_u, float(np.abs(np.asarray(U - U_fresh)).max() / np.abs(np.asarray(U_fresh)).max()))
    assert worst < 1e-11 and worst_u < 1e-12, (worst, worst_u)


def test_every_step_shifts_the_previous_samples_reference():
    """The horizon reference a step linearises at is the previous sample's shifted: the kept one on the exact
    next sample (also on a step whose Jacobians are evaluated afresh), else evaluated at t - dt; either way
    horizon_reference(t) to round-off (the independent answer), and on a shifted sample exactly the kept one
    moved by one stage."""
    model = car_like()
    ctrl = NonlinearMPC(model, REF, MPCConfig(), solver="rti", options={"reuse_drift": 1e-12})  # no Jacobian reuse
    be, problem = ctrl.backend, ctrl.problem
    x = start_state(model, REF, OFFSET)
    n_x = problem.nx * (ctrl.config.horizon + 1)
    for t in (0.0, DT, 2 * DT, 7.3 * DT):  # (the last no sample after the one before)
        kept = be._carry_ref.copy() if be._ref_t is not None and abs(t - be._ref_t - DT) < 1e-12 else None
        ctrl.step(x, t)
        ref = be._carry_ref
        X, U = (np.asarray(v) for v in problem.horizon_reference(t))
        assert be._ref_t == t
        np.testing.assert_allclose(ref[:n_x], X.ravel(order="F"), rtol=0, atol=1e-11)
        np.testing.assert_allclose(ref[n_x:], U.ravel(order="F"), rtol=1e-12, atol=0)
        if kept is not None:  # stages 0..N-1 of this reference are stages 1..N of the kept one
            nx = problem.nx
            np.testing.assert_array_equal(ref[:n_x - nx], kept[nx:n_x])
        assert (kept is None) == (t in (0.0, 7.3 * DT))
    assert not be.shifted_step(8.3 * DT, True)  # (the Jacobians were fresh on every step)


@pytest.mark.parametrize("model", [diff_drive(), car_like()], ids=["diff_drive", "car"])
def test_with_a_plan_at_its_linearisation_point_the_shifted_preparation_is_the_fresh_one(model):
    ctrl = NonlinearMPC(model, REF, MPCConfig(), solver="rti")
    be = ctrl.backend
    x = start_state(model, REF, OFFSET)
    for k in range(5):  # a plan off the reference
        ctrl.step(x, k * DT)
    outs = be._prep(be._w_prev, 5 * DT, 0.0, be.previous_reference(5 * DT))
    w_lin, A, ref = outs[0].copy(), outs[3].copy(), outs[8].copy()
    fresh = [o.copy() for o in be._prep(w_lin, 6 * DT, 0.0, ref)]
    shifted = be._prep_shifted(w_lin, 6 * DT, 0.0, A, ref)
    # every structural entry of the stage Jacobian [dF/dx, dF/du] of stages 0..N-2 is taken over
    xs, us = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu)
    per_stage = ca.jacobian(be.problem.F(xs, us), ca.vertcat(xs, us)).nnz()
    assert len(be._reuse_map) == (ctrl.config.horizon - 1) * per_stage
    for name, a, b in zip(be._prep.f.name_out(), fresh, shifted):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-14 * max(1.0, float(np.abs(a).max())),
                                   err_msg=name)
    # and the shifted Jacobians are the previous step's: stage k's entries are stage k + 1's
    e, e_prev = np.array(be._reuse_map).T
    np.testing.assert_array_equal(shifted[3][e], A[e_prev])


def _loop(model, options, seconds=10.0):
    ctrl = NonlinearMPC(model, REF, MPCConfig(), solver="rti", options=options)
    be = ctrl.backend
    errors = []
    if options.get("reuse_jacobians", True):
        solve = be.solve

        def checked(x, t, warm, offset=None):  # the reused Jacobians against fresh ones at the same point
            if be.shifted_step(t, warm):
                fresh = be._prep(be._w_prev, t, 0.0, be.previous_reference(t))[3].copy()
                stale = be._prep_shifted(be._w_prev, t, 0.0, be._carry_A, be._carry_ref)[3]
                errors.append((np.abs(stale - fresh).max() / np.abs(fresh).max(), sum(be._drifts)))
            return solve(x, t, warm, offset)

        be.solve = checked
    record = run_closed_loop(ctrl, model, REF, sample_count(seconds, DT), DT, x0=start_state(model, REF, OFFSET),
                             torque_limit=be.problem.torque_limit)
    return record, np.array(errors)


@pytest.mark.parametrize("model", [diff_drive(), car_like()], ids=["diff_drive", "car"])
def test_the_shifted_steps_track_as_the_fresh_ones(model):
    reused, errors = _loop(model, {})
    fresh, _ = _loop(model, {"reuse_jacobians": False})
    assert reused.failures == fresh.failures == 0
    steps = len(reused.u_command)
    assert len(errors) > 0.7 * steps  # most steps after the transient (about 2 s of 10) are shifted
    # the reused Jacobians are within 1e-2 (relative) of the fresh ones at the same point, and their
    # error stays below the drift since they were evaluated (a first-order bound; measured 0.2 x the drift)
    assert errors[:, 0].max() < 1e-2 and np.all(errors[:, 0] <= errors[:, 1] + 1e-12)
    limit = np.asarray(MPCConfig().resolved(model).torque_limit)
    np.testing.assert_allclose(reused.u_command, fresh.u_command, rtol=0, atol=1e-4 * limit.min())
    np.testing.assert_allclose(np.asarray(reused.state), np.asarray(fresh.state), rtol=0, atol=1e-5)
    rms = [compute_metrics(r).rms_position_error_after_2s_m for r in (reused, fresh)]
    assert abs(rms[0] - rms[1]) <= 1e-3 * rms[1], rms


def test_a_step_that_is_not_the_exact_next_sample_or_follows_a_fallback_evaluates_everything():
    model = diff_drive()
    ctrl = NonlinearMPC(model, REF, MPCConfig(), solver="rti")
    be = ctrl.backend
    plant = Plant(model, DT, method="rk4", steps=2)
    x = start_state(model, REF, (0.0, 0.0, 0.0))
    for k in range(4):
        x = plant.step(x, ctrl.step(x, k * DT).u)
    assert be.shifted_step(4 * DT, True)
    assert not be.shifted_step(4.1 * DT, True)  # a warm start (clock jitter), not the reference's next sample
    assert not be.shifted_step(4 * DT, False)
    be.keep(be._w_prev)  # a plan that is not the step's solution (as a fallback guess)
    assert not be.shifted_step(4 * DT, True)
    ctrl.step(x, 4 * DT)  # evaluates everything, and keeps its Jacobians for the next sample
    assert be.shifted_step(5 * DT, True)
    ctrl.reset()
    assert not be.shifted_step(5 * DT, True)


def test_a_plan_that_moved_more_than_reuse_drift_evaluates_everything():
    """From the offset start the first plans move by centimetres: those steps are fresh; with a drift
    allowance of 1e-9 no step is shifted."""
    model = diff_drive()
    x = start_state(model, REF, OFFSET)
    ctrl = NonlinearMPC(model, REF, MPCConfig(), solver="rti")
    ctrl.step(x, 0.0)
    assert sum(ctrl.backend._drifts) > ctrl.backend.values["reuse_drift"] and not ctrl.backend.shifted_step(DT, True)
    _, errors = _loop(model, {"reuse_drift": 1e-9}, seconds=2.0)
    assert len(errors) == 0


def test_with_a_heavier_terminal_weight_a_smaller_reuse_drift_follows_the_fresh_rti_closer():
    """reuse_drift bounds the plan's drift, not the inputs' difference: with Q_terminal = 10 Q the default
    drift moves the diff drive's inputs by up to ~3e-4 of the torque limit from the fresh RTI's (measured
    2.9e-4 over 10 s from the offset start), and reuse_drift = 1e-3 brings them within 1e-6 (measured 9.4e-8).
    The bounds stated in docs/guide/controllers.md."""
    model = diff_drive()
    config = MPCConfig(Q_terminal=10.0 * np.asarray(MPCConfig().resolved(model).Q))
    limit = np.asarray(config.resolved(model).torque_limit).min()

    def inputs(options):
        ctrl = NonlinearMPC(model, REF, config, solver="rti", options=options)
        record = run_closed_loop(ctrl, model, REF, sample_count(10.0, DT), DT, x0=start_state(model, REF, OFFSET),
                                 torque_limit=ctrl.backend.problem.torque_limit)
        assert record.failures == 0
        return np.asarray(record.u_command)

    fresh = inputs({"reuse_jacobians": False})
    default, tight = (np.abs(inputs({"reuse_drift": d}) - fresh).max() / limit for d in (0.03, 1e-3))
    assert 1e-6 < default < 1e-3, default  # above the default terminal weight's 1e-6: the sensitivity shows
    assert tight < 1e-6 and tight < 0.01 * default, (tight, default)
