"""State estimation for the MPCs: an extended Kalman filter and a moving-horizon estimator.

Both estimate the augmented state z = [x; d] of the controllers' own
prediction model (``models.discrete_map(model, dt, integrator, integrator_steps)``,
"rk4" with one step by default) with an input disturbance d that the plant
feels as torques u + d:

    x_{k+1} = F(x_k, u_k + d_k) + w_x,    d_{k+1} = d_k + w_d    (a random walk),
    y_k = h(x_k) + v_k,

w_x ~ N(0, Q_x), w_d ~ N(0, Q_d), v_k ~ N(0, R(x_k)), with h and R from a
:mod:`models.sensors` measurement. ``disturbance=False`` drops d (nz = nx).

- :class:`ExtendedKalmanFilter`: predict and correct in one CasADi SX Function
  (Jacobians by AD inside it) evaluated through :class:`mpc.casadi_tools.Buffered` (:mod:`.ekf`).
- :class:`MovingHorizonEstimator`: least squares over a window of the last M
  samples, one or two Gauss-Newton iterations per sample warm started from the
  shifted previous window, the normal equations solved by CasADi's sparse LDL
  inside one Function; a bounded QP (DAQP) only when the unconstrained step
  leaves the disturbance bounds. An EKF runs alongside: it gives the arrival
  cost's covariance, the estimates while the window fills, and the fallback (:mod:`.mhe`).

Both take ``update(y, u_prev, t) -> Estimate``: u_prev is the input held over
the sample that ended at t (None on the first call: no prediction), t the time
of y (no hidden clock: it must be one sample after the previous update's, to a
tolerance relative to dt plus a few float spacings of t, so that a unix-time
clock works; a sample given twice is refused). A late reading (a sensor with a
``delay``) is given as ``update(y, u_prev, t, measured_at=t_y)``: the EKF
corrects its estimate of t_y (kept, with the covariances and inputs, for the
sensor's delay in samples) and predicts it again to t with the inputs sent
since; the MHE places it in its window at t_y. A reading that is not finite,
fails the innovation gate (chi-square on the normalised innovation squared,
``gate_probability``; None: no gate) or gives a correction that is not finite
is skipped and reported (``updated=False``, the message says why); the MHE
leaves it out of its window's cost. One lock per estimator serialises
``update`` and ``reset`` (safe to call from several threads).

Default covariances come from the model's scales (:mod:`mpc.estimation.noise`).
"""

from .ekf import ExtendedKalmanFilter
from .mhe import MovingHorizonEstimator
from .noise import NoiseSettings, default_noise

__all__ = ["ExtendedKalmanFilter", "MovingHorizonEstimator", "NoiseSettings", "default_noise"]
