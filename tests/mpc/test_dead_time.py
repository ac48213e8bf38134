"""The drive in every MPC (mpc.actuation): dead-time compensation, the rate limit, the actuator lag.

Checked against independent answers: a delayed plant under compensation is the
undelayed closed loop shifted by the delay; the applied torques of a
rate-limited loop, read from the plant, keep the limit; the command
feedforward drives a lagged plant along the reference.
"""

import numpy as np
import pytest

from models import diff_drive, figure_eight, sample_reference
from models.integrate import Plant
from mpc import MPCConfig, TrackingProblem, make_controller

DT = 0.033
SETTINGS = [("nmpc", "rti"), ("lmpc", None), ("nmpc", "ipopt")]
OFFSET = np.array([0.01, -0.01, 0.05, 0.0, 0.0])
#: A fixed terminal weight: the Riccati table along the reference costs seconds to build and changes no claim here.
P = np.diag([1e5, 1e5, 100.0, 10.0, 0.1])


@pytest.fixture(scope="module")
def setup():
    model, reference = diff_drive(), figure_eight()
    x0 = sample_reference(model, reference, [0.0]).state[0] + OFFSET
    return model, reference, x0


def _loop(controller, plant, x, times):
    states, inputs = [x], []
    for t in times:
        u = controller.step(x, float(t)).u
        x = plant.step(x, u)
        states.append(x)
        inputs.append(u)
    return np.array(states), np.array(inputs)


@pytest.mark.parametrize("name, solver", SETTINGS)
def test_whole_sample_delay_under_compensation_is_the_undelayed_loop_shifted(setup, name, solver):
    model, reference, x0 = setup
    n, K = 2, 12
    config = MPCConfig(horizon=10, Q_terminal=P, input_delay=n * DT)
    delayed = make_controller(name, model, reference, config, solver=solver)
    ff0 = np.asarray(delayed.problem.horizon_reference(0.0)[1])[:, 0]  # what the cold controller takes as in flight
    plant = Plant(model, DT, "rk4", input_delay=n * DT, initial_input=ff0)
    xd, ud = _loop(delayed, plant, x0, np.arange(K) * DT)
    undelayed = make_controller(name, model, reference, MPCConfig(horizon=10, Q_terminal=P), solver=solver)
    xu, uu = _loop(undelayed, Plant(model, DT, "rk4"), xd[n], np.arange(K) * DT + n * DT)
    assert np.abs(ud - uu).max() < 1e-9 * np.abs(uu).max()
    assert np.abs(xd[n:] - xu[:K + 1 - n]).max() < 1e-9
    # and without compensation the loop is another one
    plain = make_controller(name, model, reference, MPCConfig(horizon=10, Q_terminal=P), solver=solver)
    plant.reset()
    _, up = _loop(plain, plant, x0, np.arange(K) * DT)
    assert np.abs(up - uu).max() > 1e-2 * np.abs(uu).max()


def test_fractional_delay_predicts_with_the_partial_sample(setup):
    model, reference, x0 = setup
    delay, K = 1.5 * DT, 12
    config = MPCConfig(horizon=10, Q_terminal=P, input_delay=delay)
    delayed = make_controller("nmpc", model, reference, config, solver="rti")
    ff0 = np.asarray(delayed.problem.horizon_reference(0.0)[1])[:, 0]
    plant = Plant(model, DT, "rk4", steps=4, input_delay=delay, initial_input=ff0)
    xd, ud = _loop(delayed, plant, x0, np.arange(K) * DT)
    # the undelayed loop from the state the delayed plant reaches at t = delay (ff0 held until then)
    start = Plant(model, delay, "rk4", steps=6).step(x0, ff0)
    undelayed = make_controller("nmpc", model, reference, MPCConfig(horizon=10, Q_terminal=P), solver="rti")
    _, uu = _loop(undelayed, Plant(model, DT, "rk4", steps=4), start, np.arange(K) * DT + delay)
    assert np.abs(ud - uu).max() < 1e-4 * np.abs(uu).max()  # RK4 over the split samples: not to round-off


@pytest.mark.parametrize("name, solver", SETTINGS)
def test_rate_limit_holds_on_the_applied_torques(setup, name, solver):
    model, reference, x0 = setup
    rate, K = 0.02, 20  # N m / s: 6.6e-4 N m per sample, below what the offset start asks for
    config = MPCConfig(horizon=10, Q_terminal=P, torque_rate_limit=rate)
    limited = make_controller(name, model, reference, config, solver=solver)
    ff0 = np.asarray(limited.problem.horizon_reference(0.0)[1])[:, 0]  # the last command of a cold start
    plant = Plant(model, DT, "rk4")
    _, u = _loop(limited, plant, x0, np.arange(K) * DT)
    applied = np.vstack([ff0, u])
    assert np.abs(np.diff(applied, axis=0)).max() <= rate * DT + 1e-9
    assert limited.failures == 0
    free = make_controller(name, model, reference, MPCConfig(horizon=10, Q_terminal=P), solver=solver)
    _, u_free = _loop(free, Plant(model, DT, "rk4"), x0, np.arange(K) * DT)
    assert np.abs(np.diff(np.vstack([ff0, u_free]), axis=0)).max() > 2 * rate * DT


def test_command_feedforward_drives_the_lagged_plant_along_the_reference(setup):
    model, reference, _ = setup
    T, K = 2 * DT, 60
    samples = sample_reference(model, reference, np.arange(K + 1) * DT)
    lagged = Plant(model, DT, "rk4", steps=4, actuator_time_constant=T, initial_input=samples.torque[0])
    errors = {}
    for label, config in (("command", MPCConfig(horizon=2, Q_terminal=P, actuator_time_constant=T)),
                          ("torque", MPCConfig(horizon=2, Q_terminal=P))):
        problem = TrackingProblem(model, reference, config)
        lagged.reset()
        x = samples.state[0]
        for k in range(K):
            x = lagged.step(x, np.asarray(problem.horizon_reference(k * DT)[1])[:, 0])
        errors[label] = float(np.hypot(*(x[:2] - samples.state[K, :2])))
    assert errors["command"] < 1e-4
    assert errors["torque"] > 10 * errors["command"]


def test_prediction_state_and_plan_shapes(setup):
    model, reference, x0 = setup
    config = MPCConfig(horizon=10, Q_terminal=P, input_delay=DT, actuator_time_constant=DT, torque_rate_limit=0.05)
    controller = make_controller("lmpc", model, reference, config)
    assert controller.problem.nx == model.nx + 2 * model.nu
    assert controller.problem.state_labels[model.nx:] == ("applied_tau_r", "applied_tau_l", "last_tau_r",
                                                          "last_tau_l")
    result = controller.step(x0, 0.0)
    assert result.status.ok and result.x_pred.shape == (11, model.nx) and result.u_pred.shape == (10, model.nu)
    with pytest.raises(ValueError, match="5"):
        controller.step(np.zeros(model.nx + 2), 0.033)


def test_rti_keeps_its_riccati_path_under_the_rate_limit(setup):
    model, reference, x0 = setup
    config = MPCConfig(horizon=10, Q_terminal=P, torque_rate_limit=0.02)
    controller = make_controller("nmpc", model, reference, config, solver="rti")
    plant, x, messages = Plant(model, DT, "rk4"), x0, []
    for k in range(20):
        result = controller.step(x, k * DT)
        messages.append(result.message)
        x = plant.step(x, result.u)
    on_riccati = [m for m in messages if m.startswith(("active-set Riccati", "Riccati solution"))]
    assert len(on_riccati) >= 18, messages  # (the cold first step may need the bounded QP)
    assert any("inputs on their bounds" in m for m in on_riccati)  # the rate limit was active, as a bound


def test_the_applied_torque_reference_averages_to_the_held_torque_over_its_sample(setup):
    """a_ref(t): under the held command u(t) the lag a(t + s) = u + (a_ref - u) exp(-s / T) has the held torque
    as its mean over the sample (checked by a 2,001-point trapezoid of the exact solution); the cost weighs
    that applied torque with R and the command with COMMAND_WEIGHT R."""
    from mpc.actuation import COMMAND_WEIGHT

    model, reference, _ = setup
    T = np.array([2 * DT, 3 * DT])
    config = MPCConfig(horizon=5, Q_terminal=P, actuator_time_constant=T)
    problem = TrackingProblem(model, reference, config)
    lag = problem.actuator.lag_index
    held_problem = TrackingProblem(model, reference, MPCConfig(horizon=5, Q_terminal=P))
    s = np.linspace(0.0, DT, 2001)
    for t in (0.3, 2.0, 7.7):
        X, U = (np.asarray(a) for a in problem.horizon_reference(t))
        held = np.asarray(held_problem.horizon_reference(t)[1])[:, 0]
        a_ref, u = X[lag, 0], U[:, 0]
        a = u[:, None] + (a_ref - u)[:, None] * np.exp(-s[None, :] / T[:, None])
        np.testing.assert_allclose(np.trapezoid(a, s, axis=1) / DT, held, rtol=1e-6, atol=1e-12)
        assert np.abs(u - held).max() > 1e-3 * np.abs(held).max()  # the command leads the torque: a real check
    R = np.asarray(config.resolved(model).R)
    np.testing.assert_array_equal(problem.Q[lag, lag], R)
    np.testing.assert_array_equal(problem.R, COMMAND_WEIGHT * R)
    np.testing.assert_array_equal(problem.Q[:model.nx, :model.nx], held_problem.Q)


def test_rti_rate_clamps_give_the_sparse_qp_solution(setup):
    """The active-set Riccati passes with inputs on their rate bounds (an affine clamp on the last command)
    solve the same QP as OSQP on the rows |u_k - u_{k-1}| <= r dt: the same plans, step after step."""
    model, reference, x0 = setup
    config = MPCConfig(horizon=10, Q_terminal=P, torque_rate_limit=0.02)
    riccati = make_controller("nmpc", model, reference, config, solver="rti", options={"active_set_iter": 200})
    sparse = make_controller("nmpc", model, reference, config, solver="rti",
                             options={"active_set_iter": 0, "qp_solver": "osqp"})
    plant, x, clamped, step = Plant(model, DT, "rk4"), x0, [], 0.02 * DT
    last = riccati.problem.horizon_reference(0.0)[1].full()[:, 0]  # the cold start's last command
    for k in range(8):
        a, b = riccati.step(x, k * DT), sparse.step(x, k * DT)
        assert a.status.ok and b.status.ok, (a.message, b.message)
        assert np.abs(a.u_pred - b.u_pred).max() < 1e-6 * step, (k, a.message, b.message)
        changes = np.abs(np.diff(np.vstack([last, a.u_pred]), axis=0))
        if a.message.startswith("active-set Riccati") and changes.max() > (1 - 1e-9) * step:
            clamped.append(k)  # settled with inputs on their rate bounds
        last, x = a.u, plant.step(x, a.u)
    assert clamped[:4] == [0, 1, 2, 3], clamped


def test_rti_sweep_under_a_rate_limit_costs_what_the_plain_one_costs(setup):
    """The last command enters no cost, so the unclamped Riccati sweep does not carry it: the fused shifted step
    of the rate-limited RTI has about the plain one's instructions (the rate-input form had twice as many)."""
    from mpc.backends.rti import RTIBackend, build_functions

    model, reference, _ = setup
    values = RTIBackend.options.validate({}, "test")
    counts = {}
    for label, rate in (("plain", None), ("rate", 0.02)):
        problem = TrackingProblem(model, reference, MPCConfig(horizon=10, Q_terminal=P, torque_rate_limit=rate))
        counts[label] = build_functions(problem, values, RTIBackend.options).whole_shifted.n_instructions()
    assert counts["rate"] < 1.25 * counts["plain"], counts
