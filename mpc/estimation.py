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
  (Jacobians by AD inside it) evaluated through :class:`mpc.casadi_tools.Buffered`.
- :class:`MovingHorizonEstimator`: least squares over a window of the last M
  samples, one or two Gauss-Newton iterations per sample warm started from the
  shifted previous window, the normal equations solved by CasADi's sparse LDL
  inside one Function; a bounded QP (DAQP) only when the unconstrained step
  leaves the disturbance bounds. An EKF runs alongside: it gives the arrival
  cost's covariance, the estimates while the window fills, and the fallback.

Both take ``update(y, u_prev, t) -> Estimate``: u_prev is the input held over
the sample that ended at t (None on the first call: no prediction), t the time
of y (no hidden clock: it must be one sample after the previous update's).

Default noise (:func:`default_noise`), per sample, from the model's scales:

- process noise on the coordinates: 1e-6 m on the position rows, 1e-5 rad
  on the other coordinates. The kinematics (the nonholonomic constraints
  integrated by RK4) are exact to far below that; what a model gets wrong
  enters through the forces, that is through the pseudo-velocities and the
  disturbance;
- process noise on the pseudo-velocities: what white torque noise of 0.02 %
  of the default torque limit (1e-6 N m for the diff drive's 5e-3 N m) held
  over a sample does to them, dt |B sigma| with B = df/du at rest: 2.6e-6 m/s
  on v and 6.8e-5 rad/s on omega for the diff drive at dt = 0.033 s: the
  model is taken as right, its errors are left to the disturbance;
- why so small: measured on the figure-eight with the RTI (30 s, seed 0),
  the tracking error after 2 s of ``pose_noise`` (pose only, 2 mm, 0.01 rad)
  with an EKF without disturbance model is 0.78 mm with 1e-4 m, 1e-3 rad and
  2 % torque noise, 0.55 mm with 1e-6 m, 1e-5 rad and 0.2 %, and 0.36 mm with
  the defaults; ``noise`` (full state, 2 mm, 0.01 rad, 1 %): 0.59, 0.41 and
  0.27 mm; the offset-free rows of ``mismatch`` and ``disturbance`` (with the
  disturbance model) stay within 0.07 mm;
- the disturbance's random walk: 0.4 % of the torque limit per sample
  (2e-5 N m for the diff drive). Chosen on the figure-eight with the pose
  sensor (2 mm, 0.01 rad) and a step of (1e-3, -5e-4) N m on the plant
  (RK4 x 4): the EKF's estimate stays within 3e-4 N m of the step from
  0.6 s after it on and wanders by 3e-5 N m rms before it (posterior std
  9e-5 N m). 5e-5 N m per sample settles in 0.5 s but wanders by 7e-5 N m;
  1e-4 N m wanders by 1.3e-4 N m rms (std 3e-4 N m), as much as the band;
  1e-5 N m wanders by 1.6e-5 N m but settles in 0.8 s, with a 20 % larger
  heading error;
- the initial covariance: 5 cm and 0.2 rad (the scenarios' start offset) on
  the coordinates, on the pseudo-velocities what the torque limit does in
  0.1 s (0.039 m/s, 1.0 rad/s), and 20 % of the torque limit (1e-3 N m) on d.

A model without ``default_torque_limit`` has no torque scale: give
``process_std`` (or ``process_covariance``), ``disturbance_std`` and ``P0``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from models.integrate import METHODS, discrete_map
from models.robot import Robot, check_controlled, square_weight, torque_limits
from models.sensors import Measurement, Sensor
from models.validation import check_vector

from .casadi_tools import Buffered

#: Default process noise std per sample on the position rows (m) and on the other coordinates (rad).
DEFAULT_POSITION_STD = 1e-6
DEFAULT_ANGLE_STD = 1e-5
#: White torque noise, as a fraction of the default torque limit, that sets the pseudo-velocities' process noise.
DEFAULT_TORQUE_NOISE_FRACTION = 2e-4
#: The disturbance's random-walk std per sample as a fraction of the default torque limit.
DEFAULT_DISTURBANCE_FRACTION = 0.004
#: Initial std: positions (m), other coordinates (rad), the pseudo-velocities' horizon at full torque (s),
#: and the disturbance as a fraction of the torque limit.
DEFAULT_INITIAL_POSITION_STD = 0.05
DEFAULT_INITIAL_ANGLE_STD = 0.2
DEFAULT_INITIAL_SPEED_TIME = 0.1
DEFAULT_INITIAL_DISTURBANCE_FRACTION = 0.2

#: A prediction must span one sample: |t - t_prev - dt| <= TIME_TOLERANCE dt.
TIME_TOLERANCE = 1e-6


@dataclass(frozen=True, eq=False)
class Estimate:
    """One estimator update.

    Attributes
    ----------
    x : ndarray (nx,)
        State estimate (the heading continuous, not wrapped).
    d : ndarray (nu,)
        Input-disturbance estimate in the inputs' units (zeros without a disturbance model).
    P : ndarray (nz, nz)
        Covariance of z = [x; d] (nz = nx + nd).
    t : float
        Time of the estimate (of the measurement).
    updated : bool
        False when the measurement was skipped (non-finite entries).
    message : str
        What was done (and any failure, with the fallback taken).
    innovation : ndarray (ny,)
        y - h(x_prior), angle rows wrapped to [-pi, pi); NaN when skipped.
    solve_time : float
        Wall-clock seconds of the update.
    """

    x: np.ndarray
    d: np.ndarray
    P: np.ndarray
    t: float
    updated: bool
    message: str
    innovation: np.ndarray
    solve_time: float


@dataclass(frozen=True, eq=False)
class NoiseSettings:
    """Covariances per sample of the estimators' stochastic model.

    Attributes
    ----------
    process_covariance : ndarray (nx, nx)
        Q_x of the state's process noise.
    disturbance_covariance : ndarray (nd, nd)
        Q_d of the disturbance's random walk (0 x 0 without a disturbance model).
    initial_covariance : ndarray (nz, nz)
        P0 of z = [x; d].
    """

    process_covariance: np.ndarray
    disturbance_covariance: np.ndarray
    initial_covariance: np.ndarray


def _input_gain(model: Robot) -> np.ndarray:
    """B = d xdot / du of the pseudo-velocity rows at rest (x = 0, u = 0), nv x nu."""
    x, u = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu)
    B = ca.Function("B", [x, u], [ca.jacobian(model.forward(x, u), u)])
    return np.asarray(B(np.zeros(model.nx), np.zeros(model.nu)))[model.nq:]


def _torque_scale(model: Robot, what: str) -> np.ndarray:
    limit = model.default_torque_limit
    if limit is None or not np.all(np.isfinite(limit)):
        raise ValueError(f"model {model.name!r} has no finite default_torque_limit to scale the default {what} "
                         "from: give it explicitly")
    return np.asarray(limit, dtype=float)


def default_noise(model: Robot, dt: float, disturbance: bool = True) -> NoiseSettings:
    """The default covariances for ``model`` sampled at ``dt`` (see the module's docstring for the rules).

    Raises
    ------
    ValueError
        When the model has no finite ``default_torque_limit`` (no torque scale).
    """
    model = check_controlled(model)
    if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds; got {dt!r}")
    nq = model.nq
    limit = _torque_scale(model, "noise")
    B = _input_gain(model)
    coordinate_std = np.full(nq, DEFAULT_ANGLE_STD)
    coordinate_std[list(model.position_indices)] = DEFAULT_POSITION_STD
    speed_std = dt * np.sqrt(np.square(B) @ np.square(DEFAULT_TORQUE_NOISE_FRACTION * limit))
    initial_coordinate = np.full(nq, DEFAULT_INITIAL_ANGLE_STD)
    initial_coordinate[list(model.position_indices)] = DEFAULT_INITIAL_POSITION_STD
    initial_speed = DEFAULT_INITIAL_SPEED_TIME * np.sqrt(np.square(B) @ np.square(limit))
    nd = model.nu if disturbance else 0
    d_std = (DEFAULT_DISTURBANCE_FRACTION * limit)[:nd]
    initial = np.concatenate([initial_coordinate, initial_speed, (DEFAULT_INITIAL_DISTURBANCE_FRACTION * limit)[:nd]])
    return NoiseSettings(process_covariance=np.diag(np.concatenate([coordinate_std, speed_std]) ** 2),
                         disturbance_covariance=np.diag(d_std**2), initial_covariance=np.diag(initial**2))


def _positive_std(name: str, value: ArrayLike, n: int) -> np.ndarray:
    """One positive finite std or n of them, as an (n,) array, else a ValueError naming ``name``."""
    arr = np.array(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name} must be one number or {n}; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name} must be positive finite numbers (a covariance must be positive definite); "
                         f"got {value!r}")
    return arr


def _bind(sensor: Sensor | Measurement, model: Robot) -> Measurement:
    if isinstance(sensor, Measurement):
        if sensor.nx != model.nx or sensor.model_name != model.name:
            raise ValueError(f"sensor is bound to model {sensor.model_name!r} (nx = {sensor.nx}), "
                             f"not {model.name!r} (nx = {model.nx})")
        return sensor
    if not isinstance(sensor, Sensor):
        raise TypeError(f"sensor must be a models.sensors sensor (with on(model)) or a Measurement; got {sensor!r}")
    return sensor.on(model)


def _wrap_rows(e: ca.SX, rows: tuple[int, ...]) -> ca.SX:
    """Angle rows of e wrapped to [-pi, pi) (the numbers' convention of mpc.problem.wrap_angle)."""
    if not rows:
        return e
    parts = [e[i] - 2 * math.pi * ca.floor((e[i] + math.pi) / (2 * math.pi)) if i in rows else e[i]
             for i in range(e.numel())]
    return ca.vertcat(*parts)


def _time(t: float) -> float:
    if isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer)) or not math.isfinite(t):
        raise ValueError(f"t must be a finite number of seconds; got {t!r}")
    return float(t)


def _inverse_cholesky(name: str, C: np.ndarray) -> np.ndarray:
    """L^-1 with C = L L' (so |L^-1 e|^2 = e' C^-1 e), or a ValueError when C is not positive definite."""
    try:
        L = np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name} is not positive definite") from None
    return np.linalg.inv(L)


class ExtendedKalmanFilter:
    """Extended Kalman filter of the controllers' prediction model with an input-disturbance random walk.

    Parameters
    ----------
    model : Robot
        The controllers' model (sizes nx, nu, nq, nv come from it).
    sensor : sensor spec or Measurement
        E.g. ``models.PoseSensor(2e-3, 0.01)``; bound to ``model`` here.
    dt : float
        Sample time in s (one prediction spans one sample).
    x0 : array (nx,)
        Initial state estimate.
    P0 : array (nz, nz) or (nz,), optional
        Initial covariance of [x; d] (positive definite); default :func:`default_noise`.
    d0 : array (nu,), optional
        Initial disturbance estimate (default zeros).
    process_std : float or array (nx,), optional
        Per-sample std of the state's process noise (Q_x = diag(process_std^2)).
    process_covariance : array (nx, nx), optional
        Q_x itself (positive definite); give at most one of the two. Default :func:`default_noise`.
    disturbance : bool
        Estimate an input disturbance d (random walk, entering as F(x, u + d)).
    disturbance_std : float or array (nu,), optional
        Per-sample std of d's random walk, per input (default :func:`default_noise`).
    measurement_covariance : array (ny, ny) or (ny,), optional
        Overrides the sensor's covariance (constant, positive definite).
    integrator : {"rk4", "euler"}
    integrator_steps : int
        The prediction model's discretisation (as ``MPCConfig``).

    Raises
    ------
    ValueError
        On wrong sizes, non-finite x0, or covariances that are not positive
        definite (the sensor's, evaluated at x0, included).
    """

    def __init__(self, model: Robot, sensor: Sensor | Measurement, dt: float, *, x0: ArrayLike,
                 P0: ArrayLike | None = None, d0: ArrayLike | None = None, process_std: ArrayLike | None = None,
                 process_covariance: ArrayLike | None = None, disturbance: bool = True,
                 disturbance_std: ArrayLike | None = None, measurement_covariance: ArrayLike | None = None,
                 integrator: str = "rk4", integrator_steps: int = 1) -> None:
        self.model = model = check_controlled(model)
        if integrator not in METHODS:
            raise ValueError(f"integrator={integrator!r}: expected one of {METHODS}")
        #: The prediction model x+ = F(x, u) (models.discrete_map: checks dt and the steps).
        self.step_map = discrete_map(model, dt, integrator, integrator_steps)
        self.dt = float(dt)
        if not isinstance(disturbance, bool):
            raise ValueError(f"disturbance must be True or False; got {disturbance!r}")
        self.measurement = _bind(sensor, model)
        nx, nu = model.nx, model.nu
        self.nx, self.nu, self.ny = nx, nu, self.measurement.ny
        self.nd = nu if disturbance else 0
        self.nz = nx + self.nd
        self.disturbance = disturbance
        self.noise = self._noise(process_std, process_covariance, disturbance_std, P0)
        nz = self.nz
        Qz = np.zeros((nz, nz))
        Qz[:nx, :nx] = self.noise.process_covariance
        Qz[nx:, nx:] = self.noise.disturbance_covariance
        Qz.setflags(write=False)
        #: Q of z = [x; d] per sample (nz x nz).
        self.process_covariance = Qz
        self.measurement_covariance = (None if measurement_covariance is None else square_weight(
            "measurement_covariance", measurement_covariance, self.ny, definite=True))
        z, P, u, y = ca.SX.sym("z", nz), ca.SX.sym("P", nz, nz), ca.SX.sym("u", nu), ca.SX.sym("y", self.ny)
        z_pred, P_pred = self.predict_expressions(z, P, u)
        correct = ca.Function("ekf_correction", [z, P, y], list(self.correct_expressions(z, P, y)))
        z_post, P_post, e, R = correct(z_pred, P_pred, y)
        z_only, P_only, e_only, R_only = correct(z, P, y)
        dense = ca.densify
        names_in, names_out = ["z", "P", "u", "y"], ["z_post", "P_post", "innovation", "z_prior", "P_prior", "R"]
        self._predict_correct = Buffered(ca.Function(
            "ekf_update", [z, P, u, y], [z_post, dense(P_post), e, z_pred, dense(P_pred), dense(R)],
            names_in, names_out))
        self._correct = Buffered(ca.Function(
            "ekf_correct", [z, P, y], [z_only, dense(P_only), e_only, z, dense(P), dense(R_only)],
            ["z", "P", "y"], names_out))
        self._predict = Buffered(ca.Function(
            "ekf_predict", [z, P, u], [z_pred, dense(P_pred)], ["z", "P", "u"], ["z_prior", "P_prior"]))
        self._nan_innovation = np.full(self.ny, np.nan)
        self._initial_P = self.noise.initial_covariance
        self.reset(x0, None, d0)

    # -- the stochastic model, written once ------------------------------------------------------------------

    def augmented_map(self, z: Any, u: Any) -> Any:
        """z+ = [F(x, u + d); d] (symbols or numbers)."""
        x = z[:self.nx]
        if self.nd == 0:
            return self.step_map(x, u)
        d = z[self.nx:]
        return ca.vertcat(self.step_map(x, u + d), d)

    def predict_expressions(self, z: ca.SX, P: ca.SX, u: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Prior mean and covariance one sample on: F_aug(z, u) and A P A' + Q, A = dF_aug/dz by AD."""
        z_pred = self.augmented_map(z, u)
        A = ca.jacobian(z_pred, z)
        P_pred = A @ P @ A.T + self.process_covariance
        return z_pred, 0.5 * (P_pred + P_pred.T)

    def correct_expressions(self, z: ca.SX, P: ca.SX, y: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        """Posterior mean, covariance (Joseph form, symmetrised), wrapped innovation, R at z (z, P, y: symbols)."""
        x = z[:self.nx]
        y_pred = self.measurement.h(x)
        H = ca.jacobian(y_pred, z)
        e = _wrap_rows(y - y_pred, self.measurement.angle_rows)
        R = (self.measurement.covariance(x) if self.measurement_covariance is None
             else ca.SX(ca.DM(self.measurement_covariance)))
        S = H @ P @ H.T + R
        K = ca.solve(S, H @ P).T  # P H' S^-1 (S and P symmetric)
        I_KH = ca.SX.eye(self.nz) - K @ H
        P_post = I_KH @ P @ I_KH.T + K @ R @ K.T  # Joseph form
        return z + K @ e, 0.5 * (P_post + P_post.T), e, R

    # -- construction helpers -------------------------------------------------------------------------------

    def _noise(self, process_std: ArrayLike | None, process_covariance: ArrayLike | None,
               disturbance_std: ArrayLike | None, P0: ArrayLike | None) -> NoiseSettings:
        model, nx, nd, nz = self.model, self.nx, self.nd, self.nz
        if process_std is not None and process_covariance is not None:
            raise ValueError("give process_std or process_covariance, not both")
        if disturbance_std is not None and not self.disturbance:
            raise ValueError("disturbance_std is given but disturbance=False (no disturbance model)")
        needs_default = (process_std is None and process_covariance is None) or P0 is None or \
            (self.disturbance and disturbance_std is None)
        defaults = default_noise(model, self.dt, self.disturbance) if needs_default else None
        if process_covariance is not None:
            Qx = square_weight("process_covariance", process_covariance, nx, definite=True)
        elif process_std is not None:
            Qx = np.diag(_positive_std("process_std", process_std, nx) ** 2)
        else:
            assert defaults is not None
            Qx = defaults.process_covariance
        if disturbance_std is not None:
            Qd = np.diag(_positive_std("disturbance_std", disturbance_std, nd) ** 2)
        elif defaults is not None:
            Qd = defaults.disturbance_covariance
        else:
            Qd = np.zeros((0, 0))
        P0_ = (square_weight("P0", P0, nz, definite=True) if P0 is not None
               else defaults.initial_covariance if defaults is not None else None)
        assert P0_ is not None
        for arr in (Qx, Qd, P0_):
            arr.setflags(write=False)
        return NoiseSettings(process_covariance=Qx, disturbance_covariance=Qd, initial_covariance=P0_)

    @classmethod
    def for_controller(cls, controller: Any, sensor: Sensor | Measurement, **kw: Any) -> ExtendedKalmanFilter:
        """The filter of ``controller``'s prediction model: its ``model``, ``config.dt``, integrator and steps.

        ``kw`` are the other keyword arguments (``x0`` is required).
        """
        config = controller.config
        return cls(controller.model, sensor, config.dt, integrator=config.integrator,
                   integrator_steps=config.integrator_steps, **kw)

    # -- lifecycle ------------------------------------------------------------------------------------------

    def reset(self, x0: ArrayLike, P0: ArrayLike | None = None, d0: ArrayLike | None = None) -> None:
        """Start again from ``x0`` (and ``d0``, default zeros) with covariance ``P0`` (default: the initial one).

        Raises
        ------
        ValueError
            On a wrong size, non-finite numbers, a P0 that is not positive
            definite, or a sensor covariance at x0 that is not.
        """
        x0 = check_vector("x0", x0, self.nx)
        d0 = np.zeros(self.nd) if d0 is None else check_vector("d0", d0, self.nd)
        P = self._initial_P if P0 is None else square_weight("P0", P0, self.nz, definite=True)
        if self.measurement_covariance is None:
            R0 = np.asarray(self.measurement.covariance(x0))
            eig = np.linalg.eigvalsh(R0)
            if not np.all(np.isfinite(R0)) or eig.min() <= 1e-300:
                raise ValueError(f"the {self.measurement.name} sensor's covariance at x0 is not positive definite "
                                 f"(diagonal {np.diag(R0)}): give the sensor non-zero noise or give "
                                 "measurement_covariance")
        self._z = np.concatenate([x0, d0])
        self._P = np.array(P, dtype=float)
        self._t: float | None = None
        # the last update's prior and measurement covariance (read by the MHE that owns this filter)
        self.last_prior: tuple[np.ndarray, np.ndarray] = (self._z.copy(), self._P.copy())
        self.last_measurement_covariance: np.ndarray | None = None

    @property
    def t(self) -> float | None:
        """Time of the last update (None before the first)."""
        return self._t

    def update(self, y: ArrayLike, u_prev: ArrayLike | None, t: float) -> Estimate:
        """Predict one sample with ``u_prev`` (None on the first call: none), then correct with ``y``.

        Parameters
        ----------
        y : array (ny,)
            The measurement at t; any non-finite entry (NaN: a missed reading)
            skips the correction (prediction only, ``updated=False``).
        u_prev : array (nu,) or None
            The input held over [t - dt, t). None only on the first call
            after construction or :meth:`reset` (x0 is then the prior at t);
            given on the first call, x0 is the estimate at t - dt.
        t : float
            Time of y: one sample after the previous update's.

        Raises
        ------
        ValueError
            On a wrong size of y or u_prev, a non-finite u_prev or t, u_prev None
            after the first update, or t not one sample after the last.
        """
        start = time.perf_counter()
        y = np.asarray(y, dtype=float)
        if y.shape != (self.ny,):
            raise ValueError(f"y must have {self.ny} entries ({', '.join(self.measurement.labels)}); "
                             f"got shape {y.shape}")
        t = _time(t)
        measured = bool(np.isfinite(y).all())
        if u_prev is None:
            if self._t is not None:
                raise ValueError("u_prev is None after the first update: give the input held since the last "
                                 "update (or reset the filter)")
            if measured:
                z, P, e, z_prior, P_prior, R = self._correct(self._z, self._P.ravel(), y)
                message = "corrected (first measurement, no prediction)"
            else:
                z, P, e, z_prior, P_prior, R = self._z, self._P, self._nan_innovation, self._z, self._P, None
                message = "measurement skipped (non-finite entries in y): the initial estimate"
        else:
            u = np.asarray(u_prev, dtype=float)
            if u.shape != (self.nu,):
                raise ValueError(f"u_prev must have {self.nu} entries; got shape {u.shape}")
            if not np.isfinite(u).all():
                raise ValueError(f"u_prev must be finite; got {u}")
            if self._t is not None and abs(t - self._t - self.dt) > TIME_TOLERANCE * self.dt:
                raise ValueError(f"t={t!r} is not one sample (dt = {self.dt}) after the last update's t={self._t!r}")
            if measured:
                z, P, e, z_prior, P_prior, R = self._predict_correct(self._z, self._P.ravel(), u, y)
                message = "predicted and corrected"
            else:
                z, P = self._predict(self._z, self._P.ravel(), u)
                e, z_prior, P_prior, R = self._nan_innovation, z, P, None
                message = "measurement skipped (non-finite entries in y): prediction only"
        self._z = z = z.copy()
        self._P = P = P.reshape(self.nz, self.nz).copy()
        z.setflags(write=False)  # the Estimate's x and d are views of the filter's own state
        P.setflags(write=False)
        self._t = t
        self.last_prior = (z_prior, P_prior.reshape(self.nz, self.nz))
        self.last_measurement_covariance = None if R is None else R.reshape(self.ny, self.ny)
        nx = self.nx
        d = z[nx:] if self.nd else np.zeros(self.nu)
        return Estimate(x=z[:nx], d=d, P=P, t=t, updated=measured, message=message, innovation=e.copy(),
                        solve_time=time.perf_counter() - start)


#: DAQP's exit flags that mean a solution (1 optimal, 2 soft optimal).
DAQP_SOLVED = (1, 2)
#: DAQP's primal tolerance on the bounded step, relative to the disturbance bounds (its default 1e-6 is
#: absolute, a thousandth of a 1e-3 N m bound).
QP_PRIMAL_TOLERANCE = 1e-10


class MovingHorizonEstimator:
    """Moving-horizon estimation of z = [x; d] by Gauss-Newton on a window of the last M samples.

    The window holds the last M measurements y_0..y_{M-1} (times t - (M-1) dt .. t)
    and the M - 1 inputs between them; the decision variables are the window's
    states and disturbances z_0..z_{M-1}. The cost (least squares):

        |z_0 - z_bar|^2_{P_bar^-1} + sum_i |wrap(y_i - h(x_i))|^2_{R_i^-1}
        + sum_i |x_{i+1} - F(x_i, u_i + d_i)|^2_{Q_x^-1} + |d_{i+1} - d_i|^2_{Q_d^-1},

    with |d_i| <= disturbance_bound. The arrival cost: z_bar is the estimate
    this estimator returned one sample before the window's start, propagated
    one sample (it used no measurement in the window), P_bar the prior
    covariance of the EKF run alongside at the window's start. R_i is the
    sensor's covariance at the EKF's prior of that sample (fixed when the
    sample arrives, so the cost stays least squares); a skipped (non-finite)
    measurement has no residual.

    Each update runs ``gauss_newton_iterations`` Gauss-Newton steps from the
    shifted previous window (the new sample's node starts at the EKF's
    estimate). J'J is the exact Gauss-Newton Hessian of the cost; the normal
    equations are solved by CasADi's sparse LDL inside one Function. When the
    step takes a disturbance outside its bound, the bounded QP of the same
    step is solved by DAQP instead (never a clip). ``Estimate.P`` is the last
    node's block of the inverse Gauss-Newton Hessian (bounds ignored).

    Until M samples exist (skipped measurements count), and whenever a step is
    not finite or the QP fails, the estimate is the EKF's (the message says
    so); after a failure the next window starts from the EKF's estimates.

    Parameters
    ----------
    model, sensor, dt, x0, P0, d0, process_std, process_covariance, disturbance, disturbance_std,
    measurement_covariance, integrator, integrator_steps
        As :class:`ExtendedKalmanFilter` (the EKF alongside gets the same).
    horizon : int
        M, the number of samples in the window (>= 2).
    disturbance_bound : float or array (nu,), optional
        |d_i| <= bound_i (inf: none). Default: the model's default torque
        limit (a disturbance beyond it would saturate the actuators), else none.
    gauss_newton_iterations : int
        Gauss-Newton steps per update (>= 1).
    """

    def __init__(self, model: Robot, sensor: Sensor | Measurement, dt: float, *, horizon: int = 20,
                 x0: ArrayLike, P0: ArrayLike | None = None, d0: ArrayLike | None = None,
                 process_std: ArrayLike | None = None, process_covariance: ArrayLike | None = None,
                 disturbance: bool = True, disturbance_std: ArrayLike | None = None,
                 measurement_covariance: ArrayLike | None = None, disturbance_bound: ArrayLike | None = None,
                 gauss_newton_iterations: int = 1, integrator: str = "rk4", integrator_steps: int = 1) -> None:
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 2:
            raise ValueError(f"horizon must be an integer >= 2 (samples in the window); got {horizon!r}")
        if isinstance(gauss_newton_iterations, bool) or not isinstance(gauss_newton_iterations, (int, np.integer)) \
                or gauss_newton_iterations < 1:
            raise ValueError(f"gauss_newton_iterations must be a positive integer; got {gauss_newton_iterations!r}")
        self.ekf = ExtendedKalmanFilter(
            model, sensor, dt, x0=x0, P0=P0, d0=d0, process_std=process_std,
            process_covariance=process_covariance, disturbance=disturbance, disturbance_std=disturbance_std,
            measurement_covariance=measurement_covariance, integrator=integrator, integrator_steps=integrator_steps)
        ekf = self.ekf
        self.model, self.measurement, self.dt = ekf.model, ekf.measurement, ekf.dt
        self.nx, self.nu, self.nd, self.nz, self.ny = ekf.nx, ekf.nu, ekf.nd, ekf.nz, ekf.ny
        self.horizon = M = int(horizon)
        self.gauss_newton_iterations = int(gauss_newton_iterations)
        if disturbance_bound is not None and not disturbance:
            raise ValueError("disturbance_bound is given but disturbance=False (no disturbance model)")
        limit = self.model.default_torque_limit
        bound = (torque_limits("disturbance_bound", disturbance_bound, self.nu) if disturbance_bound is not None
                 else np.asarray(limit, dtype=float) if limit is not None else np.full(self.nu, np.inf))
        self.disturbance_bound = bound[:self.nd].copy()
        self.disturbance_bound.setflags(write=False)
        nz, nx = self.nz, self.nx
        upper = np.tile(np.concatenate([np.full(nx, np.inf), self.disturbance_bound]), M)
        self._upper, self._lower = upper, -upper
        self._bounded = bool(np.isfinite(upper).any())
        self._d_mask = np.tile(np.concatenate([np.zeros(nx, bool), np.ones(self.nd, bool)]), M)
        # the bounded QP's variables in units of their bounds (of d's initial std where there is no bound)
        d_std = np.sqrt(np.diag(ekf.noise.initial_covariance)[nx:])
        self._qp_scale = np.tile(np.where(np.isfinite(self.disturbance_bound), self.disturbance_bound, d_std), M)
        self._window = Buffered(self._build_window(ekf))
        self._reduced = Buffered(self._build_reduction(self._window.f.sparsity_out(3)))
        z, u = ca.SX.sym("z", nz), ca.SX.sym("u", self.nu)
        self._propagate = Buffered(ca.Function("mhe_propagate", [z, u], [ekf.augmented_map(z, u)]))
        self.reset(x0, P0, d0)

    def _build_window(self, ekf: ExtendedKalmanFilter) -> ca.Function:
        """(Z, Y, W, U, z_bar, S0) -> (dZ, P_last, cost, H, g): one Gauss-Newton step of the window's least squares."""
        M, nx, nd, nz, ny, nu = self.horizon, self.nx, self.nd, self.nz, self.ny, self.nu
        Zv = ca.SX.sym("Z", nz * M)
        Yv, Wv, Uv = ca.SX.sym("Y", ny * M), ca.SX.sym("W", ny * ny * M), ca.SX.sym("U", nu * (M - 1))
        z_bar, S0v = ca.SX.sym("z_bar", nz), ca.SX.sym("S0", nz * nz)
        Z, Y, W, U = ca.reshape(Zv, nz, M), ca.reshape(Yv, ny, M), ca.reshape(Wv, ny * ny, M), ca.reshape(Uv, nu, M - 1)
        Sx = ca.DM(_inverse_cholesky("process_covariance", ekf.noise.process_covariance))
        residuals = [ca.reshape(S0v, nz, nz) @ (Z[:, 0] - z_bar)]
        if nd:
            Sd = ca.DM(_inverse_cholesky("disturbance covariance", ekf.noise.disturbance_covariance))
        for i in range(M):
            x = Z[:nx, i]
            e = _wrap_rows(Y[:, i] - self.measurement.h(x), self.measurement.angle_rows)
            residuals.append(ca.reshape(W[:, i], ny, ny) @ e)
            if i < M - 1:
                residuals.append(Sx @ (Z[:nx, i + 1] - ekf.augmented_map(Z[:, i], U[:, i])[:nx]))
                if nd:
                    residuals.append(Sd @ (Z[nx:, i + 1] - Z[nx:, i]))
        r = ca.vertcat(*residuals)
        J = ca.jacobian(r, Zv)
        H, g, cost = J.T @ J, J.T @ r, ca.dot(r, r)
        inputs = [Zv, Yv, Wv, Uv, z_bar, S0v]
        names = ["Z", "Y", "W", "U", "z_bar", "S0"]
        normal = ca.Function("mhe_normal_equations", inputs, [H, g, cost], names, ["H", "g", "cost"])
        sym = [ca.MX.sym(n, s.sparsity()) for n, s in zip(names, inputs)]
        Hm, gm, cm = normal(*sym)
        last = np.zeros((nz * M, nz))
        last[nz * (M - 1):] = np.eye(nz)  # selects the last node
        X = ca.solve(Hm, ca.horzcat(-gm, ca.sparsify(ca.DM(last))), "ldl")
        dense = ca.densify
        return ca.Function("mhe_gauss_newton", sym, [dense(X[:, 0]), dense(X[nz * (M - 1):, 1:]), cm, Hm,
                                                     dense(gm)], names,
                           ["dZ", "P_last", "cost", "H", "g"])

    def _build_reduction(self, H_sparsity: ca.Sparsity) -> ca.Function:
        """(H, g) -> (H_dd, g_dd, a, B): the step's QP reduced onto the disturbances by eliminating the states.

        With the variables split into states (s) and disturbances (r), the states' part of the step minimising
        1/2 s' H s + g' s for given r is s_x = a + B s_r (a = -H_xx^-1 g_x, B = -H_xx^-1 H_xr, CasADi's sparse
        LDL), and the reduced QP in s_r has H_rr + H_rx B and g_r + H_rx a.
        """
        H, g = ca.MX.sym("H", H_sparsity), ca.MX.sym("g", H_sparsity.size1())
        ix, ir = np.flatnonzero(~self._d_mask).tolist(), np.flatnonzero(self._d_mask).tolist()
        H_xx, H_xr, H_rx, H_rr = H[ix, ix], H[ix, ir], H[ir, ix], H[ir, ir]
        X = ca.solve(H_xx, ca.horzcat(-g[ix], -H_xr), "ldl")
        a, B = X[:, 0], X[:, 1:]
        dense = ca.densify
        return ca.Function("mhe_reduced_qp", [H, g], [dense(H_rr + H_rx @ B), dense(g[ir] + H_rx @ a), dense(a),
                                                      dense(B)], ["H", "g"], ["H_dd", "g_dd", "a", "B"])

    @classmethod
    def for_controller(cls, controller: Any, sensor: Sensor | Measurement, **kw: Any) -> MovingHorizonEstimator:
        """The estimator of ``controller``'s prediction model (``model``, ``config.dt``, integrator, steps)."""
        config = controller.config
        return cls(controller.model, sensor, config.dt, integrator=config.integrator,
                   integrator_steps=config.integrator_steps, **kw)

    def reset(self, x0: ArrayLike, P0: ArrayLike | None = None, d0: ArrayLike | None = None) -> None:
        """Start again from ``x0`` (``d0``) with covariance ``P0`` (default the initial one); the window empties."""
        self.ekf.reset(x0, P0, d0)
        M, nz, ny, nu = self.horizon, self.nz, self.ny, self.nu
        self._count = 0
        self._Z = np.zeros((M, nz))  # warm start (then solution) of the window's nodes
        self._Y = np.zeros((M, ny))
        self._W = np.zeros((M, ny * ny))  # R^-1/2 of each node's measurement (zero: skipped)
        self._U = np.zeros((max(M - 1, 1), nu))
        self._z_bar = np.zeros((M, nz))  # each node's prior mean (the previous estimate propagated)
        self._P_bar = np.zeros((M, nz, nz))  # the EKF's prior covariance at each node
        self._ekf_z = np.zeros((M, nz))  # the EKF's estimates (restart after a failure)
        self._returned: np.ndarray | None = None
        self._fresh = True  # the window's guess is the EKF's (after warm-up or a failure)

    def update(self, y: ArrayLike, u_prev: ArrayLike | None, t: float) -> Estimate:
        """One sample: the EKF alongside, then the window's Gauss-Newton step(s) (see the class docstring).

        Parameters and exceptions as :meth:`ExtendedKalmanFilter.update`; ``innovation`` is the EKF's.
        """
        start = time.perf_counter()
        first = self.ekf.t is None
        ekf = self.ekf.update(y, u_prev, t)  # validates y, u_prev and t
        z_prior, P_prior = self.ekf.last_prior
        y = np.asarray(y, dtype=float)
        nx, nz, M = self.nx, self.nz, self.horizon
        for arr in (self._Z, self._Y, self._W, self._z_bar, self._P_bar, self._ekf_z):
            arr[:-1] = arr[1:]
        if not first:
            self._U[:-1] = self._U[1:]
            self._U[-1] = u_prev
        if self._returned is None or u_prev is None:  # the first sample: the EKF's prior (x0, or x0 predicted)
            self._z_bar[-1] = z_prior
        else:
            self._z_bar[-1] = self._propagate(self._returned, u_prev)[0]
        self._P_bar[-1] = P_prior
        z_ekf = np.concatenate([ekf.x, ekf.d[:self.nd]])
        self._ekf_z[-1] = z_ekf
        self._Z[-1] = z_ekf
        if ekf.updated:
            R = self.ekf.last_measurement_covariance
            assert R is not None
            self._Y[-1] = y
            self._W[-1] = _inverse_cholesky("the measurement covariance", R).ravel(order="F")
        else:
            self._Y[-1] = 0.0
            self._W[-1] = 0.0
        self._count += 1
        if self._count < M:
            return self._fallback(ekf, z_ekf, start, f"EKF estimate while the MHE window fills "
                                  f"({self._count} of {M} samples)")
        if self._fresh:
            self._Z[:] = self._ekf_z
        S0 = _inverse_cholesky("the EKF's prior covariance", self._P_bar[0]).ravel(order="F")
        Z = self._Z.ravel()  # node by node (a copy of the rows would do as well)
        qp_iterations = 0
        cost = math.nan
        P_last = None
        for _ in range(self.gauss_newton_iterations):
            dZ, P_last, cost_view, H, g = self._window(Z, self._Y.ravel(), self._W.ravel(), self._U.ravel(),
                                                        self._z_bar[0], S0)
            cost = float(cost_view[0])
            Z_new = Z + dZ
            if not (np.isfinite(Z_new).all() and math.isfinite(cost)):
                self._fresh = True
                return self._fallback(ekf, z_ekf, start, "MHE step not finite (Gauss-Newton on the window): "
                                      "the EKF's estimate; the next window starts from the EKF's estimates")
            if self._bounded and np.any(np.abs(Z_new[self._d_mask]) > self._upper[self._d_mask]):
                step, flag, iterations = self._bounded_step(Z, H, g)
                qp_iterations += iterations
                if flag not in DAQP_SOLVED or not np.isfinite(step).all():
                    self._fresh = True
                    return self._fallback(ekf, z_ekf, start, f"MHE bounded QP failed (DAQP exit flag {flag}): "
                                          "the EKF's estimate; the next window starts from the EKF's estimates")
                Z_new = Z + step
            Z = Z_new
        assert P_last is not None
        self._Z = Z.reshape(M, nz).copy()
        self._fresh = False
        z = self._Z[-1].copy()
        self._returned = z
        P = P_last.reshape(nz, nz, order="F")
        P = 0.5 * (P + P.T)
        z.setflags(write=False)
        P.setflags(write=False)
        message = (f"MHE: {self.gauss_newton_iterations} Gauss-Newton iteration(s), cost {cost:.4g}"
                   + (f"; disturbance bounds active (DAQP, {qp_iterations} iterations)" if qp_iterations else ""))
        d = z[nx:] if self.nd else np.zeros(self.nu)
        return Estimate(x=z[:nx], d=d, P=P, t=ekf.t, updated=ekf.updated, message=_skipped(ekf) + message,
                        innovation=ekf.innovation, solve_time=time.perf_counter() - start)

    def _bounded_step(self, Z: np.ndarray, H_nonzeros: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, int, int]:
        """min 1/2 s' H s + g' s s.t. lower <= Z + s <= upper (bounds on the disturbances only), by DAQP.

        The states are eliminated first (:meth:`_build_reduction`): DAQP solves the dense QP in the nd M
        disturbance steps alone, every one of them with simple bounds.
        """
        import daqp

        H_dd, g_dd, a, B = self._reduced(H_nonzeros, g)
        n = g_dd.size
        mask, scale = self._d_mask, self._qp_scale
        H_dd = H_dd.reshape(n, n, order="F") * np.outer(scale, scale)  # in units of the bounds: O(1) numbers
        scaled, _, flag, info = daqp.solve(0.5 * (H_dd + H_dd.T), g_dd * scale, np.zeros((0, n)),
                                           (self._upper[mask] - Z[mask]) / scale,
                                           (self._lower[mask] - Z[mask]) / scale, np.zeros(n, dtype=np.int32),
                                           primal_tol=QP_PRIMAL_TOLERANCE)
        step_d = np.asarray(scaled) * scale
        step = np.empty(Z.size)
        step[mask] = step_d
        step[~mask] = a + B.reshape(a.size, n, order="F") @ step_d
        return step, int(flag), int(info.get("iterations", 0))

    def _fallback(self, ekf: Estimate, z_ekf: np.ndarray, start: float, message: str) -> Estimate:
        self._returned = z_ekf.copy()
        return Estimate(x=ekf.x, d=ekf.d, P=ekf.P, t=ekf.t, updated=ekf.updated, message=_skipped(ekf) + message,
                        innovation=ekf.innovation, solve_time=time.perf_counter() - start)


def _skipped(ekf: Estimate) -> str:
    return "" if ekf.updated else "measurement skipped (non-finite entries in y); "


__all__ = ["DAQP_SOLVED", "Estimate", "ExtendedKalmanFilter", "MovingHorizonEstimator", "NoiseSettings",
           "default_noise"]
