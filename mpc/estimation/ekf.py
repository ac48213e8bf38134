"""The extended Kalman filter of the controllers' prediction model with an input-disturbance random walk."""

from __future__ import annotations

import math
import threading
import time
from collections import deque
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
    delay_samples,
    gate_threshold,
    positive_std,
    reading_lag,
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

    Late readings (a sensor with a ``delay``, :attr:`delay_samples` of them): :meth:`update` with
    ``measured_at`` corrects the estimate of that sample, kept in a history of the last
    :attr:`delay_samples` estimates, covariances and inputs, and predicts it again to now; the
    checks above are made at the reading's own sample.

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
        #: How many samples late a reading may be: its sensor's ``delay`` in samples, rounded up (a reading
        #: of t arrives at t + delay and is fused at the first sample after); the history the filter keeps.
        self.delay_samples = delay_samples(self.measurement.delay, self.dt)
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
            #: (t, z, P, u_prev) of the last delay_samples updates: where a late reading is fused
            self._history: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray | None]] = deque(
                maxlen=self.delay_samples)
            self._last_reading = -math.inf  # the time of the last finite reading (they come in time order)
            self._rejections = 0  # readings in a row rejected by the gate (at gate_reacquire_after: open)
            # the last update's prior and measurement covariance (read by the MHE that owns this filter)
            self.last_prior: tuple[np.ndarray, np.ndarray] = (self._z.copy(), self._P.copy())
            self.last_measurement_covariance: np.ndarray | None = None
            #: Why the last reading was not used as given ("" when it was): read by the MHE.
            self.last_note = ""
            #: (t, z, P) of the samples the last update changed, oldest first: from a late reading's time
            #: to t when it was fused (the corrected sample, then the predictions), else t's alone.
            self.last_revised: tuple[tuple[float, np.ndarray, np.ndarray], ...] = ()
            #: How many samples before t the last update's reading was of (0: on time, or none).
            self.last_lag = 0

    @property
    def t(self) -> float | None:
        """Time of the last update (None before the first)."""
        return self._t

    def update(self, y: ArrayLike, u_prev: ArrayLike | None, t: float, *,
               measured_at: float | None = None) -> Estimate:
        """Predict one sample with ``u_prev`` (None on the first call: none), then fuse ``y`` at its own time.

        Parameters
        ----------
        y : array (ny,)
            The reading that arrived by t, of the instant ``measured_at``; any
            non-finite entry (NaN: a missed reading, or none arrived) skips the
            correction (prediction only, ``updated=False``), and so do the
            innovation gate and a correction that is not finite (class
            docstring). ``innovation`` is NaN for a non-finite reading and
            the rejected innovation for the others.
        u_prev : array (nu,) or None
            The input held over [t - dt, t). None only on the first call
            after construction or :meth:`reset` (x0 is then the prior at t);
            given on the first call, x0 is the estimate at t - dt.
        t : float
            Now, the time of the estimate: one sample after the previous update's, to TIME_TOLERANCE dt
            + TIME_ULPS ulp(t) (:mod:`mpc.estimation.checks`).
        measured_at : float, optional
            The instant ``y`` describes (default t: on time). A late reading (a sensor with a ``delay``)
            is of a sample at most :attr:`delay_samples` before t: it corrects the estimate of that
            sample, which is then predicted again to t with the inputs given since (a late reading
            gives the estimate a filter that had it on time would give). Readings must come in time
            order (each after the previous finite one).

        Raises
        ------
        ValueError
            On a wrong size of y or u_prev, a non-finite u_prev or t, u_prev None
            after the first update, t at the last update's time (a sample given
            twice: refused, the filter unchanged) or t not one sample after it;
            on a ``measured_at`` that is not finite, after t, not on a sample,
            older than the history (:attr:`delay_samples`, from the sensor's
            ``delay``) or than the filter's first update, or not after the
            previous reading's. The filter is unchanged by a refused update.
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
            u: np.ndarray | None = None
            if u_prev is None:
                if last is not None:
                    raise ValueError("u_prev is None after the first update: give the input held since the last "
                                     "update (or reset the filter)")
            else:
                u = np.asarray(u_prev, dtype=float)
                if u.shape != (self.nu,):
                    raise ValueError(f"u_prev must have {self.nu} entries; got shape {u.shape}")
                if not np.isfinite(u).all():
                    raise ValueError(f"u_prev must be finite; got {u}")
                if last is not None and abs(t - last - self.dt) > tolerance:
                    raise ValueError(f"t={t!r} is not one sample (dt = {self.dt}) after the last update's t={last!r}")
            lag = 0 if measured_at is None else reading_lag(
                measured_at, t, self.dt, tolerance, self.delay_samples, len(self._history),
                self._last_reading if measured else None)
            self.last_lag = lag
            if lag:
                assert u is not None  # a late reading needs a history: never on the first update
                return self._fuse_late(y, u, t, lag, measured, start)
            return self._fuse_on_time(y, u, t, measured, start)

    def _fuse_on_time(self, y: np.ndarray, u: np.ndarray | None, t: float, measured: bool, start: float) -> Estimate:
        """The update with a reading of t (or none): predict and correct in one Function."""
        predicted = u is not None
        R: np.ndarray | None
        if u is None:
            if measured:
                z, P, e, z_prior, P_prior, R, checks = self._correct(self._z, self._P.ravel(), y)
            else:
                z_prior, P_prior = self._z, self._P
                prior_ok = True
        elif measured:
            z, P, e, z_prior, P_prior, R, checks = self._predict_correct(self._z, self._P.ravel(), u, y)
        else:
            z_prior, P_prior, total = self._predict(self._z, self._P.ravel(), u)
            prior_ok = math.isfinite(total[0])
        nis = math.nan
        post_ok = False
        if measured:
            nis, post_total = checks.tolist()
            post_ok = math.isfinite(nis + post_total)
            # a posterior that is not finite: was the prediction already? (rare: checked in full)
            prior_ok = post_ok or bool(np.isfinite(z_prior).all() and np.isfinite(P_prior).all())
        used, note = self._judge(measured, prior_ok, post_ok, nis)
        kept = not prior_ok
        if kept:
            z, P, e, R = self._z, self._P, self._nan_innovation, None
            z_prior, P_prior = z, P
            note = self._overflow_note(u)
        elif not used:
            z, P, R = z_prior, P_prior, None
            if not measured:
                e = self._nan_innovation
        if used:
            message = "predicted and corrected" if predicted else "corrected (first measurement, no prediction)"
        elif kept:
            message = ""
        else:
            message = "prediction only" if predicted else "the initial estimate"
        z, P = self._store(z, P, t, u, measured and not kept)
        self.last_prior = (z_prior, P_prior.reshape(self.nz, self.nz))
        self.last_measurement_covariance = None if R is None else R.reshape(self.ny, self.ny)
        self.last_revised = ((t, z, P),)
        return self._estimate(z, P, t, used, note, message, e, start)

    def _fuse_late(self, y: np.ndarray, u: np.ndarray, t: float, lag: int, measured: bool, start: float) -> Estimate:
        """The update with a reading of ``lag`` samples ago: correct that sample's estimate, predict it to t."""
        past = list(self._history)[-lag:]  # the samples t - lag dt .. t - dt
        t_m, z_m, P_m, _ = past[0]
        inputs = [entry[3] for entry in past[1:]] + [u]  # held from t - lag dt on
        assert all(u_j is not None for u_j in inputs)  # only the first update has none, and it is past[0]
        e, R = self._nan_innovation, None
        nis, post_ok = math.nan, False
        if measured:
            z_m_post, P_m_post, e, _, _, R, checks = self._correct(z_m, P_m.ravel(), y)
            nis, post_total = checks.tolist()
            post_ok = math.isfinite(nis + post_total)
        used, note = self._judge(measured, True, post_ok, nis)
        if used:  # the chain from the corrected sample, with the inputs sent since
            z, P = z_m_post.copy(), P_m_post.copy()
            revised = [(t_m, z, P)]
            for entry_t, u_j in zip([*(entry[0] for entry in past[1:]), t], inputs):  # copies: buffers reused
                z, P, total = (v.copy() for v in self._predict(z, P, u_j))  # type: ignore[arg-type]
                revised.append((entry_t, z, P))
        else:
            z, P, total = self._predict(self._z, self._P.ravel(), u)
            revised = [(t, z, P)]
        kept = not math.isfinite(total[0])
        if kept:
            z, P, e, R, used = self._z, self._P, self._nan_innovation, None, False
            note = self._overflow_note(u)
            revised = []
        for i, (t_j, z_j, P_j) in enumerate(revised[:-1]):  # the history's samples, now with the reading
            index = len(self._history) - lag + i
            z_j, P_j = _frozen(z_j, P_j.reshape(self.nz, self.nz))
            self._history[index] = (t_j, z_j, P_j, self._history[index][3])
            revised[i] = (t_j, z_j, P_j)
        z, P = self._store(z, P, t, u, measured and not kept, t_m)
        if revised:
            revised[-1] = (t, z, P)
        if used:
            message = (f"late reading ({lag} sample(s), {t - t_m:.4g} s old) corrected at its own time and "
                       f"predicted {lag} sample(s) to t")
        else:
            message = "" if kept else "prediction only"
        self.last_prior = (z, P)
        self.last_measurement_covariance = None if R is None else R.reshape(self.ny, self.ny)
        self.last_revised = tuple(revised) if revised else ((t, z, P),)
        return self._estimate(z, P, t, used, note, message, e, start)

    def _judge(self, measured: bool, prior_ok: bool, post_ok: bool, nis: float) -> tuple[bool, str]:
        """(use the correction, why not as given: a note) after the checks of the class docstring."""
        threshold = self.gate_threshold
        if not prior_ok:
            return False, ""
        if not measured:
            return False, "measurement skipped (non-finite entries in y)"
        if not post_ok:
            return False, f"measurement skipped (correction not finite: normalised innovation squared {nis:.3g})"
        if threshold is not None and nis > threshold:
            if self._rejections < self.gate_reacquire_after:
                self._rejections += 1
                return False, (f"measurement rejected by the innovation gate (normalised innovation squared "
                               f"{nis:.3g} > {threshold:.3g}, the chi-square quantile of {self.gate_probability} "
                               f"with {self.ny} degrees of freedom; {self._rejections} in a row)")
            # the gate is open: the readings, not the model, are taken as right until one passes
            return True, (f"gate open (normalised innovation squared {nis:.3g} > {threshold:.3g} after "
                          f"{self._rejections} readings in a row rejected: the estimate, not the readings, is taken "
                          "as off)")
        self._rejections = 0
        return True, ""

    @staticmethod
    def _overflow_note(u: np.ndarray | None) -> str:
        return (f"prediction not finite (the state or its covariance overflowed under u_prev = {u!r}): "
                "the previous estimate is kept; reset the filter")

    def _store(self, z: np.ndarray, P: np.ndarray, t: float, u: np.ndarray | None, reading: bool,
               reading_t: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Keep (z, P) as the estimate at t (read-only copies) and in the history; returns them."""
        self._z, self._P = z, P = _frozen(z, P.reshape(self.nz, self.nz))
        self._t = t
        if reading:
            self._last_reading = t if reading_t is None else reading_t
        if self.delay_samples:
            self._history.append((t, z, P, None if u is None else u.copy()))
        return z, P

    def _estimate(self, z: np.ndarray, P: np.ndarray, t: float, used: bool, note: str, message: str,
                  e: np.ndarray, start: float) -> Estimate:
        self.last_note = note
        if not message:
            text = note
        elif used:
            text = f"{note}; {message}" if note else message
        else:
            text = f"{note}: {message}"
        nx = self.nx
        d = z[nx:] if self.nd else np.zeros(self.nu)
        return Estimate(x=z[:nx], d=d, P=P, t=t, updated=used, message=text, innovation=e.copy(),
                        solve_time=time.perf_counter() - start)


def _frozen(z: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Read-only copies (the Estimate's x and d are views of the filter's own state)."""
    z, P = z.copy(), P.copy()
    z.setflags(write=False)
    P.setflags(write=False)
    return z, P
