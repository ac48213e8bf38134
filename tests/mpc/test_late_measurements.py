"""Late measurements in the estimators: a reading that arrives after its instant is fused at that instant.

The EKF is checked against an independent replay (a filter that got the same readings on time and then
predicted with the same inputs), the MHE against the MHE that had the reading in its window on time; bad
delays and bad reading times are refused with the filter unchanged.
"""

import math
from dataclasses import replace

import numpy as np
import pytest

from models import PoseSensor, diff_drive
from mpc import ExtendedKalmanFilter, MovingHorizonEstimator
from mpc.estimation.checks import MAX_DELAY_SAMPLES

DT = 0.033
MODEL = diff_drive()
X0 = np.array([0.0, 0.0, 0.1, 0.1, 0.2])
STD = (2e-3, 0.01)
NAN = np.full(3, np.nan)


def _simulate(steps, seed=0, turn=False):
    """True states x_0.., inputs u_0.. and noisy pose readings y_0.. of the model driven from X0: random
    torques, or (``turn``) a turn at speed, where a reading one sample late is ~1 cm behind."""
    rng = np.random.default_rng(seed)
    step = ExtendedKalmanFilter(MODEL, PoseSensor(*STD), DT, x0=X0).step_map
    h = PoseSensor(*STD).on(MODEL).h
    x, xs, inputs, readings = X0.copy(), [], [], []
    for _ in range(steps):
        xs.append(x)
        readings.append(np.asarray(h(x)).ravel() + rng.standard_normal(3) * np.array([STD[0], STD[0], STD[1]]))
        inputs.append(np.array([2e-3, 1e-3]) if turn else 1e-3 * rng.standard_normal(2))
        x = np.asarray(step(x, inputs[-1])).ravel()
    return xs, inputs, readings


def _trajectory(steps, seed=0):
    return _simulate(steps, seed)[1:]


def _feed_late(estimator, inputs, readings, lag, steps):
    """Readings ``lag`` samples late (none before the first arrives), as the runner gives them."""
    for k in range(steps):
        u = inputs[k - 1] if k else None
        if k >= lag:
            est = estimator.update(readings[k - lag], u, k * DT, measured_at=(k - lag) * DT)
        else:
            est = estimator.update(NAN, u, k * DT, measured_at=k * DT)
    return est


@pytest.mark.parametrize("lag, delay", [(1, DT), (3, 3 * DT), (2, 1.4 * DT)])
def test_ekf_late_reading_equals_the_on_time_replay(lag, delay):
    """At every checked sample k the late filter (readings of <= k - lag fused) equals a filter that got those
    readings on time and none after, then predicted with the same inputs: the same numbers to 1e-12."""
    steps = 25
    inputs, readings = _trajectory(steps)
    late = ExtendedKalmanFilter(MODEL, PoseSensor(*STD, delay=delay), DT, x0=X0)
    replay = ExtendedKalmanFilter(MODEL, PoseSensor(*STD), DT, x0=X0)
    assert late.delay_samples == lag and replay.delay_samples == 0
    for end in (lag + 1, 12, steps):
        late.reset(X0)
        est = _feed_late(late, inputs, readings, lag, end)
        assert est.updated and "late reading" in est.message and late.last_lag == lag
        replay.reset(X0)
        for k in range(end):
            ref = replay.update(readings[k] if k <= end - 1 - lag else NAN, inputs[k - 1] if k else None, k * DT)
        assert not ref.updated or lag == 0
        np.testing.assert_allclose(est.x, ref.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(est.d, ref.d, rtol=0, atol=1e-12)
        np.testing.assert_allclose(est.P, ref.P, rtol=0, atol=1e-12 * np.abs(ref.P).max())
        assert est.t == ref.t == pytest.approx((end - 1) * DT)


def test_ekf_late_reading_changes_the_estimate_of_now():
    """A control: the late reading is not ignored (the estimate differs from the prediction without it)."""
    inputs, readings = _trajectory(6)
    late = ExtendedKalmanFilter(MODEL, PoseSensor(*STD, delay=DT), DT, x0=X0)
    blind = ExtendedKalmanFilter(MODEL, PoseSensor(*STD, delay=DT), DT, x0=X0)
    est = _feed_late(late, inputs, readings, 1, 6)
    for k in range(6):
        ref = blind.update(NAN, inputs[k - 1] if k else None, k * DT)
    assert np.abs(est.x - ref.x).max() > 1e-4
    assert np.trace(est.P) < np.trace(ref.P)


@pytest.mark.parametrize("iterations", [1, 3])
def test_mhe_late_reading_takes_its_place_in_the_window(iterations):
    """The MHE fed readings one sample late equals, once its window is full, the MHE that had the same readings
    on time (and none at the newest sample): the reading sits at its own sample of the window."""
    M = 6
    inputs, readings = _trajectory(M, seed=3)
    kw = dict(x0=X0, horizon=M, gauss_newton_iterations=iterations)
    late = MovingHorizonEstimator(MODEL, PoseSensor(*STD, delay=DT), DT, **kw)
    on_time = MovingHorizonEstimator(MODEL, PoseSensor(*STD), DT, **kw)
    est = _feed_late(late, inputs, readings, 1, M)
    for k in range(M):
        ref = on_time.update(readings[k] if k < M - 1 else NAN, inputs[k - 1] if k else None, k * DT)
    assert est.message.startswith("MHE:") and "Gauss-Newton" in ref.message
    np.testing.assert_allclose(est.x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.d, ref.d, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.P, ref.P, rtol=0, atol=1e-12 * np.abs(ref.P).max())


def test_mhe_of_two_samples_with_late_readings_is_the_late_ekf():
    """A window of 2 samples with a converged Gauss-Newton is the EKF up to its linearisation: its arrival cost
    is the EKF's covariance and its own estimate of the sample before, propagated. With late readings that
    holds only if the arrival cost carries each reading once it has arrived (without: 0.2 apart)."""
    xs, inputs, readings = _simulate(40, 5, turn=True)
    mhe = MovingHorizonEstimator(MODEL, PoseSensor(*STD, delay=DT), DT, x0=X0, horizon=2, gauss_newton_iterations=10)
    ekf = ExtendedKalmanFilter(MODEL, PoseSensor(*STD, delay=DT), DT, x0=X0)
    gaps = []
    for k in range(40):
        u = inputs[k - 1] if k else None
        y, at = (readings[k - 1], (k - 1) * DT) if k else (NAN, 0.0)
        a, b = mhe.update(y, u, k * DT, measured_at=at), ekf.update(y, u, k * DT, measured_at=at)
        gaps.append(np.abs(np.concatenate([a.x - b.x, a.d - b.d])).max())
    assert a.message.startswith("MHE:") and max(gaps[10:]) < 1e-4


def test_mhe_with_late_readings_tracks_the_state_over_sliding_windows():
    """Over 40 samples (the window of 6 slid 35 times) the late MHE stays close to the true state: within 4 mm
    in position (the noise is 2 mm), and far closer than the filter fusing the readings as of now."""
    steps = 40
    xs, inputs, readings = _simulate(steps, 5, turn=True)
    x_start = xs[0] + np.array([0.01, -0.01, 0.05, 0.0, 0.0])
    late = MovingHorizonEstimator(MODEL, PoseSensor(*STD, delay=DT), DT, x0=x_start, horizon=6, disturbance=False)
    naive = ExtendedKalmanFilter(MODEL, PoseSensor(*STD), DT, x0=x_start, disturbance=False)
    errors, naive_errors = [], []
    for k in range(steps):
        u = inputs[k - 1] if k else None
        y, at = (readings[k - 1], (k - 1) * DT) if k else (NAN, 0.0)
        est = late.update(y, u, k * DT, measured_at=at)
        errors.append(np.hypot(*(est.x[:2] - xs[k][:2])))
        naive_errors.append(np.hypot(*(naive.update(y, u, k * DT).x[:2] - xs[k][:2])))
    assert max(errors[20:]) < 4e-3
    assert np.mean(errors[20:]) < 0.5 * np.mean(naive_errors[20:])


# ------------------------------------------------------------------ bad delays and bad reading times


def _started(delay=2 * DT, updates=3):
    inputs, readings = _trajectory(8)
    ekf = ExtendedKalmanFilter(MODEL, PoseSensor(*STD, delay=delay), DT, x0=X0)
    for k in range(updates):
        ekf.update(NAN, inputs[k - 1] if k else None, k * DT)
    return ekf, inputs, readings


@pytest.mark.parametrize("measured_at, words", [
    (math.nan, "measured_at must be a finite number"),
    (math.inf, "measured_at must be a finite number"),
    ("0.0", "measured_at must be a finite number"),
    (3 * DT + DT, "is after t=.*a delay is never negative"),
    (2.5 * DT, "is not a sample of t="),
    (0.0, "3 sample\\(s\\) old at t=.*keeps 2 sample\\(s\\) of history"),
])
def test_ekf_refuses_bad_reading_times_and_stays_unchanged(measured_at, words):
    ekf, inputs, readings = _started()
    twin, _, _ = _started()
    with pytest.raises(ValueError, match=words):
        ekf.update(readings[1], inputs[2], 3 * DT, measured_at=measured_at)
    assert ekf.t == twin.t == pytest.approx(2 * DT)
    est = ekf.update(readings[1], inputs[2], 3 * DT, measured_at=DT)  # the same reading, at its right time
    ref = twin.update(readings[1], inputs[2], 3 * DT, measured_at=DT)
    assert est.updated and np.array_equal(est.x, ref.x) and np.array_equal(est.P, ref.P)


def test_ekf_refuses_a_reading_before_its_first_update_and_out_of_order():
    inputs, readings = _trajectory(6)
    ekf = ExtendedKalmanFilter(MODEL, PoseSensor(*STD, delay=3 * DT), DT, x0=X0)
    with pytest.raises(ValueError, match="before the estimator's first update"):
        ekf.update(readings[0], None, DT, measured_at=0.0)
    ekf.update(NAN, None, 0.0)
    with pytest.raises(ValueError, match="2 sample\\(s\\) old, before the estimator's first update"):
        ekf.update(readings[0], inputs[0], DT, measured_at=-DT)  # within the history, but before the start
    ekf.update(NAN, inputs[0], DT)
    ekf.update(readings[1], inputs[1], 2 * DT, measured_at=DT)
    with pytest.raises(ValueError, match="not after the previous reading's instant"):
        ekf.update(readings[0], inputs[2], 3 * DT, measured_at=0.0)  # older than the one fused
    with pytest.raises(ValueError, match="not after the previous reading's instant"):
        ekf.update(readings[1], inputs[2], 3 * DT, measured_at=DT)  # the same instant twice
    assert ekf.update(NAN, inputs[2], 3 * DT, measured_at=DT).message.startswith("measurement skipped")


def test_an_estimator_that_knows_no_delay_refuses_late_readings():
    ekf = ExtendedKalmanFilter(MODEL, PoseSensor(*STD), DT, x0=X0)
    ekf.update(NAN, None, 0.0)
    with pytest.raises(ValueError, match="keeps 0 sample\\(s\\) of history.*give the sensor the delay"):
        ekf.update(np.zeros(3), np.zeros(2), DT, measured_at=0.0)


@pytest.mark.parametrize("delay", [-0.01, math.nan, math.inf])
def test_bad_sensor_delays_are_refused(delay):
    with pytest.raises(ValueError, match="PoseSensor.delay"):
        PoseSensor(*STD, delay=delay)
    bound = PoseSensor(*STD).on(MODEL)
    with pytest.raises(ValueError, match="Measurement.delay .* must be a non-negative finite number"):
        replace(bound, delay=delay)


def test_delays_longer_than_the_history_are_refused():
    with pytest.raises(ValueError, match="must fit in the window: at most horizon - 1 = 4 samples"):
        MovingHorizonEstimator(MODEL, PoseSensor(*STD, delay=5 * DT), DT, x0=X0, horizon=5)
    assert MovingHorizonEstimator(MODEL, PoseSensor(*STD, delay=4 * DT), DT, x0=X0, horizon=5).ekf.delay_samples == 4
    with pytest.raises(ValueError, match="at most MAX_DELAY_SAMPLES"):
        ExtendedKalmanFilter(MODEL, PoseSensor(*STD, delay=(MAX_DELAY_SAMPLES + 1) * DT), DT, x0=X0)
