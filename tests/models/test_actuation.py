"""The drive of a real robot in the plant (models.actuation through models.Plant) and late measurements.

Every effect is checked against an answer found another way: a whole-sample
delay against the undelayed plant fed the shifted commands, a fractional one
against a plant with a finer sample and a whole delay, the lag against its
closed form and an augmented ODE written here, the rate limit against its
ramp, the whole chain against one continuous CVODES integration of the
augmented ODE with the delayed, rate-limited command written as a function of
time. The defaults are compared bit for bit with the plant's integrator
rebuilt here as it was before the drive existed.
"""

import math

import casadi as ca
import numpy as np
import pytest

from models import PoseSensor, WheelEncoders, combine, diff_drive, discrete_map, simulate_continuous
from models.actuation import Drive
from models.integrate import DEFAULT_PLANT_TOLERANCE, Plant
from models.sensors import FullStateSensor, MeasurementQueue

MODEL = diff_drive()
DT = 0.033
X0 = np.array([0.2, -0.1, 0.5, 0.3, 2.0])
U_STEP = np.array([1.5e-3, -1.0e-3])
TIME_CONSTANT = np.array([0.02, 0.05])
TIGHT = 1e-14  # CVODES's tolerance where two integrations are compared to 1e-11
RATE_LIMIT = np.array([0.01, 0.02])  # N m / s: the step U_STEP takes 0.15 s and 0.05 s (4.5 and 1.5 samples)


def commands(k, seed=3):
    """k random commands (k, 2) of the size of the robot's torques."""
    return np.random.default_rng(seed).uniform(-2e-3, 2e-3, (k, 2))


def step_commands(k, k0, value=U_STEP):
    """Zeros for k0 samples, then ``value``."""
    u = np.zeros((k, 2))
    u[k0:] = value
    return u


def run(plant, x0, inputs, disturbances=None):
    """States (K + 1, nx) and the drive's applied torques of every sample (ends, starts, means: (K, nu) each)."""
    plant.reset()
    xs, ends, starts, means = [np.asarray(x0, dtype=float)], [], [], []
    for k, u in enumerate(inputs):
        xs.append(plant.step(xs[-1], u, None if disturbances is None else disturbances[k]))
        ends.append(plant.last_applied.end)
        starts.append(plant.last_applied.start)
        means.append(plant.last_applied.mean)
    return np.array(xs), np.array(ends), np.array(starts), np.array(means)


def old_plant_step(method, steps=1):
    """The plant's sample map as it was before the drive existed (same integrator, same options)."""
    if method == "cvodes":
        x = ca.SX.sym("x", MODEL.nx)
        u = ca.SX.sym("u", MODEL.nu)
        integ = ca.integrator("plant", "cvodes", {"x": x, "p": u, "ode": MODEL.forward(x, u)}, 0.0, DT,
                              {"abstol": DEFAULT_PLANT_TOLERANCE, "reltol": DEFAULT_PLANT_TOLERANCE,
                               "max_num_steps": 100000})
        return lambda x0, u0: np.asarray(integ(x0=x0, p=u0)["xf"]).ravel()
    f = discrete_map(MODEL, DT, method, steps)
    return lambda x0, u0: np.asarray(f(x0, u0)).ravel()


def augmented_lag_states(inputs, time_constant, x0, a0, disturbances=None):
    """CVODES on the augmented ODE x' = f(x, a + d), a' = (u - a) / T with u, d held over each sample."""
    x = ca.SX.sym("x", MODEL.nx)
    a = ca.SX.sym("a", MODEL.nu)
    u = ca.SX.sym("u", MODEL.nu)
    d = ca.SX.sym("d", MODEL.nu)
    ode = ca.vertcat(MODEL.forward(x, a + d), (u - a) / ca.DM(time_constant))
    integ = ca.integrator("augmented", "cvodes", {"x": ca.vertcat(x, a), "p": ca.vertcat(u, d), "ode": ode}, 0.0, DT,
                          {"abstol": TIGHT, "reltol": TIGHT, "max_num_steps": 100000})
    z = np.concatenate([x0, a0])
    out = [z]
    for k, uk in enumerate(inputs):
        dk = np.zeros(MODEL.nu) if disturbances is None else disturbances[k]
        z = np.asarray(integ(x0=z, p=np.concatenate([uk, dk]))["xf"]).ravel()
        out.append(z)
    out = np.array(out)
    return out[:, : MODEL.nx], out[1:, MODEL.nx:]


# ---------------------------------------------------------------------------------------------------------------
# defaults: the plant as before


@pytest.mark.parametrize("method,steps", [("cvodes", 1), ("rk4", 3), ("euler", 2)])
def test_defaults_are_bit_identical_to_the_plant_without_a_drive(method, steps):
    inputs = commands(12)
    disturbances = commands(12, seed=9) * 0.3
    old = old_plant_step(method, steps)
    expected = [X0]
    for u in inputs:
        expected.append(old(expected[-1], u))
    expected_disturbed = [X0]
    for u, d in zip(inputs, disturbances):
        expected_disturbed.append(old(expected_disturbed[-1], u + d))
    default = Plant(MODEL, DT, method=method, steps=steps)
    explicit = Plant(MODEL, DT, method=method, steps=steps, input_delay=0.0, actuator_time_constant=None,
                     torque_rate_limit=None, initial_input=None)
    assert default.drive.ideal and explicit.drive.ideal
    np.testing.assert_array_equal(default.simulate(X0, inputs), np.array(expected))
    states, ends, starts, means = run(explicit, X0, inputs)
    np.testing.assert_array_equal(states, np.array(expected))
    for applied in (ends, starts, means):
        np.testing.assert_array_equal(applied, inputs)
    states, ends, _, _ = run(explicit, X0, inputs, disturbances)
    np.testing.assert_array_equal(states, np.array(expected_disturbed))
    np.testing.assert_array_equal(ends, inputs)  # the drive's output: the disturbance is a load, not a command


def test_applied_torque_is_a_copy_of_the_command():
    plant = Plant(MODEL, DT)
    u = U_STEP.copy()
    plant.step(X0, u)
    u[0] = 99.0
    assert plant.last_applied.command[0] == U_STEP[0]
    assert not plant.last_applied.end.flags.writeable


# ---------------------------------------------------------------------------------------------------------------
# input delay


@pytest.mark.parametrize("n", [1, 3])
@pytest.mark.parametrize("initial", ["first", "zeros", "given"])
def test_whole_sample_delay_shifts_the_trajectory(n, initial):
    inputs = commands(15)
    init = {"first": None, "zeros": np.zeros(2), "given": np.array([4e-4, -7e-4])}[initial]
    held = inputs[0] if init is None else init
    delayed = Plant(MODEL, DT, input_delay=n * DT, initial_input=init)
    assert (delayed.drive.delay_samples, delayed.drive.delay_fraction) == (n, 0.0)
    shifted = np.vstack([np.tile(held, (n, 1)), inputs[:-n]])
    expected = Plant(MODEL, DT).simulate(X0, shifted)
    states, ends, starts, means = run(delayed, X0, inputs)
    np.testing.assert_array_equal(states, expected)  # the same integrator with the same inputs: bit for bit
    for applied in (ends, starts, means):
        np.testing.assert_array_equal(applied, shifted)
    # the commands sent but not yet applied: the last n
    np.testing.assert_array_equal(np.array(delayed.drive.in_flight), inputs[-n:])


def test_delay_typed_in_decimals_is_whole_samples():
    for delay, n in ((0.099, 3), (0.066, 2), (3 * 0.033, 3), (0.033, 1)):
        drive = Drive(2, 0.033, input_delay=delay)
        assert (drive.delay_samples, drive.delay_fraction) == (n, 0.0), delay


@pytest.mark.parametrize("parts,j", [(2, 1), (4, 1), (4, 3)])
@pytest.mark.parametrize("n", [0, 2])
def test_fractional_delay_equals_a_finer_sample_with_a_whole_delay(parts, j, n):
    """delay = (n + j / parts) dt is a whole (parts n + j) samples of dt / parts."""
    inputs = commands(12)
    init = np.array([4e-4, -7e-4])
    coarse = Plant(MODEL, DT, tol=TIGHT, input_delay=(n + j / parts) * DT, initial_input=init)
    assert coarse.drive.delay_samples == n and math.isclose(coarse.drive.delay_fraction, j / parts, rel_tol=1e-12)
    fine = Plant(MODEL, DT / parts, tol=TIGHT, input_delay=(parts * n + j) * DT / parts, initial_input=init)
    assert fine.drive.holds
    states, ends, starts, means = run(coarse, X0, inputs)
    fine_states, fine_ends, _, fine_means = run(fine, X0, np.repeat(inputs, parts, axis=0))
    err = np.abs(states - fine_states[::parts]).max()
    assert err < 1e-11, err  # the integration's error: 2e-10 at CVODES's 1e-12, 1e-11 at 1e-13, 2e-12 at 1e-14
    np.testing.assert_array_equal(ends, fine_ends[parts - 1 :: parts])
    np.testing.assert_array_equal(starts, fine_ends[::parts])
    np.testing.assert_allclose(means, fine_means.reshape(-1, parts, 2).mean(axis=1), rtol=1e-12, atol=1e-18)


def test_fractional_delay_splits_the_sample_into_two_holds():
    drive = Drive(2, 0.1, input_delay=0.13, initial_input=[0.0, 0.0])  # n = 1, f = 0.3
    u = [np.array([1.0, 2.0]), np.array([3.0, -1.0]), np.array([5.0, 0.5])]
    seen = [drive.advance(uk) for uk in u]
    # sample 2 applies u_0 over its first 0.03 s and u_1 over the remaining 0.07 s
    segments, applied = seen[2]
    assert [s.duration for s in segments] == pytest.approx([0.03, 0.07], abs=1e-15)
    np.testing.assert_array_equal(segments[0].set_point, u[0])
    np.testing.assert_array_equal(segments[1].set_point, u[1])
    np.testing.assert_allclose(applied.mean, 0.3 * u[0] + 0.7 * u[1], rtol=1e-14)
    # sample 0: before any command the initial input (zeros), then u_{-1} = zeros too
    np.testing.assert_array_equal(seen[0][1].end, [0.0, 0.0])
    np.testing.assert_allclose(seen[1][1].mean, 0.7 * u[0], rtol=1e-14)
    # in flight after sample 2: u_1 (half applied: sample 3 still starts with it) and u_2
    np.testing.assert_array_equal(np.array(drive.in_flight), np.array(u[1:]))
    drive.reset()
    assert drive.in_flight == ()


# ---------------------------------------------------------------------------------------------------------------
# first-order lag


def test_lag_follows_the_closed_form_step_response():
    k = 20
    plant = Plant(MODEL, DT, actuator_time_constant=TIME_CONSTANT, initial_input=[0.0, 0.0])
    _, ends, starts, means = run(plant, X0, np.tile(U_STEP, (k, 1)))
    t_end = DT * np.arange(1, k + 1)[:, None]
    np.testing.assert_allclose(ends, U_STEP * (1 - np.exp(-t_end / TIME_CONSTANT)), rtol=1e-13)
    np.testing.assert_allclose(starts, U_STEP * (1 - np.exp(-(t_end - DT) / TIME_CONSTANT)), rtol=1e-13, atol=0)
    # mean over [t, t + dt] of U (1 - exp(-s / T))
    expected_mean = U_STEP * (1 - TIME_CONSTANT / DT * (np.exp(-(t_end - DT) / TIME_CONSTANT)
                                                        - np.exp(-t_end / TIME_CONSTANT)))
    np.testing.assert_allclose(means, expected_mean, rtol=1e-12)


def test_lag_robot_response_equals_the_augmented_ode():
    inputs = commands(25)
    disturbances = commands(25, seed=5) * 0.2
    a0 = np.array([3e-4, -2e-4])
    plant = Plant(MODEL, DT, tol=TIGHT, actuator_time_constant=TIME_CONSTANT, initial_input=a0)
    states, ends, _, _ = run(plant, X0, inputs, disturbances)
    expected_states, expected_applied = augmented_lag_states(inputs, TIME_CONSTANT, X0, a0, disturbances)
    err = np.abs(states - expected_states).max()
    assert err < 2e-11, err  # 3e-10 with the plant at CVODES's default 1e-12, 8e-12 at 1e-14
    np.testing.assert_allclose(ends, expected_applied, rtol=0, atol=1e-13)  # CVODES's error on a ~1e-3 N m state
    # exact: a held command u_k moves the lag to u_k + (a_k - u_k) exp(-dt / T) over a sample
    exact, a = [], a0
    for u in inputs:
        a = u + (a - u) * np.exp(-DT / TIME_CONSTANT)
        exact.append(a)
    np.testing.assert_allclose(ends, np.array(exact), rtol=1e-12, atol=1e-18)


def test_lagged_rk4_plant_converges_with_order_four():
    """RK4 through the lag's closed form: the input is evaluated at the stages' times (else the order drops)."""
    inputs = commands(25)
    a0 = np.array([3e-4, -2e-4])
    expected, _ = augmented_lag_states(inputs, TIME_CONSTANT, X0, a0)
    errors = []
    for steps in (8, 16, 32):
        plant = Plant(MODEL, DT, method="rk4", steps=steps, actuator_time_constant=TIME_CONSTANT, initial_input=a0)
        errors.append(np.abs(run(plant, X0, inputs)[0] - expected).max())
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.abs(rates - 4) < 0.3), (errors, rates)


# ---------------------------------------------------------------------------------------------------------------
# rate limit


def test_rate_limit_turns_a_step_into_a_ramp_of_the_limit():
    k = 8
    plant = Plant(MODEL, DT, torque_rate_limit=RATE_LIMIT, initial_input=[0.0, 0.0])
    _, ends, starts, means = run(plant, X0, np.tile(U_STEP, (k, 1)))
    t = DT * np.arange(1, k + 1)[:, None]
    expected = np.sign(U_STEP) * np.minimum(RATE_LIMIT * t, np.abs(U_STEP))
    np.testing.assert_allclose(ends, expected, rtol=0, atol=1e-17)
    np.testing.assert_array_equal(starts[1:], ends[:-1])
    # while it ramps (before the sample where it meets the command), the slope is exactly the limit
    ramping = RATE_LIMIT * t < np.abs(U_STEP)
    slopes = np.abs(np.diff(np.vstack([np.zeros(2), ends]), axis=0)) / DT
    np.testing.assert_allclose(slopes[ramping], np.broadcast_to(RATE_LIMIT, ends.shape)[ramping], rtol=1e-12)
    # the mean of a ramp min(L s, U) over each sample
    def ramp_integral(s):
        reach = np.abs(U_STEP) / RATE_LIMIT
        return np.sign(U_STEP) * np.where(s < reach, 0.5 * RATE_LIMIT * s**2,
                                          0.5 * RATE_LIMIT * reach**2 + np.abs(U_STEP) * (s - reach))
    np.testing.assert_allclose(means, (ramp_integral(t) - ramp_integral(t - DT)) / DT, rtol=1e-12)


@pytest.mark.parametrize("delay", [0.0, 0.05])
def test_rate_limit_is_never_exceeded(delay):
    inputs = commands(60, seed=1) * 3  # steps of up to 1.2e-2 N m: far more than 0.01 N m / s * 0.033 s
    plant = Plant(MODEL, DT, method="rk4", input_delay=delay, torque_rate_limit=RATE_LIMIT)
    _, ends, starts, _ = run(plant, X0, inputs)
    np.testing.assert_array_equal(starts[1:], ends[:-1])
    changes = np.abs(np.diff(np.vstack([starts[:1], ends]), axis=0))
    assert np.all(changes <= RATE_LIMIT * DT + 1e-12), (changes / (RATE_LIMIT * DT)).max()
    assert np.any(changes >= RATE_LIMIT * DT * (1 - 1e-12), axis=0).all()  # and it is reached on both inputs


def test_rate_limited_robot_response_equals_a_continuous_integration():
    k = 10
    plant = Plant(MODEL, DT, torque_rate_limit=RATE_LIMIT, initial_input=[0.0, 0.0])
    states, _, _, _ = run(plant, X0, np.tile(U_STEP, (k, 1)))
    t = ca.SX.sym("t")
    ramp = ca.sign(ca.DM(U_STEP)) * ca.fmin(ca.DM(RATE_LIMIT) * t, ca.fabs(ca.DM(U_STEP)))
    expected = simulate_continuous(MODEL, X0, ca.Function("ramp", [t], [ramp]), DT * np.arange(k + 1))
    err = np.abs(states - expected).max()
    assert err < 1e-9, err


# ---------------------------------------------------------------------------------------------------------------
# the whole chain: delay -> rate limit -> lag


def test_delay_rate_limit_and_lag_together_equal_one_continuous_integration():
    k, k0, delay = 16, 2, 0.05  # the step is commanded at 0.066 s and reaches the drive at 0.116 s
    plant = Plant(MODEL, DT, input_delay=delay, torque_rate_limit=RATE_LIMIT, actuator_time_constant=TIME_CONSTANT,
                  initial_input=[0.0, 0.0])
    states, ends, _, _ = run(plant, X0, step_commands(k, k0))
    # independent: a' = (r(t) - a) / T with r the delayed step, slewed: sign(U) min(L (t - t_on)+, |U|)
    t = ca.SX.sym("t")
    x = ca.SX.sym("x", MODEL.nx)
    a = ca.SX.sym("a", MODEL.nu)
    t_on = k0 * DT + delay
    r = ca.sign(ca.DM(U_STEP)) * ca.fmin(ca.DM(RATE_LIMIT) * ca.fmax(t - t_on, 0), ca.fabs(ca.DM(U_STEP)))
    ode = ca.vertcat(MODEL.forward(x, a), (r - a) / ca.DM(TIME_CONSTANT))
    times = DT * np.arange(k + 1)
    integ = ca.integrator("chain", "cvodes", {"x": ca.vertcat(x, a), "t": t, "ode": ode}, 0.0, list(times[1:]),
                          {"abstol": 1e-13, "reltol": 1e-13, "max_num_steps": 1000000})
    z = np.asarray(integ(x0=np.concatenate([X0, np.zeros(2)]))["xf"]).T
    err_x = np.abs(states[1:] - z[:, : MODEL.nx]).max()
    err_a = np.abs(ends - z[:, MODEL.nx :]).max()
    assert err_x < 1e-9, err_x
    assert err_a < 1e-11, err_a
    assert np.all(ends[: k0 + 1] == 0.0)  # nothing applied before the delayed command arrives (within sample 3)
    assert np.all(ends[k0 + 1] != 0.0)


def test_reset_and_simulate_start_afresh():
    inputs = commands(10)
    kwargs = dict(input_delay=0.05, torque_rate_limit=RATE_LIMIT, actuator_time_constant=TIME_CONSTANT)
    plant = Plant(MODEL, DT, **kwargs)
    first = plant.simulate(X0, inputs)
    assert plant.last_applied is not None
    second = plant.simulate(X0, inputs)  # simulate resets: no command of the first run is in flight
    np.testing.assert_array_equal(first, second)
    np.testing.assert_array_equal(Plant(MODEL, DT, **kwargs).simulate(X0, inputs), first)
    plant.reset()
    assert plant.last_applied is None and plant.drive.in_flight == ()
    # without a reset the drive remembers: the same commands from the same state give another trajectory
    again = [first[-1]]
    for u in inputs:
        again.append(plant.step(again[-1], u))
    continued = [first[-1]]
    plant2 = Plant(MODEL, DT, **kwargs)
    plant2.simulate(X0, inputs)
    for u in inputs:
        continued.append(plant2.step(continued[-1], u))
    assert np.abs(np.array(again) - np.array(continued)).max() > 1e-6


def test_the_first_command_is_the_default_history_no_kick():
    """With the default initial input, a run at a constant command is the ideal plant's, whatever the drive."""
    inputs = np.tile(U_STEP, (8, 1))
    ideal = Plant(MODEL, DT).simulate(X0, inputs)
    drive = Plant(MODEL, DT, input_delay=0.05, torque_rate_limit=RATE_LIMIT, actuator_time_constant=TIME_CONSTANT)
    err = np.abs(drive.simulate(X0, inputs) - ideal).max()
    assert err < 1e-10, err


# ---------------------------------------------------------------------------------------------------------------
# bad arguments


@pytest.mark.parametrize("kwargs,match", [
    ({"input_delay": -0.01}, "input_delay must be a non-negative finite number"),
    ({"input_delay": float("nan")}, "input_delay must be a non-negative finite number"),
    ({"input_delay": math.inf}, "input_delay must be a non-negative finite number"),
    ({"input_delay": True}, "input_delay must be a non-negative finite number"),
    ({"input_delay": "0.1"}, "input_delay must be a non-negative finite number"),
    ({"input_delay": None}, "input_delay must be a non-negative finite number"),
    ({"actuator_time_constant": 0.0}, r"actuator_time_constant must be None, one positive finite number \(s\)"),
    ({"actuator_time_constant": -0.02}, "actuator_time_constant must be"),
    ({"actuator_time_constant": float("nan")}, "actuator_time_constant must be"),
    ({"actuator_time_constant": math.inf}, "actuator_time_constant must be"),
    ({"actuator_time_constant": True}, "actuator_time_constant must be"),
    ({"actuator_time_constant": [0.02, True]}, "actuator_time_constant must be"),
    ({"actuator_time_constant": "0.02"}, "actuator_time_constant must be"),
    ({"actuator_time_constant": [0.02, 0.0]}, "actuator_time_constant must be"),
    ({"actuator_time_constant": [0.02, 0.03, 0.04]}, r"actuator_time_constant must be.* or 2 of them.*got 3 numbers"),
    ({"actuator_time_constant": [0.02]}, "actuator_time_constant must be.*got 1 numbers"),
    ({"actuator_time_constant": np.ones((2, 2))}, "actuator_time_constant must be.*shape"),
    ({"torque_rate_limit": 0.0}, r"torque_rate_limit must be None, one positive finite number \(N m / s\)"),
    ({"torque_rate_limit": -1.0}, "torque_rate_limit must be"),
    ({"torque_rate_limit": float("nan")}, "torque_rate_limit must be"),
    ({"torque_rate_limit": math.inf}, "torque_rate_limit must be"),
    ({"torque_rate_limit": False}, "torque_rate_limit must be"),
    ({"torque_rate_limit": np.array([0.1, np.nan])}, "torque_rate_limit must be"),
    ({"torque_rate_limit": (0.1, 0.2, 0.3)}, "torque_rate_limit must be.*got 3 numbers"),
    ({"torque_rate_limit": {"right": 0.1}}, "torque_rate_limit must be"),
    ({"initial_input": [0.0, 0.0, 0.0]}, "initial_input must have 2 entries"),
    ({"initial_input": [np.nan, 0.0]}, "initial_input must be finite"),
    ({"initial_input": [True, 0.0]}, "initial_input must be real numbers"),
])
def test_bad_drive_arguments_are_refused_by_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Plant(MODEL, DT, **kwargs)


def test_bad_disturbance_is_refused_by_name():
    plant = Plant(MODEL, DT, actuator_time_constant=0.02)
    with pytest.raises(ValueError, match="disturbance must have 2 entries"):
        plant.step(X0, U_STEP, disturbance=[0.0])
    with pytest.raises(ValueError, match="disturbance must be finite"):
        plant.step(X0, U_STEP, disturbance=[np.inf, 0.0])


def test_a_non_finite_state_names_the_piece():
    plant = Plant(MODEL, DT, method="rk4", torque_rate_limit=1e300, initial_input=[0.0, 0.0])
    with pytest.raises(ValueError, match=r"piece of 0.033 s of the sample, one of 1.*became non-finite"):
        plant.step(X0, [1e300, -1e300])


# ---------------------------------------------------------------------------------------------------------------
# late measurements


DIFF = diff_drive()


def test_a_measurement_arrives_at_its_time_plus_the_delay_not_before():
    delay = 0.05
    meas = PoseSensor(2e-3, 0.01, delay=delay).on(DIFF)
    assert meas.delay == delay
    queue = MeasurementQueue(meas)
    rng = np.random.default_rng(0)
    xs, normals = rng.uniform(-1, 1, (12, DIFF.nx)), rng.standard_normal((12, 3))
    delivered = {}
    for k in range(12):
        t_k = k * DT
        queue.measure(t_k, xs[k], normals[k])
        for reading in queue.arrived(t_k):
            delivered[round(reading.t / DT)] = (t_k, reading)
    for k, (t_delivered, reading) in delivered.items():
        assert reading.t == k * DT  # the stamp is the time measured, not the time delivered
        assert reading.arrival == k * DT + delay
        np.testing.assert_array_equal(reading.y, meas.measure(xs[k], normals[k]))
        # delivered at the first sample at or after t + delay: 0.05 s late is two samples of 0.033 s
        assert t_delivered == pytest.approx((k + 2) * DT, abs=1e-15)
    assert sorted(delivered) == list(range(10))  # the last two are still in flight
    assert [round(r.t / DT) for r in queue.pending] == [10, 11]


def test_arrival_is_exact_at_the_delay_and_not_a_microsecond_earlier():
    for delay in (0.0, 0.066, 0.05):
        queue = MeasurementQueue(FullStateSensor(delay=delay).on(DIFF))
        t = 0.099
        queue.measure(t, np.zeros(DIFF.nx), np.zeros(DIFF.nx))
        if delay > 0:
            assert queue.arrived(t + delay - 1e-6) == ()
        (reading,) = queue.arrived(t + delay)
        assert reading.t == t and reading.arrival == t + delay
        assert queue.arrived(t + delay) == ()  # handed over once
    # a delay of two samples computed as a sum arrives at the sample time computed as a product
    queue = MeasurementQueue(WheelEncoders(512, DT, delay=2 * DT).on(DIFF))
    queue.measure(DT, np.zeros(DIFF.nx), np.zeros(2))
    assert len(queue.arrived(3 * DT)) == 1


def test_sensor_delay_defaults_and_checks():
    assert PoseSensor(1e-3, 1e-3).on(DIFF).delay == 0.0
    assert WheelEncoders(512, DT).delay == 0.0
    assert combine(PoseSensor(1e-3, 1e-3, delay=0.02), WheelEncoders(512, DT, delay=0.02)).on(DIFF).delay == 0.02
    with pytest.raises(ValueError, match="share one delay"):
        combine(PoseSensor(1e-3, 1e-3, delay=0.02), WheelEncoders(512, DT))
    for bad in (-0.01, float("nan"), math.inf, True):
        with pytest.raises(ValueError, match=r"PoseSensor.delay \(seconds from the instant measured"):
            PoseSensor(1e-3, 1e-3, delay=bad)
        with pytest.raises(ValueError, match="WheelEncoders.delay"):
            WheelEncoders(512, DT, delay=bad)
        with pytest.raises(ValueError, match="FullStateSensor.delay"):
            FullStateSensor(delay=bad)
    queue = MeasurementQueue(PoseSensor(1e-3, 1e-3).on(DIFF))
    queue.measure(0.1, np.zeros(DIFF.nx), np.zeros(3))
    with pytest.raises(ValueError, match="t=0.05 is before the previous measurement's time 0.1"):
        queue.measure(0.05, np.zeros(DIFF.nx), np.zeros(3))
    with pytest.raises(ValueError, match="now must be a finite number"):
        queue.arrived(float("nan"))
    with pytest.raises(ValueError, match="measurement must be a models.Measurement"):
        MeasurementQueue(PoseSensor(1e-3, 1e-3))
    queue.reset()
    assert queue.pending == ()
    queue.measure(0.05, np.zeros(DIFF.nx), np.zeros(3))  # a new run may start earlier
