"""The extended Kalman filter of the controllers' prediction model with an input-disturbance random walk."""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from models.angles import wrap_rows
from models.integrate import METHODS, discrete_map
from models.robot import Robot, check_controlled, square_weight
from models.sensors import Measurement, Sensor
from models.validation import check_vector

from ..casadi_tools import Buffered
from ..contract import Estimate
from .checks import (
    TIME_TOLERANCE,
    TIME_ULPS,
    bind_measurement,
    check_time,
    covariance_in_range,
    gate_threshold,
    positive_std,
)
from .noise import NoiseSettings, default_noise

#: The default probability of the innovation gate: 1 in 10^6 normal readings is rejected. A real filter
#: is not quite consistent (a torque step its random walk did not expect gives NIS ~30 for three pose
#: rows in the estimation benchmark, where 0.9999 would reject some); the outliers the gate is for are far
#: beyond (a 1 m error in a 2 mm pose reading: NIS ~2.5e5).
DEFAULT_GATE_PROBABILITY = 1 - 1e-6


#: The default number of readings in a row the gate rejects before it opens: one, an isolated outlier. A
#: model error or a disturbance step the random walk did not expect raises the innovations over several
#: samples; rejecting more of them delays the estimate that would correct it.
DEFAULT_GATE_REACQUIRE_AFTER = 1


class ExtendedKalmanFilter:
    """Extended Kalman filter of the controllers' prediction model with an input-disturbance random walk.

    Each update predicts one sample, then corrects with the reading unless it
    is skipped; a skipped reading gives the prediction alone, with
    ``updated=False`` and a message that says why:

    - non-finite entries in y (a missed reading);
    - the innovation gate: the normalised innovation squared
      e' S^-1 e (S = H P H' + R) above the chi-square quantile of
      ``gate_probability`` with ny degrees of freedom (an outlier: with the
      filter's noise model, a fraction 1 - gate_probability of the normal
      readings is rejected; more when the noise model is too optimistic,
      the innovations larger than it expects). After ``gate_reacquire_after`` rejections in a
      row the estimate, not the readings, is taken as off (a model error, a
      disturbance step the random walk did not expect, a lost filter): the
      gate opens, and the readings are used as without a gate (the message
      says "gate open") until one passes it, which closes it again. So the
      gate drops at most the first ``gate_reacquire_after`` readings of an
      excursion, and an outlier burst longer than that is taken as without
      a gate;
    - a correction that is not finite (a reading so large that e' S^-1 e
      overflows), gate or no gate.

    A prediction that is not finite (the state or its covariance overflowed,
    e.g. under an input of 1e200 N m) keeps the previous estimate
    (``updated=False``, the message says so; reset the filter).

    Thread safety: :meth:`update` and :meth:`reset` take one lock, so one
    filter updated from two threads gives each call a whole update. A sample
    is fused once: an update at the time of the last one (a sample given
    twice, e.g. by two threads feeding the same readings) is refused with a
    ValueError and changes nothing; it is never predicted twice.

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
    gate_probability : float or None
        Probability of the innovation gate (class docstring), in (0, 1);
        None switches the gate off.
    gate_reacquire_after : int
        Readings in a row the gate rejects before it opens (>= 1; class docstring).

    Attributes
    ----------
    gate_threshold : float or None
        The gate's chi-square quantile (None without a gate).

    Raises
    ------
    ValueError
        On wrong sizes, non-finite x0, covariances that are not positive
        definite (the sensor's, evaluated at x0, included), or variances
        (stds squared, eigenvalues of the covariances) outside
        [MIN_VARIANCE, MAX_VARIANCE] of :mod:`mpc.estimation.checks`, whose
        products or inverses would overflow.
    """

    def __init__(self, model: Robot, sensor: Sensor | Measurement, dt: float, *, x0: ArrayLike,
                 P0: ArrayLike | None = None, d0: ArrayLike | None = None, process_std: ArrayLike | None = None,
                 process_covariance: ArrayLike | None = None, disturbance: bool = True,
                 disturbance_std: ArrayLike | None = None, measurement_covariance: ArrayLike | None = None,
                 integrator: str = "rk4", integrator_steps: int = 1,
                 gate_probability: float | None = DEFAULT_GATE_PROBABILITY,
                 gate_reacquire_after: int = DEFAULT_GATE_REACQUIRE_AFTER) -> None:
        self.model = model = check_controlled(model)
        if integrator not in METHODS:
            raise ValueError(f"integrator={integrator!r}: expected one of {METHODS}")
        #: The prediction model x+ = F(x, u) (models.discrete_map: checks dt and the steps).
        self.step_map = discrete_map(model, dt, integrator, integrator_steps)
        self.dt = float(dt)
        if not isinstance(disturbance, bool):
            raise ValueError(f"disturbance must be True or False; got {disturbance!r}")
        self.measurement = bind_measurement(sensor, model)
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
        self.measurement_covariance = (None if measurement_covariance is None else covariance_in_range(
            "measurement_covariance", square_weight("measurement_covariance", measurement_covariance, self.ny,
                                                    definite=True)))
        self.gate_probability = gate_probability
        self.gate_threshold = gate_threshold(gate_probability, self.ny)
        if isinstance(gate_reacquire_after, bool) or not isinstance(gate_reacquire_after, (int, np.integer)) \
                or gate_reacquire_after < 1:
            raise ValueError(f"gate_reacquire_after must be a positive integer (readings in a row the gate "
                             f"rejects before it opens); got {gate_reacquire_after!r}")
        self.gate_reacquire_after = int(gate_reacquire_after)
        z, P, u, y = ca.SX.sym("z", nz), ca.SX.sym("P", nz, nz), ca.SX.sym("u", nu), ca.SX.sym("y", self.ny)
        z_pred, P_pred = self.predict_expressions(z, P, u)
        correct = ca.Function("ekf_correction", [z, P, y], list(self.correct_expressions(z, P, y)))
        z_post, P_post, e, R, nis = correct(z_pred, P_pred, y)
        z_only, P_only, e_only, R_only, nis_only = correct(z, P, y)
        dense = ca.densify

        def total(z: ca.SX, P: ca.SX) -> ca.SX:
            # finite exactly when z and P are (or the sum overflows): P is positive semidefinite, so its
            # off-diagonal entries are bounded by its diagonal
            return ca.sum1(z) + ca.trace(P)

        # checks = [NIS, total of the posterior]: one cheap test per update that everything is finite
        names_in = ["z", "P", "u", "y"]
        names_out = ["z_post", "P_post", "innovation", "z_prior", "P_prior", "R", "checks"]
        self._predict_correct = Buffered(ca.Function(
            "ekf_update", [z, P, u, y], [z_post, dense(P_post), e, z_pred, dense(P_pred), dense(R),
                                         ca.vertcat(nis, total(z_post, P_post))],
            names_in, names_out))
        self._correct = Buffered(ca.Function(
            "ekf_correct", [z, P, y], [z_only, dense(P_only), e_only, z, dense(P), dense(R_only),
                                       ca.vertcat(nis_only, total(z_only, P_only))],
            ["z", "P", "y"], names_out))
        self._predict = Buffered(ca.Function(
            "ekf_predict", [z, P, u], [z_pred, dense(P_pred), total(z_pred, P_pred)], ["z", "P", "u"],
            ["z_prior", "P_prior", "total"]))
        self._nan_innovation = np.full(self.ny, np.nan)
        self._initial_P = self.noise.initial_covariance
        self._lock = threading.Lock()
        self._time_tolerance = TIME_TOLERANCE * self.dt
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

    def correct_expressions(self, z: ca.SX, P: ca.SX, y: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
        """Posterior mean, covariance (Joseph form, symmetrised), wrapped innovation e, R at z, and the
        normalised innovation squared e' S^-1 e (S = H P H' + R) of the gate (z, P, y: symbols)."""
        x = z[:self.nx]
        y_pred = self.measurement.h(x)
        H = ca.jacobian(y_pred, z)
        e = wrap_rows(y - y_pred, self.measurement.angle_rows)
        R = (self.measurement.covariance(x) if self.measurement_covariance is None
             else ca.SX(ca.DM(self.measurement_covariance)))
        S = H @ P @ H.T + R
        X = ca.solve(S, ca.horzcat(H @ P, e))  # S^-1 [H P, e] in one solve
        K = X[:, :self.nz].T  # P H' S^-1 (S and P symmetric)
        nis = ca.dot(e, X[:, self.nz])
        I_KH = ca.SX.eye(self.nz) - K @ H
        P_post = I_KH @ P @ I_KH.T + K @ R @ K.T  # Joseph form
        return z + K @ e, 0.5 * (P_post + P_post.T), e, R, nis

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
            Qx = covariance_in_range("process_covariance",
                                     square_weight("process_covariance", process_covariance, nx, definite=True))
        elif process_std is not None:
            Qx = np.diag(positive_std("process_std", process_std, nx) ** 2)
        else:
            assert defaults is not None
            Qx = defaults.process_covariance
        if disturbance_std is not None:
            Qd = np.diag(positive_std("disturbance_std", disturbance_std, nd) ** 2)
        elif defaults is not None:
            Qd = defaults.disturbance_covariance
        else:
            Qd = np.zeros((0, 0))
        P0_ = (covariance_in_range("P0", square_weight("P0", P0, nz, definite=True)) if P0 is not None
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
            definite or whose eigenvalues lie outside [MIN_VARIANCE, MAX_VARIANCE],
            or a sensor covariance at x0 that is not positive definite.
        """
        x0 = check_vector("x0", x0, self.nx)
        d0 = np.zeros(self.nd) if d0 is None else check_vector("d0", d0, self.nd)
        P = self._initial_P if P0 is None else covariance_in_range(
            "P0", square_weight("P0", P0, self.nz, definite=True))
        if self.measurement_covariance is None:
            R0 = np.asarray(self.measurement.covariance(x0))
            eig = np.linalg.eigvalsh(R0)
            if not np.all(np.isfinite(R0)) or eig.min() <= 1e-300:
                raise ValueError(f"the {self.measurement.name} sensor's covariance at x0 is not positive definite "
                                 f"(diagonal {np.diag(R0)}): give the sensor non-zero noise or give "
                                 "measurement_covariance")
            covariance_in_range(f"the {self.measurement.name} sensor's covariance at x0", R0)
        with self._lock:
            self._z = np.concatenate([x0, d0])
            self._P = np.array(P, dtype=float)
            self._t: float | None = None
            self._rejections = 0  # readings in a row rejected by the gate (at gate_reacquire_after: open)
            # the last update's prior and measurement covariance (read by the MHE that owns this filter)
            self.last_prior: tuple[np.ndarray, np.ndarray] = (self._z.copy(), self._P.copy())
            self.last_measurement_covariance: np.ndarray | None = None
            #: Why the last reading was not used as given ("" when it was): read by the MHE.
            self.last_note = ""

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
            skips the correction (prediction only, ``updated=False``), and so
            do the innovation gate and a correction that is not finite (class
            docstring). ``innovation`` is NaN for a non-finite reading and
            the rejected innovation for the others.
        u_prev : array (nu,) or None
            The input held over [t - dt, t). None only on the first call
            after construction or :meth:`reset` (x0 is then the prior at t);
            given on the first call, x0 is the estimate at t - dt.
        t : float
            Time of y: one sample after the previous update's, to TIME_TOLERANCE dt
            + TIME_ULPS ulp(t) (:mod:`mpc.estimation.checks`).

        Raises
        ------
        ValueError
            On a wrong size of y or u_prev, a non-finite u_prev or t, u_prev None
            after the first update, t at the last update's time (a sample given
            twice: refused, the filter unchanged) or t not one sample after it.
        """
        with self._lock:  # one update at a time (the Buffered functions are not re-entrant)
            start = time.perf_counter()
            y = np.asarray(y, dtype=float)
            if y.shape != (self.ny,):
                raise ValueError(f"y must have {self.ny} entries ({', '.join(self.measurement.labels)}); "
                                 f"got shape {y.shape}")
            t = check_time(t)
            last = self._t
            tolerance = self._time_tolerance + TIME_ULPS * math.ulp(t)
            if last is not None and abs(t - last) <= tolerance:
                raise ValueError(f"t={t!r} is the time of the last update: a sample given twice is refused (it "
                                 "would be predicted twice); the estimate is unchanged")
            measured = bool(np.isfinite(y).all())
            predicted = u_prev is not None
            R: np.ndarray | None
            if u_prev is None:
                if last is not None:
                    raise ValueError("u_prev is None after the first update: give the input held since the last "
                                     "update (or reset the filter)")
                if measured:
                    z, P, e, z_prior, P_prior, R, checks = self._correct(self._z, self._P.ravel(), y)
                else:
                    z_prior, P_prior = self._z, self._P
                    prior_ok = True
            else:
                u = np.asarray(u_prev, dtype=float)
                if u.shape != (self.nu,):
                    raise ValueError(f"u_prev must have {self.nu} entries; got shape {u.shape}")
                if not np.isfinite(u).all():
                    raise ValueError(f"u_prev must be finite; got {u}")
                if last is not None and abs(t - last - self.dt) > tolerance:
                    raise ValueError(f"t={t!r} is not one sample (dt = {self.dt}) after the last update's t={last!r}")
                if measured:
                    z, P, e, z_prior, P_prior, R, checks = self._predict_correct(self._z, self._P.ravel(), u, y)
                else:
                    z_prior, P_prior, total = self._predict(self._z, self._P.ravel(), u)
                    prior_ok = math.isfinite(total[0])
            if measured:
                nis, post_total = checks.tolist()
                post_ok = math.isfinite(nis + post_total)
                # a posterior that is not finite: was the prediction already? (rare: checked in full)
                prior_ok = post_ok or bool(np.isfinite(z_prior).all() and np.isfinite(P_prior).all())
            note = ""
            threshold = self.gate_threshold
            kept = not prior_ok
            if kept:
                z, P, e, R = self._z, self._P, self._nan_innovation, None
                z_prior, P_prior = z, P
                measured = False
                note = (f"prediction not finite (the state or its covariance overflowed under u_prev = {u_prev!r}): "
                        "the previous estimate is kept; reset the filter")
            elif not measured:
                z, P, e, R = z_prior, P_prior, self._nan_innovation, None
                note = "measurement skipped (non-finite entries in y)"
            elif not post_ok:
                z, P, R = z_prior, P_prior, None
                measured = False
                note = f"measurement skipped (correction not finite: normalised innovation squared {nis:.3g})"
            elif threshold is not None and nis > threshold:
                if self._rejections < self.gate_reacquire_after:
                    self._rejections += 1
                    z, P, R = z_prior, P_prior, None
                    measured = False
                    note = (f"measurement rejected by the innovation gate (normalised innovation squared {nis:.3g} > "
                            f"{threshold:.3g}, the chi-square quantile of {self.gate_probability} with {self.ny} "
                            f"degrees of freedom; {self._rejections} in a row)")
                else:  # the gate is open: the readings, not the model, are taken as right until one passes
                    note = (f"gate open (normalised innovation squared {nis:.3g} > {threshold:.3g} after "
                            f"{self._rejections} readings in a row rejected: the estimate, not the readings, is taken "
                            "as off)")
            else:
                self._rejections = 0
            if measured:
                base = "predicted and corrected" if predicted else "corrected (first measurement, no prediction)"
                message = f"{note}; {base}" if note else base
            elif kept:
                message = note
            else:
                message = f"{note}: " + ("prediction only" if predicted else "the initial estimate")
            self._z = z = z.copy()
            self._P = P = P.reshape(self.nz, self.nz).copy()
            z.setflags(write=False)  # the Estimate's x and d are views of the filter's own state
            P.setflags(write=False)
            self._t = t
            self.last_prior = (z_prior, P_prior.reshape(self.nz, self.nz))
            self.last_measurement_covariance = None if R is None else R.reshape(self.ny, self.ny)
            self.last_note = note
            nx = self.nx
            d = z[nx:] if self.nd else np.zeros(self.nu)
            return Estimate(x=z[:nx], d=d, P=P, t=t, updated=measured, message=message, innovation=e.copy(),
                            solve_time=time.perf_counter() - start)
