"""Nonlinear MPC: independent LTV answer, feedforward, bounds, failure policy, solvers agreeing."""

import dataclasses
import os

import numpy as np
import pytest

from models import Plant, circle, diff_drive, figure_eight, sample_reference, zoh_feedforward
from mpc import MPCConfig, NonlinearMPC, SolverFailure, Status
from mpc.nonlinear import SOLVERS

MODEL = diff_drive()
REF = figure_eight()
CFG = MPCConfig()
OFFSET = np.array([0.05, -0.05, 0.2, 0.0, 0.0])


def reference_state(t: float) -> np.ndarray:
    return sample_reference(MODEL, REF, [t]).state[0]


def ltv_first_input(ctrl: NonlinearMPC, x0: np.ndarray, t: float) -> np.ndarray:
    """Unconstrained LTV optimum along (x_ref, u_ff) by dense least squares, written here independently."""
    pr, N = ctrl.problem, ctrl.config.horizon
    X_ref, U_ff = (np.asarray(a) for a in pr.horizon_reference(t))
    X_ref[2] += 2 * np.pi * np.round((x0[2] - X_ref[2, 0]) / (2 * np.pi))
    nx, nu = 5, 2
    # dx_k = Phi_k dx_0 + sum_j G_kj du_j + d_k (d: accumulated defects of the reference)
    Phi, G, d = [np.eye(nx)], [np.zeros((nx, nu * N))], [np.zeros(nx)]
    for k in range(N):
        A, B = (np.asarray(m) for m in pr.jacobians(X_ref[:, k], U_ff[:, k]))
        defect = np.asarray(pr.F(X_ref[:, k], U_ff[:, k])).ravel() - X_ref[:, k + 1]
        Gk = A @ G[-1]
        Gk[:, nu * k: nu * (k + 1)] += B
        Phi.append(A @ Phi[-1])
        G.append(Gk)
        d.append(A @ d[-1] + defect)
    dx0 = x0 - X_ref[:, 0]
    P = pr.terminal_matrix(t + N * ctrl.config.dt, X_ref[2, N])
    rows, rhs = [], []
    for k in range(N + 1):
        W = _sqrt(P if k == N else pr.Q)
        rows.append(W @ G[k])
        rhs.append(-W @ (Phi[k] @ dx0 + d[k]))
    Rs = _sqrt(pr.R)
    for k in range(N):
        sel = np.zeros((nu, nu * N))
        sel[:, nu * k: nu * (k + 1)] = np.eye(nu)
        rows.append(Rs @ sel)
        rhs.append(np.zeros(nu))
    du = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    return U_ff[:, 0] + du[:nu]


def _sqrt(W):
    w, V = np.linalg.eigh(W)
    return (V * np.sqrt(np.clip(w, 0, None))).T


@pytest.mark.parametrize("solver,rtol", [("ipopt", 2e-3), ("rti", 1e-8)])
def test_first_input_matches_unconstrained_ltv_optimum(solver, rtol):
    """RTI's first QP is linearised at (x_ref, u_ff): it is the LTV problem, so they agree to round-off.
    IPOPT solves the nonlinear problem: it agrees to second order in the 1e-4 initial error."""
    cfg = dataclasses.replace(CFG, torque_limit=np.inf)
    options = {"tol": 1e-10} if solver == "ipopt" else {}
    ctrl = NonlinearMPC(MODEL, REF, cfg, solver=solver, options=options)
    t = 4.0
    x0 = reference_state(t) + 1e-4 * np.array([1.0, -0.5, 2.0, 0.3, -1.0])
    u = ctrl.step(x0, t).u
    u_ltv = ltv_first_input(ctrl, x0, t)
    u_ff = np.asarray(zoh_feedforward(MODEL, REF, cfg.dt)(t)).ravel()
    np.testing.assert_allclose(u - u_ff, u_ltv - u_ff, rtol=rtol, atol=1e-14)
    assert np.abs(u - u_ff).max() > 1e-6  # the check is not vacuous


@pytest.mark.parametrize("solver", ["ipopt", "rti"])
def test_on_reference_torques_stay_near_feedforward(solver):
    """Exact reference, nominal plant, start on the reference: corrections < 1 % of the peak feedforward."""
    ctrl = NonlinearMPC(MODEL, REF, CFG, solver=solver)
    plant = Plant(MODEL, CFG.dt)
    ff = zoh_feedforward(MODEL, REF, CFG.dt)
    peak = np.abs(sample_reference(MODEL, REF, np.arange(910) * CFG.dt).torque).max()
    x = reference_state(0.0)
    worst = 0.0
    for k in range(300):
        t = k * CFG.dt
        r = ctrl.step(x, t)
        assert r.status is Status.SOLVED
        worst = max(worst, np.abs(r.u - np.asarray(ff(t)).ravel()).max())
        x = plant.step(x, r.u)
    assert worst < 0.01 * peak


@pytest.mark.parametrize("solver", SOLVERS)
def test_solvers_agree_and_respect_bounds_under_saturation(solver):
    cfg = dataclasses.replace(CFG, torque_limit=1.0e-3, horizon=10)
    ctrl = NonlinearMPC(MODEL, REF, cfg, solver=solver)
    plant = Plant(MODEL, cfg.dt)
    x = reference_state(0.0) + OFFSET
    us, statuses = [], []
    for k in range(60):
        r = ctrl.step(x, k * cfg.dt)
        assert r.x_pred.shape == (11, 5) and r.u_pred.shape == (10, 2)
        us.append(r.u)
        statuses.append(r.status)
        x = plant.step(x, r.u)
    us = np.array(us)
    assert np.abs(us).max() <= 1.0e-3  # exactly, nothing beyond the bound
    assert np.isclose(np.abs(us).max(), 1.0e-3, rtol=1e-6)  # the bound was active
    assert all(s.ok for s in statuses)
    ref_ctrl = NonlinearMPC(MODEL, REF, cfg, solver="ipopt", options={"tol": 1e-9})
    u0 = ref_ctrl.step(reference_state(0.0) + OFFSET, 0.0).u
    u0_solver = NonlinearMPC(MODEL, REF, cfg, solver=solver).step(reference_state(0.0) + OFFSET, 0.0).u
    if solver != "rti":  # a full solve converges to the same optimum
        np.testing.assert_allclose(u0_solver, u0, atol=1e-7)


def test_rti_closed_loop_cost_close_to_full_solve():
    """RTI's closed-loop cost within 5 % of IPOPT's (2 s from the offset start)."""
    costs = {}
    for solver in ("ipopt", "rti"):
        ctrl = NonlinearMPC(MODEL, REF, CFG, solver=solver)
        plant = Plant(MODEL, CFG.dt)
        x = reference_state(0.0) + OFFSET
        total = 0.0
        for k in range(60):
            t = k * CFG.dt
            r = ctrl.step(x, t)
            e = x - reference_state(t)
            e[2] = np.angle(np.exp(1j * e[2]))
            du = r.u - np.asarray(zoh_feedforward(MODEL, REF, CFG.dt)(t)).ravel()
            total += e @ ctrl.problem.Q @ e + du @ ctrl.problem.R @ du
            x = plant.step(x, r.u)
        costs[solver] = total
    assert abs(costs["rti"] - costs["ipopt"]) <= 0.05 * costs["ipopt"]


def test_heading_in_any_branch_gives_the_same_input():
    x = reference_state(2.0) + OFFSET
    a = NonlinearMPC(MODEL, REF, CFG, solver="ipopt").step(x, 2.0)
    x2 = x.copy()
    x2[2] += 4 * np.pi
    b = NonlinearMPC(MODEL, REF, CFG, solver="ipopt").step(x2, 2.0)
    np.testing.assert_allclose(b.u, a.u, atol=1e-9)
    np.testing.assert_allclose(b.x_pred[:, 2] - 4 * np.pi, a.x_pred[:, 2], atol=1e-7)
    assert b.x_pred[0, 2] == pytest.approx(x2[2])


def test_iteration_cap_zero_falls_back_and_loop_finishes():
    ctrl = NonlinearMPC(MODEL, REF, CFG, solver="ipopt", options={"max_iter": 0})
    ff = zoh_feedforward(MODEL, REF, CFG.dt)
    plant = Plant(MODEL, CFG.dt)
    x = reference_state(0.0) + OFFSET
    for k in range(5):
        r = ctrl.step(x, k * CFG.dt)
        assert r.status is Status.FAILED_FALLBACK
        assert r.failures == k + 1
        np.testing.assert_allclose(r.u, np.clip(np.asarray(ff(k * CFG.dt)).ravel(), -ctrl.problem.torque_limit,
                                                ctrl.problem.torque_limit))
        x = plant.step(x, r.u)
    with pytest.raises(SolverFailure, match="nmpc-ipopt failed"):
        NonlinearMPC(MODEL, REF, CFG, solver="ipopt", options={"max_iter": 0},
                     on_failure="raise").step(reference_state(0.0) + OFFSET, 0.0)


def test_consecutive_failures_walk_along_the_last_good_plan():
    ctrl = NonlinearMPC(MODEL, REF, CFG, solver="ipopt")
    x = reference_state(0.0) + OFFSET
    first = ctrl.step(x, 0.0)
    assert first.status is Status.SOLVED
    failing = type(ctrl.backend)(ctrl.problem, {**ctrl.options, "max_iter": 0})  # same problem, capped solver
    failing.keep((ctrl.backend._w_prev, None, None))
    ctrl.backend = failing
    for k in (1, 2, 3):
        r = ctrl.step(x, k * CFG.dt)
        assert r.status is Status.FAILED_FALLBACK and r.failures == k
        np.testing.assert_allclose(r.u, first.u_pred[k], rtol=1e-12)
    assert np.abs(first.u_pred[3] - first.u_pred[-1]).max() > 1e-4  # not the feedforward tail


def test_clock_jitter_keeps_the_warm_start():
    exact = NonlinearMPC(MODEL, REF, CFG, solver="ipopt")
    jittery = NonlinearMPC(MODEL, REF, CFG, solver="ipopt")
    plant = Plant(MODEL, CFG.dt)
    x = reference_state(0.0) + OFFSET
    iters = {"exact": [], "jittery": []}
    for k in range(6):
        a = exact.step(x, k * CFG.dt)
        b = jittery.step(x, k * CFG.dt + (1e-6 if k % 2 else -1e-6))
        iters["exact"].append(a.iterations)
        iters["jittery"].append(b.iterations)
        x = plant.step(x, a.u)
    assert sum(iters["jittery"][1:]) <= sum(iters["exact"][1:]) + 2
    assert iters["exact"][0] > 2 * max(iters["exact"][1:])  # warm starts really are cheaper


def test_acceptable_level_is_reported_inexact():
    ctrl = NonlinearMPC(MODEL, REF, CFG, solver="ipopt", options={"tol": 1e-300, "max_iter": 60})
    r = ctrl.step(reference_state(0.0) + OFFSET, 0.0)
    assert r.message == "Solved_To_Acceptable_Level"
    assert r.status is Status.SOLVED_INEXACT and r.status.ok


def test_rti_qp_failure_falls_back():
    """QP iteration cap 0 with an active bound (no active-set Riccati passes): the QP fails, fallback."""
    cfg = dataclasses.replace(CFG, torque_limit=2e-4)
    ctrl = NonlinearMPC(MODEL, REF, cfg, solver="rti", options={"max_qp_iter": 0, "active_set_iter": 0})
    r = ctrl.step(reference_state(0.0) + OFFSET, 0.0)
    assert r.status is Status.FAILED_FALLBACK
    u_ff = np.asarray(zoh_feedforward(MODEL, REF, cfg.dt)(0.0)).ravel()
    np.testing.assert_allclose(r.u, np.clip(u_ff, -2e-4, 2e-4), rtol=1e-12)  # cold: clipped feedforward


def test_bad_inputs_rejected_before_the_solver():
    ctrl = NonlinearMPC(MODEL, REF, CFG, solver="rti")
    with pytest.raises(ValueError, match="x must be finite"):
        ctrl.step([0, 0, np.nan, 0, 0], 0.0)
    with pytest.raises(ValueError, match="x must have 5 entries"):
        ctrl.step([0, 0, 0], 0.0)
    with pytest.raises(ValueError, match="t must be a finite"):
        ctrl.step(np.zeros(5), float("nan"))
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['maxiter'\].*allowed"):
        NonlinearMPC(MODEL, REF, CFG, solver="ipopt", options={"maxiter": 3})
    with pytest.raises(ValueError, match=r"solver='snopt'"):
        NonlinearMPC(MODEL, REF, CFG, solver="snopt")
    with pytest.raises(ValueError, match="option 'tol' of solver 'ipopt' must be"):
        NonlinearMPC(MODEL, REF, CFG, solver="ipopt", options={"tol": "small"})
    with pytest.raises(ValueError, match="on_failure"):
        NonlinearMPC(MODEL, REF, CFG, on_failure="ignore")


@pytest.mark.parametrize("kwargs,match", [
    ({"horizon": 0}, "horizon"),
    ({"dt": -0.1}, "dt"),
    ({"Q": np.ones((4, 4))}, "Q must be 5 x 5"),
    ({"Q": -np.eye(5)}, "positive semidefinite"),
    ({"R": np.zeros((2, 2))}, "R must be positive definite"),
    ({"R": np.array([[1.0, 2.0], [0.0, 1.0]])}, "symmetric"),
    ({"Q_terminal": np.full((5, 5), np.nan)}, "finite"),
    ({"torque_limit": 0.0}, "torque_limit"),
    ({"state_upper": [1, 2, 3]}, "state_upper"),
    ({"integrator": "rk45"}, "integrator"),
    ({"feedforward_rule": "end"}, "feedforward_rule"),
])
def test_config_validation(kwargs, match):
    """Bad values raise at construction, sizes that do not fit the model when resolved against it."""
    with pytest.raises(ValueError, match=match):
        MPCConfig(**kwargs).resolved(MODEL)


def test_feedforward_switch_and_reset():
    off = NonlinearMPC(MODEL, REF, dataclasses.replace(CFG, feedforward=False), solver="ipopt")
    X_ref, U_ff = (np.asarray(a) for a in off.problem.horizon_reference(1.0))
    assert np.all(U_ff == 0)
    on = NonlinearMPC(MODEL, REF, CFG, solver="ipopt")
    x = reference_state(1.0)
    assert np.abs(on.step(x, 1.0).u - off.step(x, 1.0).u).max() > 1e-5  # feedforward changes the answer
    on.step(x, 1.0 + CFG.dt)
    on.reset()
    after_reset = on.step(x + OFFSET, 5.0)
    fresh = NonlinearMPC(MODEL, REF, CFG, solver="ipopt").step(x + OFFSET, 5.0)
    np.testing.assert_allclose(after_reset.u, fresh.u, rtol=1e-10)
    assert after_reset.iterations == fresh.iterations and after_reset.failures == 0


def test_wheel_speed_and_soft_state_bounds():
    samples = sample_reference(MODEL, REF, np.arange(910) * CFG.dt)
    need = np.array([np.abs(np.asarray(MODEL.wheel_speeds(s)).ravel()).max() for s in samples.state])
    # where the needed wheel speed grows fastest over a horizon; the limit halfway up
    k = int(np.argmax(need[10:] - need[:-10]))
    wheel_limit = 0.5 * (need[k] + need[k + 10])
    v_limit = samples.state[k: k + 11, 3].max() - 0.002
    cfg = dataclasses.replace(CFG, wheel_speed_limit=wheel_limit, horizon=10,
                              state_upper=[np.inf, np.inf, np.inf, v_limit, np.inf])
    x = samples.state[k]
    for solver in ("ipopt", "rti"):  # rti: the general QP path (the constraints are active)
        ctrl = NonlinearMPC(MODEL, REF, cfg, solver=solver)
        r = ctrl.step(x, samples.t[k])
        assert r.status.ok, r.message
        speeds = np.array([np.asarray(MODEL.wheel_speeds(xk)).ravel() for xk in r.x_pred[1:]])
        assert np.abs(speeds).max() <= wheel_limit + 1e-6
        assert np.abs(speeds).max() >= wheel_limit - 1e-3  # the limit is active
        assert r.x_pred[:, 3].max() <= v_limit + 1e-4  # soft bound nearly met (large penalty)
    # (the RTI's general QP: at N = 10 condensed onto the inputs and slacks with its path rows, DAQP)
    assert r.message.startswith("sparse QP condensed with its path rows"), r.message


def test_rti_takes_the_riccati_path_when_the_constraints_are_inactive():
    """Wheel-speed and soft state bounds that the plan does not touch: the Riccati sweep is the QP's optimum."""
    loose = dataclasses.replace(CFG, wheel_speed_limit=1e3, state_upper=[np.inf, np.inf, np.inf, 10.0, np.inf])
    x = reference_state(3.0) + 0.2 * OFFSET
    fast = NonlinearMPC(MODEL, REF, loose, solver="rti").step(x, 3.0)
    plain = NonlinearMPC(MODEL, REF, CFG, solver="rti").step(x, 3.0)
    assert fast.message.startswith("Riccati solution") and fast.status is Status.SOLVED
    np.testing.assert_allclose(fast.u, plain.u, rtol=1e-9, atol=1e-15)
    # an active torque bound: the active-set Riccati method (the wheel rows hold), or the general QP
    tight = dataclasses.replace(CFG, wheel_speed_limit=1e3, torque_limit=1e-3)
    qp = NonlinearMPC(MODEL, REF, tight, solver="rti", options={"qp_solver": "daqp", "active_set_iter": 0,
                                                                  "bounded_qp": "sparse"}).step(
        x + OFFSET, 3.0)
    assert qp.message.startswith("QP KKT") and qp.status is Status.SOLVED, qp.message
    clamped = NonlinearMPC(MODEL, REF, tight, solver="rti").step(x + OFFSET, 3.0)
    assert clamped.message.startswith("active-set Riccati") and clamped.status is Status.SOLVED, clamped.message
    np.testing.assert_allclose(clamped.u_pred, qp.u_pred, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_codegen_matches_interpreted(tmp_path, monkeypatch):
    """Compiled into a fresh cache folder (so the compiler really runs), then loaded from it."""
    monkeypatch.setenv("WMR_MPC_CACHE", str(tmp_path))
    cfg = dataclasses.replace(CFG, horizon=5, torque_limit=1e-3)  # the bound is active: the bounded QP runs too
    messages = set()
    for options in ({}, {"active_set_iter": 0}):  # the active-set Riccati method, the condensed QP
        plain = NonlinearMPC(MODEL, REF, cfg, solver="rti", options=options)
        compiled = NonlinearMPC(MODEL, REF, cfg, solver="rti", options={**options, "codegen": True})
        x = reference_state(0.5) + OFFSET
        for k in range(3):
            a, b = plain.step(x, 0.5 + k * cfg.dt), compiled.step(x, 0.5 + k * cfg.dt)
            np.testing.assert_allclose(b.u, a.u, rtol=1e-10, atol=1e-15)
            np.testing.assert_allclose(b.x_pred, a.x_pred, rtol=1e-10, atol=1e-12)
            assert a.message == b.message
            messages.add(a.message.split(":")[0].split(" (")[0])
    assert {"condensed QP", "active-set Riccati"} <= messages, messages
    # shifted steps (the Jacobians and reference of the step before), along a plant from the reference
    plant, x_k, shifted = Plant(MODEL, cfg.dt, method="rk4", steps=2), reference_state(0.5), 0
    for k in range(6):
        shifted += compiled.backend.shifted_step(0.5 + k * cfg.dt, k > 0)
        a, b = plain.step(x_k, 0.5 + k * cfg.dt), compiled.step(x_k, 0.5 + k * cfg.dt)
        np.testing.assert_allclose(b.u, a.u, rtol=1e-10, atol=1e-15)
        x_k = plant.step(x_k, a.u)
    assert shifted >= 3
    # preparation (fresh and shifted), feedback sweep, both in one (fresh and shifted, and their clamped
    # twins), the active-set pass, condensing and rollout of the bounded QP, the replan, the horizon reference
    assert len(list(tmp_path.glob("*.so"))) == 12
    again = NonlinearMPC(MODEL, REF, cfg, solver="rti", options={"codegen": True})  # from the cache
    np.testing.assert_allclose(again.step(x, 0.5).u, plain.step(x, 0.5).u, rtol=1e-10, atol=1e-15)
    # A damaged cache (truncated, garbage, empty library) is rebuilt, not loaded (that was SIGBUS). The
    # damage is done under new names (fresh inodes: the libraries stay mapped in this process) and a fresh
    # process loads the cache.
    import subprocess
    import sys

    libs = sorted(tmp_path.glob("*.so"))
    data = libs[0].read_bytes()
    for lib, content in zip(libs, (data[: len(data) // 3], b"not a shared library", b"")):
        damaged = lib.with_suffix(".damaged")
        damaged.write_bytes(content)
        damaged.replace(lib)
    child = (
        "import numpy as np; from models import diff_drive, figure_eight; from mpc import MPCConfig, NonlinearMPC;"
        f"c = NonlinearMPC(diff_drive(), figure_eight(), MPCConfig(horizon=5, torque_limit=1e-3), solver='rti',"
        f" options={{'codegen': True}}); print(repr(c.step(np.array({list(x)!r}), 0.5).u.tolist()))")
    done = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "WMR_MPC_CACHE": str(tmp_path)})
    assert done.returncode == 0, done.stderr[-2000:]
    np.testing.assert_allclose(eval(done.stdout.strip()), plain.step(x, 0.5).u, rtol=1e-10, atol=1e-15)
    assert libs[0].read_bytes() == data and len(list(tmp_path.glob("*.so"))) == 12


@pytest.mark.parametrize("coordinates", ["geometric", "mass"])
def test_tracks_a_circle_in_either_coordinates(coordinates):
    """Another reference and the geometric-centre model: from the offset start, 0.1 mm after 2 s."""
    from experiments.metrics import compute_metrics
    from experiments.runner import run_closed_loop, start_state

    model, ref = diff_drive(coordinates=coordinates), circle()
    ctrl = NonlinearMPC(model, ref, CFG, solver="rti")
    rec = run_closed_loop(ctrl, model, ref, 200, CFG.dt, x0=start_state(model, ref, tuple(OFFSET[:3])))
    assert rec.failures == 0
    assert compute_metrics(rec).rms_position_error_after_2s_m < 1e-4


def test_rti_prepare_then_feedback_equals_one_call_step():
    """Preparation ahead of the measurement (prepare(t), then step) gives the same plan as a plain step."""
    plain = NonlinearMPC(MODEL, REF, CFG, solver="rti")
    split = NonlinearMPC(MODEL, REF, CFG, solver="rti")
    plant = Plant(MODEL, CFG.dt)
    x = reference_state(0.0) + OFFSET
    for k in range(20):
        t = k * CFG.dt
        split.prepare(t)
        a, b = plain.step(x, t), split.step(x, t)
        np.testing.assert_allclose(b.u, a.u, rtol=1e-12, atol=1e-16)
        np.testing.assert_allclose(b.x_pred, a.x_pred, rtol=1e-12, atol=1e-14)
        x = plant.step(x, a.u)
    with pytest.raises(ValueError, match="preparation phase of solver='rti'"):
        NonlinearMPC(MODEL, REF, CFG, solver="ipopt").prepare(0.0)


def test_fatrop_messages_say_what_its_return_codes_mean():
    x = reference_state(0.0) + OFFSET
    solved = NonlinearMPC(MODEL, REF, CFG, solver="fatrop").step(x, 0.0)
    capped = NonlinearMPC(MODEL, REF, CFG, solver="fatrop", options={"max_iter": 1}).step(x, 0.0)
    assert solved.message.startswith("fatrop return code 0: solved") and solved.status is Status.SOLVED
    assert capped.message.startswith("fatrop return code 1: stopped before convergence")
    assert capped.status is Status.FAILED_FALLBACK
