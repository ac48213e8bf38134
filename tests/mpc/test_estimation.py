"""State estimation (mpc.estimation): checked against independent answers.

- one EKF update against the textbook Kalman filter written here in numpy on a
  finite-difference linearisation of the model and of the output map;
- the NEES of the filter on its own stochastic model, against its chi-square band;
- a constant torque offset on the plant found by the EKF and the MHE;
- the MHE against the EKF on the same run, and its disturbance bounds (KKT of
  the bounded step);
- skipped measurements and bad inputs.
"""

import math

import numpy as np
import pytest
from scipy import stats

from models import (
    FullStateSensor,
    Plant,
    PoseSensor,
    car_like,
    diff_drive,
    discrete_map,
    figure_eight,
    sample_reference,
)
from mpc.config import MPCConfig
from mpc.estimation import ExtendedKalmanFilter, MovingHorizonEstimator, default_noise
from mpc.open_loop import OpenLoop

DT = 0.033
MODEL = diff_drive()
POSE = PoseSensor(2e-3, 0.01)
R_POSE = np.diag([2e-3**2, 2e-3**2, 0.01**2])
OFFSET_TORQUE = np.array([1e-3, -5e-4])  # 20 % and 10 % of the 5e-3 N m limit


def reference_samples(steps):
    times = np.arange(steps + 1) * DT
    return times, sample_reference(MODEL, figure_eight(), times, zoh_dt=DT)


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def pose_of(x):
    """The axle midpoint's (x, y, phi) of a mass-centre state, from the model's output map."""
    return np.asarray(MODEL.output_from_state(x)).ravel()[[0, 1, 2]]


def augmented_step(z, u):
    """z+ = [F(x, u + d); d] with the controllers' RK4 map."""
    F = discrete_map(MODEL, DT)
    return np.concatenate([np.asarray(F(z[:5], u + z[5:])).ravel(), z[5:]])


def central_jacobian(f, z, h=1e-6):
    cols = []
    for i in range(z.size):
        dz = np.zeros(z.size)
        dz[i] = h
        cols.append((f(z + dz) - f(z - dz)) / (2 * h))
    return np.array(cols).T


@pytest.fixture(scope="module")
def offset_run():
    """Plant (RK4 x 4) under feedforward torques plus a constant offset, pose measurements with 2 mm / 0.01 rad."""
    K = 450
    times, ref = reference_samples(K)
    plant = Plant(MODEL, DT, method="rk4", steps=4)
    meas = POSE.on(MODEL)
    rng = np.random.default_rng(3)
    x, states, ys = ref.state[0].copy(), [], []
    for k in range(K):
        states.append(x)
        ys.append(meas.measure(x, rng.standard_normal(3)))
        x = plant.step(x, ref.torque[k] + OFFSET_TORQUE)
    return times[:K], ref.torque[:K], np.array(states), np.array(ys), ref.state[0]


def run(estimator, times, torques, ys):
    return [estimator.update(y, None if k == 0 else torques[k - 1], t) for k, (t, y) in enumerate(zip(times, ys))]


def test_one_update_is_the_textbook_kalman_filter():
    rng = np.random.default_rng(0)
    z = np.array([0.4, -0.3, 2.9, 0.2, 0.8, 3e-4, -2e-4])
    G = rng.standard_normal((7, 7))
    P = G @ G.T * 1e-4 + np.diag([1e-4, 1e-4, 1e-2, 1e-3, 1e-2, 1e-7, 1e-7])
    u = np.array([1e-3, 5e-4])
    ekf = ExtendedKalmanFilter(MODEL, POSE, DT, x0=z[:5], d0=z[5:], P0=P)
    Q = ekf.process_covariance
    y_true = pose_of(augmented_step(z, u)[:5])
    y = y_true + np.array([3e-3, -2e-3, 0.02])
    y[2] -= 2 * np.pi  # the same heading one turn down: the innovation must not see the turn
    est = ekf.update(y, u, 0.033)

    # textbook KF on the linearisation, written independently of the estimator
    z_prior = augmented_step(z, u)
    A = central_jacobian(lambda v: augmented_step(v, u), z)
    P_prior = A @ P @ A.T + Q
    H = central_jacobian(lambda v: pose_of(v[:5]), z_prior)
    S = H @ P_prior @ H.T + R_POSE
    K = P_prior @ H.T @ np.linalg.inv(S)
    e = y - pose_of(z_prior[:5])
    e[2] = wrap(e[2])
    z_post = z_prior + K @ e
    P_post = (np.eye(7) - K @ H) @ P_prior

    assert est.updated and est.message == "predicted and corrected"
    np.testing.assert_allclose(est.innovation, e, rtol=0, atol=1e-12)
    assert abs(est.innovation[2] - 0.02) < 0.02  # wrapped: a small heading innovation
    np.testing.assert_allclose(np.concatenate([est.x, est.d]), z_post, rtol=0, atol=1e-9)
    assert abs(est.x[2] - z[2]) < 0.2  # the heading stays continuous (not wrapped with y)
    np.testing.assert_allclose(est.P, P_post, rtol=1e-6, atol=1e-14)
    np.testing.assert_array_equal(est.P, est.P.T)


def test_first_update_corrects_without_prediction():
    x0 = np.array([0.1, 0.2, 0.3, 0.1, 0.0])
    P0 = np.diag([1e-4, 1e-4, 1e-2, 1e-2, 1e-1, 1e-6, 1e-6])
    est = ExtendedKalmanFilter(MODEL, POSE, DT, x0=x0, P0=P0).update(pose_of(x0) + [1e-3, 0, 0], None, 0.0)
    H = central_jacobian(lambda v: pose_of(v[:5]), np.concatenate([x0, [0, 0]]))
    K = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + R_POSE)
    expected = np.concatenate([x0, [0, 0]]) + K @ np.array([1e-3, 0, 0])
    np.testing.assert_allclose(np.concatenate([est.x, est.d]), expected, atol=1e-12)
    assert est.message.startswith("corrected (first measurement")


def test_nees_on_its_own_model_lies_in_the_chi_square_band():
    """Monte-Carlo NEES (Bar-Shalom): N runs of the estimator's own stochastic model along the figure-eight.

    Consecutive errors of one run are correlated, so a single run's time average is not chi2(K nz) / K
    (measured: 40 % of seeds fall outside that band with this consistent filter). The average over N
    independent runs at one sample is chi2(N nz) / N exactly under consistency; averaging it further over
    the run can only shrink its spread, so that band is a valid (conservative) one for the run average.
    """
    runs, K = 30, 200
    times, ref = reference_samples(K)
    rng = np.random.default_rng(5)
    ekf = ExtendedKalmanFilter(MODEL, POSE, DT, x0=ref.state[0])
    nz = ekf.nz
    Q_chol = np.linalg.cholesky(ekf.process_covariance)
    P0_chol = np.linalg.cholesky(ekf.noise.initial_covariance)
    R_chol = np.linalg.cholesky(R_POSE)
    nees = np.empty((runs, K))
    for n in range(runs):
        ekf.reset(ref.state[0])
        z = np.concatenate([ref.state[0], np.zeros(2)]) + P0_chol @ rng.standard_normal(nz)
        for k in range(K):
            y = pose_of(z[:5]) + R_chol @ rng.standard_normal(3)
            est = ekf.update(y, None if k == 0 else ref.torque[k - 1], times[k])
            e = z - np.concatenate([est.x, est.d])
            nees[n, k] = e @ np.linalg.solve(est.P, e)
            z = augmented_step(z, ref.torque[k]) + Q_chol @ rng.standard_normal(nz)
    low, high = stats.chi2.ppf([0.025, 0.975], runs * nz) / runs
    assert low <= nees[:, -1].mean() <= high
    assert low <= nees.mean() <= high


@pytest.mark.parametrize("cls", [ExtendedKalmanFilter, MovingHorizonEstimator])
def test_constant_torque_offset_is_found(cls, offset_run):
    """Tolerance: the filter's posterior std of d is ~9e-5 N m; errors decorrelate in ~20 samples (0.6 s), so
    the 5 s average has std ~3e-5 N m, and 1e-4 N m (10 % of the larger offset) is about 3 of them."""
    times, torques, _, ys, x0 = offset_run
    estimates = run(cls(MODEL, POSE, DT, x0=x0), times, torques, ys)
    last = estimates[-150:]
    d = np.array([e.d for e in last])
    np.testing.assert_allclose(d.mean(axis=0), OFFSET_TORQUE, rtol=0, atol=1e-4)
    std = np.array([np.sqrt(np.diag(e.P)[5:]) for e in last])
    assert np.all(std < 1.5e-4)
    assert np.all(np.abs(d - OFFSET_TORQUE) <= 4 * std)


def test_mhe_is_as_good_as_the_ekf(offset_run):
    """The MHE uses the EKF's model and its covariance for the arrival cost, so on this nearly linear problem the
    two agree closely; the MHE is not better (measured: equal to 1e-4 relative). It must not be worse."""
    times, torques, states, ys, x0 = offset_run
    ekf = run(ExtendedKalmanFilter(MODEL, POSE, DT, x0=x0), times, torques, ys)
    mhe = run(MovingHorizonEstimator(MODEL, POSE, DT, x0=x0, horizon=20), times, torques, ys)
    assert all("window fills" in e.message for e in mhe[:19])
    assert all(e.message.startswith("MHE: 1 Gauss-Newton") for e in mhe[19:])

    def rms(estimates):
        err = np.array([e.x[:2] for e in estimates]) - states[:, :2]
        return math.sqrt(np.mean(np.sum(err[30:] ** 2, axis=1)))

    assert rms(mhe) <= 1.01 * rms(ekf)
    assert rms(ekf) < 1.5e-3  # below the 2 mm sensor noise


def test_mhe_disturbance_bounds_hold_with_kkt(offset_run):
    """Bound 8e-4 N m below the 1e-3 N m offset of the right wheel: the bounded QP decides the step."""
    times, torques, _, ys, x0 = offset_run
    bound = 8e-4
    mhe = MovingHorizonEstimator(MODEL, POSE, DT, x0=x0, horizon=10, disturbance_bound=bound)
    estimates = run(mhe, times[:200], torques, ys)
    d = np.array([e.d for e in estimates[9:]])
    assert np.all(np.abs(d) <= bound * (1 + 1e-9))
    assert any("disturbance bounds active" in e.message for e in estimates)
    assert np.mean(d[-50:, 0]) > 0.95 * bound  # pressed against the bound, not clipped elsewhere

    # KKT of the bounded step at the current window, checked here (DAQP solved a reduced QP)
    M, nz = mhe.horizon, mhe.nz
    Z = mhe._Z.ravel().copy()
    Z[5::nz] = np.clip(Z[5::nz] + 3e-4, -bound, bound)  # a guess whose plain step leaves the bounds
    S0 = np.linalg.inv(np.linalg.cholesky(mhe._P_bar[0])).ravel(order="F")
    _, _, _, H_nz, g = (np.array(a) for a in mhe._window(Z, mhe._Y.ravel(), mhe._W.ravel(), mhe._U.ravel(),
                                                          mhe._z_bar[0], S0))
    step, flag, _ = mhe._bounded_step(Z, H_nz, g)
    assert flag == 1
    rows, cols = (np.array(a) for a in mhe._window.f.sparsity_out(3).get_triplet())
    H = np.zeros((M * nz, M * nz))
    H[rows, cols] = H_nz
    grad = H @ step + g
    new = Z + step
    mask = mhe._d_mask
    scale = np.abs(g).max()
    assert np.all(np.abs(new[mask]) <= bound * (1 + 1e-9))
    assert np.all(np.abs(grad[~mask]) <= 1e-8 * scale)  # free states: stationary
    at_upper, at_lower = new >= bound * (1 - 1e-9), new <= -bound * (1 - 1e-9)
    inside = mask & ~at_upper & ~at_lower
    assert np.all(np.abs(grad[inside]) <= 1e-6 * scale)
    assert np.all(grad[mask & at_upper] <= 1e-6 * scale) and np.all(grad[mask & at_lower] >= -1e-6 * scale)
    assert np.any(mask & (at_upper | at_lower))


@pytest.mark.parametrize("cls", [ExtendedKalmanFilter, MovingHorizonEstimator])
def test_nan_measurement_is_skipped(cls, offset_run):
    times, torques, _, ys, x0 = offset_run
    est = cls(MODEL, POSE, DT, x0=x0, **({"horizon": 5} if cls is MovingHorizonEstimator else {}))
    first = est.update([np.nan, 0.0, 0.0], None, times[0])
    assert not first.updated and "skipped" in first.message and np.all(np.isnan(first.innovation))
    np.testing.assert_array_equal(first.x, x0)
    previous = first
    for k in range(1, 12):
        y = ys[k].copy()
        if k == 9:
            y[1] = np.nan
        e = est.update(y, torques[k - 1], times[k])
        if k == 9:
            assert not e.updated and "skipped" in e.message
            assert np.all(np.isnan(e.innovation))
            if cls is ExtendedKalmanFilter:
                z = np.concatenate([previous.x, previous.d])
                np.testing.assert_allclose(np.concatenate([e.x, e.d]), augmented_step(z, torques[k - 1]),
                                           atol=1e-15)
                assert np.trace(e.P) > np.trace(previous.P)
                assert e.message == "measurement skipped (non-finite entries in y): prediction only"
            else:
                assert "MHE: 1 Gauss-Newton" in e.message  # the window still has 4 measurements
        else:
            assert e.updated
        assert np.all(np.isfinite(e.x))
        previous = e


def test_mhe_falls_back_to_the_ekf_on_a_non_finite_step(offset_run):
    """A reading of 1e150 (gate off; the EKF's correction is still finite) overflows the window's Gauss-Newton
    step: the step is not finite, the EKF's estimate is returned. (1e300 never reaches the window: the EKF
    alongside skips it as a non-finite correction, and the default gate rejects both.)"""
    times, torques, _, ys, x0 = offset_run
    mhe = MovingHorizonEstimator(MODEL, POSE, DT, x0=x0, horizon=3, gate_probability=None)
    run(mhe, times[:4], torques, ys)
    y = ys[4].copy()
    y[0] = 1e150
    e = mhe.update(y, torques[3], times[4])
    assert e.message.startswith("MHE step not finite") and "EKF's estimate" in e.message
    np.testing.assert_array_equal(e.x, mhe.ekf._z[:5])  # the filter alongside holds what was returned


def test_bad_inputs_raise():
    x0 = np.zeros(5)
    with pytest.raises(ValueError, match="x0 must have 5 entries"):
        ExtendedKalmanFilter(MODEL, POSE, DT, x0=np.zeros(4))
    with pytest.raises(ValueError, match="x0 must be finite"):
        ExtendedKalmanFilter(MODEL, POSE, DT, x0=[0, 0, np.nan, 0, 0])
    with pytest.raises(ValueError, match="process_covariance must be positive definite"):
        ExtendedKalmanFilter(MODEL, POSE, DT, x0=x0, process_covariance=np.diag([1, 1, 1, 1, -1e-6]))
    with pytest.raises(ValueError, match="process_std"):
        ExtendedKalmanFilter(MODEL, POSE, DT, x0=x0, process_std=[1e-4, 1e-4, 0.0, 1e-3, 1e-3])
    with pytest.raises(ValueError, match="measurement_covariance must be positive definite"):
        ExtendedKalmanFilter(MODEL, POSE, DT, x0=x0, measurement_covariance=[1e-6, 1e-6, 0.0])
    with pytest.raises(ValueError, match="P0 must be positive definite"):
        ExtendedKalmanFilter(MODEL, POSE, DT, x0=x0, P0=np.diag([1, 1, 1, 1, 1, 1, 0.0]))
    with pytest.raises(ValueError, match="P0 must be 7 x 7"):
        ExtendedKalmanFilter(MODEL, POSE, DT, x0=x0, P0=np.eye(5))
    with pytest.raises(ValueError, match="disturbance_std"):
        ExtendedKalmanFilter(MODEL, POSE, DT, x0=x0, disturbance=False, disturbance_std=1e-5)
    with pytest.raises(ValueError, match="pose sensor's covariance at x0 is not positive definite"):
        ExtendedKalmanFilter(MODEL, PoseSensor(0.0, 0.01), DT, x0=x0)
    with pytest.raises(ValueError, match="integrator='rk45'"):
        ExtendedKalmanFilter(MODEL, POSE, DT, x0=x0, integrator="rk45")
    with pytest.raises(ValueError, match="dt must be a positive"):
        ExtendedKalmanFilter(MODEL, POSE, -DT, x0=x0)
    with pytest.raises(ValueError, match="horizon must be an integer >= 2"):
        MovingHorizonEstimator(MODEL, POSE, DT, x0=x0, horizon=1)
    with pytest.raises(ValueError, match="disturbance_bound must be positive"):
        MovingHorizonEstimator(MODEL, POSE, DT, x0=x0, disturbance_bound=[1e-3, -1e-3])
    ekf = ExtendedKalmanFilter(MODEL, POSE, DT, x0=x0)
    with pytest.raises(ValueError, match=r"y must have 3 entries \(x, y, phi\)"):
        ekf.update(np.zeros(5), None, 0.0)
    ekf.update(np.zeros(3), None, 0.0)
    with pytest.raises(ValueError, match="u_prev must have 2 entries"):
        ekf.update(np.zeros(3), np.zeros(3), DT)
    with pytest.raises(ValueError, match="u_prev must be finite"):
        ekf.update(np.zeros(3), [np.inf, 0.0], DT)
    with pytest.raises(ValueError, match="u_prev is None after the first update"):
        ekf.update(np.zeros(3), None, DT)
    with pytest.raises(ValueError, match="not one sample"):
        ekf.update(np.zeros(3), np.zeros(2), 2 * DT)
    with pytest.raises(ValueError, match="t must be a finite number"):
        ekf.update(np.zeros(3), np.zeros(2), math.nan)
    assert ekf.update(np.zeros(3), np.zeros(2), DT).updated  # nothing above changed the filter's clock
    with pytest.raises(TypeError, match="models.Robot"):
        ExtendedKalmanFilter("diff_drive", POSE, DT, x0=x0)


def test_default_noise_of_the_diff_drive():
    """The documented numbers: 1e-6 m, 1e-5 rad, dt |B| 1e-6 N m on v and omega, 2e-5 N m per sample on d."""
    noise = default_noise(MODEL, DT)
    p = MODEL.params
    b_v, b_w = 1 / (p.m * p.r), p.L / (2 * p.r * (p.m * p.d**2 + p.J))  # v', omega' per N m (one wheel)
    expected = [1e-6, 1e-6, 1e-5, DT * b_v * 1e-6 * math.sqrt(2), DT * b_w * 1e-6 * math.sqrt(2)]
    np.testing.assert_allclose(np.sqrt(np.diag(noise.process_covariance)), expected, rtol=1e-9)
    np.testing.assert_allclose(np.sqrt(np.diag(noise.disturbance_covariance)), [2e-5, 2e-5], rtol=1e-12)
    assert noise.initial_covariance.shape == (7, 7)


def test_for_controller_takes_the_controllers_discretisation():
    config = MPCConfig(dt=0.05, integrator="euler", integrator_steps=2)
    controller = OpenLoop(MODEL, figure_eight(), config)
    ekf = ExtendedKalmanFilter.for_controller(controller, POSE, x0=np.zeros(5))
    mhe = MovingHorizonEstimator.for_controller(controller, POSE, x0=np.zeros(5), horizon=4)
    for est in (ekf, mhe):
        assert est.dt == 0.05
    assert ekf.step_map.name() == "euler_2" and mhe.ekf.step_map.name() == "euler_2"


def test_car_without_disturbance_model():
    car = car_like()
    sensor = FullStateSensor(1e-3, 1e-2, 0.05)
    x0 = np.array([0.0, 0.0, 0.1, 0.05, 0.2, 0.0])
    ekf = ExtendedKalmanFilter(car, sensor, DT, x0=x0, disturbance=False)
    mhe = MovingHorizonEstimator(car, sensor, DT, x0=x0, disturbance=False, horizon=3)
    u = np.array([1e-3, 0.0])
    F = discrete_map(car, DT)
    x, meas = x0, sensor.on(car)
    rng = np.random.default_rng(2)
    for k in range(6):
        y = meas.measure(x, rng.standard_normal(6))
        for est in (ekf, mhe):
            e = est.update(y, None if k == 0 else u, k * DT)
            assert e.P.shape == (6, 6) and e.d.shape == (2,) and not e.d.any()
            assert np.all(np.abs(e.x - x) < 0.05)
        x = np.asarray(F(x, u)).ravel()
    assert e.message.startswith("MHE")
