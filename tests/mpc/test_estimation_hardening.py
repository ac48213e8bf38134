"""Reliability of the estimators (mpc.estimation) on bad readings, bad settings, clocks and threads.

- a reading of 1e200 is skipped and reported; every later estimate is finite and
  equals the one of a run where that reading was missing (NaN);
- std and covariance arguments whose squares or inverses overflow are refused
  by name;
- a unix-time clock (t = 1.7e9 + k dt) is accepted, with the estimates of t = k dt,
  and a sample that is not one dt later is still refused;
- one estimator updated from two threads: each sample is fused once, as in one
  thread; a sample given twice is refused;
- the innovation gate: a 1 m outlier (500 sigma) is left out and the closed
  loop's tracking error stays that of the run without it; normal readings pass
  at the rate the chi-square distribution predicts; after rejections in a row
  the gate opens (the estimates of a filter without a gate that missed those
  readings) and closes when a reading passes, so that a torque step the
  filter's random walk did not expect is tracked as without a gate.
"""

import threading
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from experiments.runner import TorqueDisturbance, run_closed_loop, start_state
from models import Plant, PoseSensor, diff_drive, figure_eight, sample_reference
from models.sensors import Measurement
from mpc import NonlinearMPC
from mpc.estimation import ExtendedKalmanFilter, MovingHorizonEstimator
from mpc.estimation.checks import chi_square_quantile, chi_square_tail

DT = 0.033
MODEL, REF = diff_drive(), figure_eight()
POSE = PoseSensor(2e-3, 0.01)
ESTIMATORS = [ExtendedKalmanFilter, MovingHorizonEstimator]
UNIX_TIME = 1.7e9


def make(cls, **kw):
    """An estimator of ``cls`` on the diff drive and the pose sensor (MHE: a window of 5)."""
    x0 = kw.pop("x0", sample_reference(MODEL, REF, [0.0]).state[0])
    extra = {"horizon": 5} if cls is MovingHorizonEstimator else {}
    return cls(MODEL, POSE, DT, x0=x0, **extra, **kw)


@pytest.fixture(scope="module")
def feedforward_run():
    """Plant (RK4 x 4) under the feedforward torques plus an offset; pose readings with 2 mm / 0.01 rad."""
    K = 120
    times = np.arange(K + 1) * DT
    ref = sample_reference(MODEL, REF, times, zoh_dt=DT)
    plant = Plant(MODEL, DT, method="rk4", steps=4)
    meas = POSE.on(MODEL)
    rng = np.random.default_rng(5)
    x, ys = ref.state[0].copy(), []
    for k in range(K):
        ys.append(meas.measure(x, rng.standard_normal(3)))
        x = plant.step(x, ref.torque[k] + np.array([1e-3, -5e-4]))
    return times[:K], ref.torque[:K], np.array(ys)


def run(estimator, times, torques, ys):
    return [estimator.update(y, None if k == 0 else torques[k - 1], t) for k, (t, y) in enumerate(zip(times, ys))]


# -- items 5-6: a reading of 1e200 --------------------------------------------------------------------------


@pytest.mark.parametrize("gate", [{}, {"gate_probability": None}], ids=["gate", "no-gate"])
@pytest.mark.parametrize("cls", ESTIMATORS)
def test_a_huge_reading_is_skipped_reported_and_the_estimates_stay_finite(cls, gate, feedforward_run):
    times, torques, ys = feedforward_run
    bad, missing = ys.copy(), ys.copy()
    bad[40, 0] = 1e200
    missing[40, 0] = np.nan
    estimates = run(make(cls, **gate), times, torques, bad)
    reference = run(make(cls, **gate), times, torques, missing)
    e = estimates[40]
    assert not e.updated
    assert "measurement skipped (correction not finite" in e.message
    assert "predicted and corrected" not in e.message
    for k, (got, want) in enumerate(zip(estimates, reference)):
        assert np.all(np.isfinite(got.x)) and np.all(np.isfinite(got.P)), k
        assert got.updated == want.updated, k
        np.testing.assert_allclose(got.x, want.x, rtol=1e-9, atol=1e-12, err_msg=f"sample {k}")
        np.testing.assert_allclose(got.d, want.d, rtol=1e-9, atol=1e-14, err_msg=f"sample {k}")
    assert all(e.updated for e in estimates[41:])  # the readings after it are used again


def test_a_prediction_that_overflows_keeps_the_previous_estimate_and_says_so():
    """An input of 1e200 N m (finite, so accepted) overflows the prediction: the previous estimate is kept."""
    x0 = sample_reference(MODEL, REF, [0.0]).state[0]
    y0 = np.asarray(MODEL.output_from_state(x0)).ravel()[:3]
    ekf = make(ExtendedKalmanFilter, x0=x0)
    first = ekf.update(y0, None, 0.0)
    e = ekf.update(y0, [1e200, -1e200], DT)
    assert not e.updated and "prediction not finite" in e.message and "previous estimate" in e.message
    np.testing.assert_array_equal(e.x, first.x)
    np.testing.assert_array_equal(e.P, first.P)
    assert e.t == DT and ekf.t == DT  # the clock goes on: the next sample is accepted
    after = ekf.update(y0, [0.0, 0.0], 2 * DT)
    assert after.updated and np.all(np.isfinite(after.x)) and np.all(np.isfinite(after.P))


# -- item 7: stds and covariances whose squares or inverses overflow -----------------------------------------


def diagonal(value, n):
    return np.eye(n) * value


BAD_SETTINGS = [
    ("process_std", 1e300), ("process_std", 1e-300), ("process_std", 1e100),
    ("disturbance_std", 1e300), ("disturbance_std", 1e-300),
    ("process_covariance", diagonal(1e300, 5)), ("process_covariance", diagonal(1e200, 5)),
    ("measurement_covariance", diagonal(1e300, 3)), ("measurement_covariance", [1e-6, 1e-6, 1e200]),
    ("P0", diagonal(1e300, 7)), ("P0", np.full(7, 1e200)),
]


@pytest.mark.parametrize("cls", ESTIMATORS)
@pytest.mark.parametrize("name, value", BAD_SETTINGS, ids=[f"{n}-{i}" for i, (n, _) in enumerate(BAD_SETTINGS)])
def test_settings_whose_squares_or_inverses_overflow_are_refused_by_name(cls, name, value):
    with pytest.raises(ValueError, match=name):
        make(cls, **{name: value})


def test_reset_refuses_an_overflowing_P0_and_wide_but_safe_settings_are_accepted():
    ekf = make(ExtendedKalmanFilter)
    with pytest.raises(ValueError, match="P0"):
        ekf.reset(np.zeros(5), P0=diagonal(1e300, 7))
    # small and large but representable: std 1e-9 m, covariances 1e-100 .. 1e100 (squares and inverses finite)
    est = make(ExtendedKalmanFilter, process_std=1e-9, disturbance_std=1e50, P0=np.full(7, 1e100),
               measurement_covariance=[1e-10, 1e-10, 1e-8])
    assert est.process_covariance[0, 0] == pytest.approx(1e-18)
    assert est.noise.disturbance_covariance[0, 0] == pytest.approx(1e100)


# -- items 8-9: a unix-time clock -----------------------------------------------------------------------------


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_a_unix_time_clock_is_accepted_and_gives_the_estimates_of_a_clock_from_zero(cls, feedforward_run):
    times, torques, ys = feedforward_run
    unix = UNIX_TIME + np.arange(times.size) * DT  # t_k rounded to the float spacing at 1.7e9 (2.4e-7 s)
    spacing = np.diff(unix) - DT
    assert np.abs(spacing).max() > 1e-6 * DT  # beyond an absolute tolerance of 1e-6 dt: the old check refused
    from_unix = run(make(cls), unix, torques, ys)
    from_zero = run(make(cls), times, torques, ys)
    for a, b in zip(from_unix, from_zero):
        np.testing.assert_array_equal(a.x, b.x)  # the clock does not enter the estimate
        assert a.message == b.message
    est = make(cls)
    run(est, unix[:3], torques, ys)
    assert est.t == unix[2]
    for wrong in (unix[2] + 2 * DT, unix[2] + DT * (1 + 1e-3), unix[2] + DT * (1 - 1e-3)):
        with pytest.raises(ValueError, match="not one sample"):
            est.update(ys[3], torques[2], wrong)


# -- items 10-11: one estimator, two threads ---------------------------------------------------------------


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_two_threads_fuse_each_sample_once(cls, feedforward_run):
    """Two threads give the same samples at the same instant (a barrier per sample): one is fused, one refused."""
    times, torques, ys = feedforward_run
    K = 60
    alone = run(make(cls), times[:K], torques, ys[:K])
    shared = make(cls)
    barrier = threading.Barrier(2)
    accepted = [[], []]
    refused = [[], []]

    def feed(i):
        for k in range(K):
            barrier.wait()
            try:
                e = shared.update(ys[k], None if k == 0 else torques[k - 1], times[k])
            except ValueError as err:
                refused[i].append((k, str(err)))
            else:
                accepted[i].append((k, e))

    threads = [threading.Thread(target=feed, args=(i,)) for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    by_sample = sorted(accepted[0] + accepted[1], key=lambda pair: pair[0])
    assert [k for k, _ in by_sample] == list(range(K))  # every sample once, none twice
    assert len(refused[0]) + len(refused[1]) == K
    for k, text in refused[0] + refused[1]:
        assert "given twice" in text or "u_prev is None after the first update" in text, (k, text)
    for (k, e), want in zip(by_sample, alone):
        np.testing.assert_array_equal(e.x, want.x, err_msg=f"sample {k}")
        np.testing.assert_array_equal(e.P, want.P, err_msg=f"sample {k}")
    assert shared.t == times[K - 1]


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_a_sample_given_twice_is_refused_and_changes_nothing(cls, feedforward_run):
    times, torques, ys = feedforward_run
    est, alone = make(cls), make(cls)
    run(est, times[:10], torques, ys)
    run(alone, times[:10], torques, ys)
    with pytest.raises(ValueError, match=r"t=.* is the time of the last update.*given twice"):
        est.update(ys[9], torques[8], times[9])
    with pytest.raises(ValueError, match="given twice"):
        est.update(ys[9], None, times[9])
    a, b = est.update(ys[10], torques[9], times[10]), alone.update(ys[10], torques[9], times[10])
    np.testing.assert_array_equal(a.x, b.x)


# -- items 12-13: the innovation gate -------------------------------------------------------------------------


class OutlierPose:
    """The pose sensor whose reading number ``at`` (counted from 0 by the runner's calls) is off by ``jump``."""

    def __init__(self, sensor, at, jump):
        self.sensor, self.at, self.jump = sensor, at, np.asarray(jump, dtype=float)

    def on(self, model) -> Measurement:
        bound = self.sensor.on(model)
        calls = [0]

        def noise(y_true, normals):
            y = bound.noise(y_true, normals)
            if calls[0] == self.at:
                y = y + self.jump
            calls[0] += 1
            return y

        return replace(bound, noise=noise)


def closed_loop(cls, sensor, steps=240, disturbance=None, **kw):
    ctrl = NonlinearMPC(MODEL, REF, solver="rti")
    extra = {"horizon": 10} if cls is MovingHorizonEstimator else {}
    est = cls.for_controller(ctrl, POSE, x0=np.zeros(5), **extra, **kw)
    record = run_closed_loop(ctrl, MODEL, REF, steps, DT, sensor=sensor, estimator=est, seed=1,
                             plant_method="rk4", plant_steps=4, disturbance=disturbance)
    return record, np.hypot(*(record.positions - record.reference_positions).T)


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_a_one_metre_outlier_is_gated_and_the_tracking_error_stays_that_of_the_clean_run(cls):
    at = 120
    clean, clean_error = closed_loop(cls, POSE)
    gated, gated_error = closed_loop(cls, OutlierPose(POSE, at, [1.0, 0.0, 0.0]))
    assert np.flatnonzero(gated.estimate_skipped).tolist() == [at]  # that reading alone is left out
    assert not clean.estimate_skipped.any()
    after = slice(at, None)
    assert gated_error[after].max() < 1.5 * clean_error[after].max() + 1e-3
    assert clean_error[after].max() < 5e-3  # the clean run tracks to millimetres
    # without the gate the same outlier is taken as a correction: the estimate jumps by centimetres
    _, open_error = closed_loop(cls, OutlierPose(POSE, at, [1.0, 0.0, 0.0]), gate_probability=None)
    assert open_error[after].max() > 10 * clean_error[after].max()


def test_a_torque_step_the_random_walk_did_not_expect_is_tracked_as_without_a_gate():
    """A step of 20 % of the torque limit at 3 s (off at 6 s) raises the innovations for a few samples. At the
    default probability no reading is rejected (the run is the one without a gate); at 0.9999 some are, but the
    gate opens after each (never two in a row) and the tracking error stays near the one without a gate."""
    step = TorqueDisturbance(step=(1e-3, -5e-4), start=3.0, stop=6.0)
    default, _ = closed_loop(ExtendedKalmanFilter, POSE, disturbance=step)
    tight, tight_error = closed_loop(ExtendedKalmanFilter, POSE, disturbance=step, gate_probability=0.9999)
    ungated, ungated_error = closed_loop(ExtendedKalmanFilter, POSE, disturbance=step, gate_probability=None)
    assert not default.estimate_skipped.any()
    np.testing.assert_array_equal(default.estimate_output, ungated.estimate_output)
    skipped = np.flatnonzero(tight.estimate_skipped)
    assert skipped.size >= 1 and np.all(tight.t[skipped] >= 3.0)  # readings under the step only
    assert np.all(np.diff(skipped) > 1)  # the gate opens after one rejection: never two in a row
    late = tight.t >= 2.0
    rms_tight, rms_ungated = (np.sqrt(np.mean(err[late] ** 2)) for err in (tight_error, ungated_error))
    assert rms_tight < 1.15 * rms_ungated


def test_the_gate_reports_the_outlier_and_keeps_the_prediction(feedforward_run):
    times, torques, ys = feedforward_run
    bad, missing = ys.copy(), ys.copy()
    bad[50, 0] += 1.0
    missing[50, 0] = np.nan
    got = run(make(ExtendedKalmanFilter), times, torques, bad)
    want = run(make(ExtendedKalmanFilter), times, torques, missing)
    e = got[50]
    assert not e.updated and e.message.startswith("measurement rejected by the innovation gate")
    assert "prediction only" in e.message
    np.testing.assert_allclose(e.x, want[50].x, rtol=1e-12, atol=1e-15)
    assert e.innovation[0] == pytest.approx(1.0, abs=0.02)  # the rejected innovation is reported
    mhe = run(make(MovingHorizonEstimator), times, torques, bad)
    assert not mhe[50].updated and "rejected by the innovation gate" in mhe[50].message
    assert all("rejected by the innovation gate" not in m.message for m in mhe[51:56])
    # the window that holds the outlier leaves it out of its cost: the estimate is the one without it
    mhe_missing = run(make(MovingHorizonEstimator), times, torques, missing)
    for a, b in zip(mhe[50:], mhe_missing[50:]):
        np.testing.assert_allclose(a.x, b.x, rtol=1e-9, atol=1e-12)


def test_normal_readings_pass_the_gate_at_the_chi_square_rate():
    """1000 readings from the filter's own stochastic model: rejections as the chi-square tail predicts."""
    rng = np.random.default_rng(11)
    meas = POSE.on(MODEL)
    ref = sample_reference(MODEL, REF, [0.0]).state[0]
    probability = 0.99
    ekf = make(ExtendedKalmanFilter, gate_probability=probability)
    strict = make(ExtendedKalmanFilter, gate_probability=0.9999)
    chol_P0 = np.linalg.cholesky(ekf.noise.initial_covariance)
    z = np.concatenate([ref, np.zeros(2)]) + chol_P0 @ rng.standard_normal(7)  # the truth ~ N(z0, P0)
    chol_Q = np.linalg.cholesky(ekf.process_covariance)
    n, rejected, rejected_strict = 1000, 0, 0
    u = None
    for k in range(n):
        if u is not None:
            z = np.asarray(ekf.augmented_map(z, u)).ravel() + chol_Q @ rng.standard_normal(7)
        y = meas.measure(z[:5], rng.standard_normal(3))
        rejected += not ekf.update(y, u, k * DT).updated
        rejected_strict += not strict.update(y, u, k * DT).updated
        u = np.array([2e-3 * np.sin(0.05 * k), 1.5e-3 * np.cos(0.03 * k)])
    assert ekf.gate_threshold == pytest.approx(stats.chi2.ppf(probability, 3))
    # 1 % expected (10 of 1000): a binomial(1000, 0.01) lies in [2, 21] with probability > 0.999
    assert 2 <= rejected <= 21
    assert rejected_strict <= 1  # 0.01 % expected: fewer than 0.1 %


def test_after_rejections_in_a_row_the_gate_opens_until_a_reading_passes():
    """A filter started 0.2 m off with a 1 cm P0: the gate rejects two readings, then opens (the estimate is the
    one of a filter without a gate that missed those two) and closes once a reading passes."""
    x_true = sample_reference(MODEL, REF, [0.0]).state[0]
    x0 = x_true + np.array([0.2, 0.0, 0.0, 0.0, 0.0])
    P0 = np.full(7, 1e-4)
    gated = make(ExtendedKalmanFilter, x0=x0, P0=P0, gate_reacquire_after=2)
    open_filter = make(ExtendedKalmanFilter, x0=x0, P0=P0, gate_probability=None)
    y = np.asarray(MODEL.output_from_state(x_true)).ravel()[:3]
    missing = np.full(3, np.nan)
    got, want = [], []
    for k in range(8):
        u = None if k == 0 else [0.0, 0.0]
        got.append(gated.update(y, u, k * DT))
        want.append(open_filter.update(missing if k < 2 else y, u, k * DT))
    assert [e.updated for e in got] == [False, False] + [True] * 6
    assert "rejected by the innovation gate" in got[0].message and "2 in a row" in got[1].message
    assert got[2].message.startswith("gate open") and got[2].message.endswith("; predicted and corrected")
    assert all(e.message == "predicted and corrected" for e in got[3:])  # passed: the gate closed again
    for a, b in zip(got, want):
        np.testing.assert_allclose(a.x, b.x, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(a.P, b.P, rtol=1e-12, atol=1e-18)
    assert abs(got[-1].x[0] - x_true[0]) < 0.01  # it was 0.2 m off
    # an outlier after the gate closed is rejected again
    outlier = y + np.array([1.0, 0.0, 0.0])
    assert not gated.update(outlier, [0.0, 0.0], 8 * DT).updated


@pytest.mark.parametrize("dof", [1, 2, 3, 5, 6, 9])
def test_the_chi_square_quantile_is_scipys(dof):
    for probability in (0.5, 0.99, 0.9999, 1 - 1e-6, 1 - 1e-12):
        assert chi_square_quantile(probability, dof) == pytest.approx(stats.chi2.ppf(probability, dof), rel=1e-9)
    for x in (0.1, 3.0, 40.0):
        assert chi_square_tail(x, dof) == pytest.approx(stats.chi2.sf(x, dof), rel=1e-10)


def test_gate_options_are_checked():
    with pytest.raises(ValueError, match="gate_reacquire_after"):
        make(ExtendedKalmanFilter, gate_reacquire_after=0)
    with pytest.raises(ValueError, match="gate_reacquire_after"):
        make(MovingHorizonEstimator, gate_reacquire_after=1.5)
    for bad in (0.0, 1.0, 1.5, np.nan, "high", True):
        with pytest.raises(ValueError, match="gate_probability"):
            make(ExtendedKalmanFilter, gate_probability=bad)
    assert make(ExtendedKalmanFilter, gate_probability=None).gate_threshold is None


def test_the_runner_start_offset_is_not_gated():
    """The scenarios' start offset (5 cm, 5 cm, 0.2 rad) lies inside the default P0: no reading is rejected."""
    ctrl = NonlinearMPC(MODEL, REF, solver="rti")
    ekf = ExtendedKalmanFilter.for_controller(ctrl, POSE, x0=np.zeros(5))
    record = run_closed_loop(ctrl, MODEL, REF, 60, DT, sensor=POSE, estimator=ekf, seed=2,
                             x0=start_state(MODEL, REF, (0.05, -0.05, 0.2)), plant_method="rk4", plant_steps=4)
    assert not record.estimate_skipped.any()
