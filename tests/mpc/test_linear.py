"""The linearised MPC (mpc.linear): checked against independent answers.

- the unconstrained LTV optimum from a backward Riccati recursion written here,
- the first-order expansion of the NMPC's discrete map (quadratic residual),
- the held-sample feedforward on the reference,
- torque bounds to OSQP's own primal tolerance, infeasibility and fallbacks,
- tracking on the nominal CVODES plant.
"""

import math
import re

import numpy as np
import pytest

from models import Plant, diff_drive, figure_eight, sample_reference, zoh_feedforward
from models.angles import wrap_angle
from mpc.backends.osqp import OSQP_OPTIONS
from mpc.backends.osqp.calls import OSQPCalls
from mpc.config import MPCConfig
from mpc.contract import Status
from mpc.errors import SolverFailure
from mpc.linear import LinearMPC
from mpc.nonlinear import NonlinearMPC

DT = 0.033
OFFSET = np.array([0.05, -0.05, 0.2, 0.0, 0.0])  # the offset start of the scenarios
TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 200_000, "polish": True}


@pytest.fixture(scope="module")
def model():
    return diff_drive()


@pytest.fixture(scope="module")
def reference():
    return figure_eight()


@pytest.fixture(scope="module")
def unconstrained(model, reference):
    """No torque bounds, tight tolerances: the QP's optimum is the unconstrained LTV optimum."""
    return LinearMPC(model, reference, MPCConfig(dt=DT, torque_limit=math.inf), options=TIGHT)


def horizon(problem, t):
    X, U = (np.asarray(a) for a in problem.horizon_reference(t))
    return X, U


def riccati_first_input(problem, config, t, x0):
    """First input of the unconstrained LTV problem by a backward Riccati recursion with affine terms.

    Error dynamics e_{k+1} = A_k e_k + B_k du_k + c_k along (x_ref, u_ff); cost-to-go
    V_k(e) = e' S_k e + 2 s_k' e + const; du_k = -K_k e_k - k_k.
    """
    X, U = horizon(problem, t)
    N = config.horizon
    S, s = problem.terminal_matrix(t + N * config.dt, X[2, N]), np.zeros(5)
    for k in reversed(range(N)):
        A, B = (np.asarray(m) for m in problem.jacobians(X[:, k], U[:, k]))
        c = np.asarray(problem.F(X[:, k], U[:, k])).ravel() - X[:, k + 1]
        H = config.R + B.T @ S @ B
        G = B.T @ S @ A
        g = B.T @ (S @ c + s)
        K, kff = np.linalg.solve(H, G), np.linalg.solve(H, g)
        s = A.T @ (S @ c + s) - G.T @ kff
        S = config.Q + A.T @ S @ A - G.T @ K
    return U[:, 0] - K @ (x0 - X[:, 0]) - kff


def closed_loop(ctrl, model, reference, steps=909):
    """Closed loop on the nominal CVODES plant from the offset start; states, results, reference."""
    times = np.arange(steps + 1) * DT
    x_ref = sample_reference(model, reference, times).state
    plant = Plant(model, DT)
    x = x_ref[0] + OFFSET
    states, results = [x], []
    for t in times[:-1]:
        res = ctrl.step(x, t)
        results.append(res)
        x = plant.step(x, res.u)
        states.append(x)
    return times, np.array(states), results, x_ref


# --------------------------------------------------------------------------- optimality and model
@pytest.fixture(scope="module", params=["riccati_terminal", "fixed_terminal", "no_feedforward"])
def unconstrained_variant(request, model, reference):
    extra = {"fixed_terminal": {"Q_terminal": np.diag([3e4, 3e4, 1e2, 1e1, 1e-1])},
             "no_feedforward": {"feedforward": False}}.get(request.param, {})
    return LinearMPC(model, reference, MPCConfig(dt=DT, torque_limit=math.inf, **extra), options=TIGHT)


@pytest.mark.parametrize("t", [0.0, 3.3, 17.0])
def test_first_input_is_unconstrained_ltv_optimum(unconstrained_variant, t):
    ctrl = unconstrained_variant
    pr, cfg = ctrl.problem, ctrl.config
    X, _ = horizon(pr, t)
    x0 = X[:, 0] + np.array([2e-3, -1e-3, 0.02, 0.01, -0.05])
    ctrl.reset()
    res = ctrl.step(x0, t)
    assert res.status is Status.SOLVED
    expected = riccati_first_input(pr, cfg, t, x0)
    np.testing.assert_allclose(res.u, expected, rtol=0, atol=1e-6 * np.abs(expected).max())
    assert np.array_equal(res.u, res.u_pred[0])


INF = math.inf


@pytest.mark.parametrize("constraint", [
    {},
    {"torque_limit": 1e-3},
    {"wheel_speed_limit": 10.0},                                   # left wheel at 10.17 rad/s on the reference
    {"state_upper": np.array([INF, INF, INF, 0.23, INF])},       # soft, below the reference speed 0.2376 m/s
])
def test_agrees_with_the_nmpc_near_the_reference(model, reference, constraint):
    """Same cost and constraints as the NMPC: from the reference the two first inputs agree.

    The LTV model differs from F only to second order in the deviation from the
    reference, which here comes from the constraint alone.
    """
    cfg = MPCConfig(dt=DT, **constraint)
    lmpc = LinearMPC(model, reference, cfg, options=TIGHT)
    nmpc = NonlinearMPC(model, reference, cfg, solver="ipopt", options={"tol": 1e-10})
    t = 2.0
    X, U = horizon(lmpc.problem, t)
    a, b = lmpc.step(X[:, 0], t), nmpc.step(X[:, 0], t)
    assert a.status is Status.SOLVED and b.status is Status.SOLVED
    correction = np.abs(b.u - U[:, 0]).max()
    assert correction > 1e-7  # both answer something: the defects, or the constraint
    assert np.abs(a.u - b.u).max() <= 1e-2 * correction
    assert a.cost == pytest.approx(b.cost, rel=1e-3, abs=1e-9)


def test_prediction_is_first_order_expansion_of_the_nmpc_map(unconstrained):
    """x_{k+1} - F(x_k, u_k) along the plan is second order in the deviation, and ~0 on the reference.

    Without the defect c_k the residual would stay at |c_k| (about 1e-5 here) as the deviation vanishes.
    """
    pr, t = unconstrained.problem, 3.3
    X, U = horizon(pr, t)
    direction = np.array([1.0, -1.0, 10.0, 5.0, -20.0]) * 1e-3
    worst = []
    for size in (1.0, 0.5, 0.0):
        unconstrained.reset()
        res = unconstrained.step(X[:, 0] + size * direction, t)
        gaps = [np.asarray(pr.F(res.x_pred[k], res.u_pred[k])).ravel() - res.x_pred[k + 1] for k in range(20)]
        worst.append(np.abs(gaps).max())
    defect = max(np.abs(np.asarray(pr.F(X[:, k], U[:, k])).ravel() - X[:, k + 1]).max() for k in range(20))
    assert 3.0 < worst[0] / worst[1] < 5.0  # quadratic: halving the deviation quarters the residual
    assert worst[2] < 1e-4 * defect


def test_on_the_reference_returns_the_feedforward(model, reference):
    cfg = MPCConfig(dt=DT)
    ctrl = LinearMPC(model, reference, cfg)
    ff = zoh_feedforward(model, reference, cfg.dt, cfg.reference_mode, cfg.feedforward_rule)
    peak = np.abs(sample_reference(model, reference, np.arange(0, 30, DT), zoh_dt=DT).torque).max()
    for t in (0.0, 5.0, 18.2):
        X, _ = horizon(ctrl.problem, t)
        ctrl.reset()
        res = ctrl.step(X[:, 0], t)
        u_ff = np.asarray(ff(t)).ravel()
        assert res.status is Status.SOLVED
        # the plan only answers the discretisation's defects (~1e-5 in heading and yaw rate per sample)
        np.testing.assert_allclose(res.u, u_ff, rtol=0, atol=1e-3 * peak)
        assert np.abs(res.x_pred[:, :2] - X[:2].T).max() < 1e-5


def test_shifted_stage_data_equal_a_fresh_evaluation(model, reference):
    """Steps at t_prev + dt reuse the previous stages; the result equals a cold evaluation of the horizon."""
    cfg = MPCConfig(dt=DT)
    shifted, fresh = (LinearMPC(model, reference, cfg, options=TIGHT) for _ in range(2))
    X, _ = horizon(shifted.problem, 0.0)
    x = X[:, 0] + OFFSET
    plant = Plant(model, DT)
    for k in range(6):
        a = shifted.step(x, k * DT)
        fresh.reset()
        b = fresh.step(x, k * DT)
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.x_pred, b.x_pred, rtol=0, atol=1e-9)
        x = plant.step(x, a.u)


def test_heading_branch_of_the_measurement(unconstrained):
    t = 2.0
    X, _ = horizon(unconstrained.problem, t)
    x = X[:, 0] + np.array([1e-3, 0, 0.05, 0, 0])
    unconstrained.reset()
    a = unconstrained.step(x, t)
    unconstrained.reset()
    b = unconstrained.step(x + np.array([0, 0, -4 * np.pi, 0, 0]), t)
    np.testing.assert_allclose(a.u, b.u, rtol=1e-9, atol=0)
    np.testing.assert_allclose(b.x_pred[:, 2], a.x_pred[:, 2] - 4 * np.pi, rtol=0, atol=1e-9)
    assert b.x_pred[0, 2] == pytest.approx(x[2] - 4 * np.pi, abs=1e-12)


# --------------------------------------------------------------------------- constraints and failures
def test_active_torque_bounds_hold_to_osqp_tolerance(model, reference):
    """|u| <= 1e-3 N m (below the 1.26e-3 N m peak feedforward), on the bound within OSQP's tolerance.

    OSQP stops when |A w - z| <= eps_abs + eps_rel max(|A w|, |z|) in the scaled
    variables; here A w holds the scaled state errors z_0 and input deviations,
    so that bound is recomputed from each plan. Torques beyond the bound by no
    more than that are put on it, and the message says by how much.
    """
    tau = 1e-3
    ctrl = LinearMPC(model, reference, MPCConfig(dt=DT, torque_limit=tau))
    times, _, results, _ = closed_loop(ctrl, model, reference, steps=400)
    eps_abs, eps_rel = ctrl.options["eps_abs"], ctrl.options["eps_rel"]
    pr = ctrl.problem
    ratios, active = [], 0
    for t, res in zip(times, results):
        assert res.status is Status.SOLVED
        assert np.abs(res.u_pred).max() <= tau
        active += np.abs(res.u).max() > tau * (1 - 1e-3)
        found = re.search(r"inputs within (\S+) N m of the bound put on it", res.message)
        if found:
            X, U = horizon(pr, t)
            err = res.x_pred - X.T
            err[:, 2] = wrap_angle(err[:, 2])
            ds = (res.u_pred - U.T) / pr.u_scale
            largest = max(np.abs(err / ctrl.scale).max(), np.abs(ds).max())
            ratios.append(float(found.group(1)) / (pr.u_scale[0] * (eps_abs + eps_rel * largest)))
    assert active > 50  # the bound is really active (the feedforward alone exceeds it)
    assert len(ratios) > 10 and max(ratios) <= 1.0 + 0.06  # the message rounds to 2 digits


def test_max_iterations_gives_inexact_but_usable_input(model, reference):
    ctrl = LinearMPC(model, reference, MPCConfig(dt=DT), options={"max_iter": 1, "check_termination": 0})
    X, _ = horizon(ctrl.problem, 1.0)
    res = ctrl.step(X[:, 0] + OFFSET, 1.0)
    assert res.status is Status.SOLVED_INEXACT
    assert res.message == "OSQP_MAX_ITER_REACHED" and res.iterations == 1
    assert np.all(np.isfinite(res.u)) and res.failures == 0


@pytest.fixture(scope="module")
def wheel_limited():
    """Wheel-speed limit of 20 rad/s and torques of at most 1e-4 N m (slowing by < 0.1 rad/s a sample)."""
    return MPCConfig(dt=DT, torque_limit=1e-4, wheel_speed_limit=20.0)


def test_a_wheel_speed_the_torques_cannot_bring_down_in_time_costs_its_penalty(model, reference, wheel_limited):
    """25 rad/s at both wheels, more than the torque bound can remove over the horizon: the limit is soft
    (the exact penalty), so the LMPC and IPOPT brake with everything they have on every stage (with the
    limit as a hard constraint the QP was infeasible and the step fell back)."""
    lmpc, nmpc = LinearMPC(model, reference, wheel_limited), NonlinearMPC(model, reference, wheel_limited)
    X, _ = horizon(lmpc.problem, 1.0)
    fast = X[:, 0].copy()
    fast[3] = 0.6
    W = lmpc.problem.wheel_matrix
    assert np.all(W @ fast > 24.0)
    for result in (lmpc.step(fast, 1.0), nmpc.step(fast, 1.0)):
        assert result.status.ok, result.message
        np.testing.assert_allclose(result.u_pred, -1e-4, rtol=2e-3)  # full braking, both wheels, all stages
        speeds = (result.x_pred @ W.T).min(axis=1)
        assert np.all(np.diff(speeds) < 0) and speeds[-1] > 20.0  # slowing down, still above the limit


def infeasible(monkeypatch, ctrl):
    """Make OSQP report every QP of ``ctrl`` primal infeasible (no QP of the LMPC is: its constraints other
    than the torque bounds are soft; a numerical failure still can be)."""
    import osqp

    calls = ctrl.backend._qp
    real = calls.solve

    def solve():
        w, y, info = real()
        fake = type("Info", (), {"status_val": int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE),
                                 "status": "primal infeasible", "iter": info.iter, "obj_val": info.obj_val})
        return w, y, fake

    monkeypatch.setattr(calls, "solve", solve)


def test_a_failed_step_falls_back_to_the_shifted_plan(model, reference, wheel_limited, monkeypatch):
    ctrl = LinearMPC(model, reference, wheel_limited)
    t = 1.0
    X, _ = horizon(ctrl.problem, t)
    first = ctrl.step(X[:, 0], t)
    assert first.status is Status.SOLVED
    infeasible(monkeypatch, ctrl)
    res = ctrl.step(X[:, 1], t + DT)
    assert res.status is Status.INFEASIBLE_FALLBACK, res.message
    assert "INFEASIBLE" in res.message and res.failures == 1 and math.isnan(res.cost)
    np.testing.assert_allclose(res.u, first.u_pred[1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(res.x_pred[0], X[:, 1], rtol=0, atol=1e-12)
    # a second failure in a row keeps walking along the last good plan
    again = ctrl.step(X[:, 2], t + 2 * DT)
    assert again.status is Status.INFEASIBLE_FALLBACK and again.failures == 2
    np.testing.assert_allclose(again.u, first.u_pred[2], rtol=0, atol=1e-15)


def test_a_failed_first_step_falls_back_to_the_clipped_feedforward(model, reference, wheel_limited, monkeypatch):
    cfg = wheel_limited
    ctrl = LinearMPC(model, reference, cfg)
    infeasible(monkeypatch, ctrl)
    t = 1.0
    X, _ = horizon(ctrl.problem, t)
    res = ctrl.step(X[:, 0], t)
    assert res.status is Status.INFEASIBLE_FALLBACK
    u_ff = np.asarray(zoh_feedforward(model, reference, DT, cfg.reference_mode, cfg.feedforward_rule)(t)).ravel()
    assert np.abs(u_ff).max() > cfg.torque_limit  # so the clipping is visible
    np.testing.assert_allclose(res.u, np.clip(u_ff, -cfg.torque_limit, cfg.torque_limit), rtol=0, atol=1e-15)
    assert "the fallback's inputs clipped to the bound" in res.message


def test_a_failed_step_raises_when_asked(model, reference, wheel_limited, monkeypatch):
    ctrl = LinearMPC(model, reference, wheel_limited, on_failure="raise")
    infeasible(monkeypatch, ctrl)
    X, _ = horizon(ctrl.problem, 1.0)
    with pytest.raises(SolverFailure, match="lmpc failed at t=1.0000"):
        ctrl.step(X[:, 0], 1.0)
    assert ctrl.failures == 1
    ctrl.reset()
    assert ctrl.failures == 0


# --------------------------------------------------------------------------- bad input and options
@pytest.fixture(scope="module")
def default_ctrl(model, reference):
    return LinearMPC(model, reference, MPCConfig(dt=DT))


@pytest.mark.parametrize("x, match", [
    (np.array([1.0, 0.9, np.nan, 0.3, 0.0]), "x must be finite"),
    (np.zeros(4), r"x must have 5 entries.*\(4,\)"),
    (np.zeros((5, 2)), r"x must have 5 entries"),
])
def test_bad_state_is_rejected(default_ctrl, x, match):
    with pytest.raises(ValueError, match=match):
        default_ctrl.step(x, 0.0)


def test_bad_time_is_rejected(default_ctrl):
    with pytest.raises(ValueError, match="t must be a finite number"):
        default_ctrl.step(np.zeros(5), float("nan"))


def test_unknown_option_lists_the_allowed_ones(model, reference):
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['tol'\].*allowed: \[.*'eps_abs'"):
        LinearMPC(model, reference, options={"tol": 1e-6})


@pytest.mark.parametrize("options, match", [
    ({"eps_abs": -1.0}, "'eps_abs'.*positive"),
    ({"eps_rel": "small"}, "'eps_rel'.*number"),
    ({"max_iter": 0}, "'max_iter'.*>= 1"),
    ({"check_termination": 2.5}, "'check_termination'.*integer"),
    ({"polish": 1}, "'polish'.*bool"),
])
def test_bad_option_values_are_rejected(model, reference, options, match):
    with pytest.raises(ValueError, match=match):
        LinearMPC(model, reference, options=options)


def test_every_option_is_documented_and_defaults_follow_the_design():
    for opt in OSQP_OPTIONS.values():
        assert isinstance(opt.default, opt.type) and opt.help
    assert OSQP_OPTIONS["eps_abs"].default == OSQP_OPTIONS["eps_rel"].default == 1e-4
    assert OSQP_OPTIONS["check_termination"].default == 5 and OSQP_OPTIONS["polish"].default is False


def test_bad_failure_policy_is_rejected(model, reference):
    with pytest.raises(ValueError, match="on_failure='ignore'"):
        LinearMPC(model, reference, on_failure="ignore")


# --------------------------------------------------------------------------- python-control and OSQP calls
def test_linearisation_is_a_discrete_state_space_of_the_jacobians(default_ctrl):
    t = 4.2
    sys = default_ctrl.linearisation(t)
    assert sys.isdtime(strict=True) and sys.dt == DT
    assert sys.A.shape == (5, 5) and sys.B.shape == (5, 2)
    np.testing.assert_array_equal(sys.C, np.eye(5))
    np.testing.assert_array_equal(sys.D, np.zeros((5, 2)))
    X, U = horizon(default_ctrl.problem, t)
    A, B = (np.asarray(m) for m in default_ctrl.problem.jacobians(X[:, 0], U[:, 0]))
    np.testing.assert_allclose(sys.A, A, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(sys.B, B, rtol=1e-14, atol=1e-14)


def test_direct_osqp_calls_match_the_public_interface(model, reference):
    cfg = MPCConfig(dt=DT, torque_limit=1e-3)
    direct, public = LinearMPC(model, reference, cfg), LinearMPC(model, reference, cfg)
    public.backend._qp = OSQPCalls(public.backend.solver, direct=False)
    assert not public.backend._qp.direct
    X, _ = horizon(direct.problem, 0.0)
    x = X[:, 0] + OFFSET
    plant = Plant(model, DT)
    for k in range(5):
        a, b = direct.step(x, k * DT), public.step(x, k * DT)
        assert a.status == b.status and a.iterations == b.iterations
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.x_pred, b.x_pred)
        x = plant.step(x, a.u)


# --------------------------------------------------------------------------- closed loop
def test_tracks_the_figure_eight_on_the_nominal_plant(model, reference):
    ctrl = LinearMPC(model, reference, MPCConfig(dt=DT))
    times, states, results, x_ref = closed_loop(ctrl, model, reference)
    error = np.hypot(*(states[:, :2] - x_ref[:, :2]).T)
    rms = np.sqrt(np.mean(error[times >= 2.0] ** 2))
    assert rms <= 1e-4  # 0.1 mm
    assert error[0] == pytest.approx(np.hypot(0.05, 0.05))
    assert all(r.status is Status.SOLVED for r in results)
    first = results[0]
    assert first.x_pred.shape == (21, 5) and first.u_pred.shape == (20, 2) and first.t == 0.0
    assert np.isfinite(first.cost) and first.cost > 0 and first.solve_time > 0 and ctrl.name == "lmpc"
