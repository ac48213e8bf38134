"""The moving-horizon estimator: Gauss-Newton least squares over a window of the last samples."""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from models.angles import wrap_rows
from models.robot import Robot, torque_limits
from models.sensors import Measurement, Sensor

from ..backends.daqp import DAQP_SOLVED
from ..casadi_tools import Buffered
from ..contract import Estimate
from .checks import inverse_cholesky
from .ekf import DEFAULT_GATE_PROBABILITY, DEFAULT_GATE_REACQUIRE_AFTER, ExtendedKalmanFilter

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
    sample arrives, so the cost stays least squares); a measurement the EKF
    alongside skipped (non-finite, rejected by its innovation gate, or whose
    correction is not finite: see :class:`ExtendedKalmanFilter`) has no
    residual, and the message starts with the reason.

    Each update runs ``gauss_newton_iterations`` Gauss-Newton steps from the
    shifted previous window (the new sample's node starts at the EKF's
    estimate). J'J is the exact Gauss-Newton Hessian of the cost; the normal
    equations are solved by CasADi's sparse LDL inside one Function. When the
    step takes a disturbance outside its bound, the bounded QP of the same
    step is solved by DAQP instead (never a clip). ``Estimate.P`` is the last
    node's block of the inverse Gauss-Newton Hessian (bounds ignored).

    A late reading (a sensor with a ``delay``; :meth:`update` with ``measured_at``) takes its place
    at its own sample of the window; the EKF alongside fuses it there too, its revised estimates and
    covariances replace those of the samples after it, and the arrival cost of the sample after it
    becomes the window's estimate there, propagated (so it carries the reading once the window has
    moved past it).

    Until M samples exist (skipped measurements count), and whenever a step is
    not finite or the QP fails, the estimate is the EKF's (the message says
    so); after a failure the next window starts from the EKF's estimates.

    Thread safety and samples given twice: as :class:`ExtendedKalmanFilter`
    (one lock around :meth:`update` and :meth:`reset`; an update at the last
    update's time is refused with a ValueError, the window unchanged).

    Parameters
    ----------
    model, sensor, dt, x0, P0, d0, process_std, process_covariance, disturbance, disturbance_std,
    measurement_covariance, integrator, integrator_steps, gate_probability, gate_reacquire_after
        As :class:`ExtendedKalmanFilter` (the EKF alongside gets the same; its gate decides which
        readings enter the window's cost).
    horizon : int
        M, the number of samples in the window (>= 2; more than the sensor's delay in samples).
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
                 gauss_newton_iterations: int = 1, integrator: str = "rk4", integrator_steps: int = 1,
                 gate_probability: float | None = DEFAULT_GATE_PROBABILITY,
                 gate_reacquire_after: int = DEFAULT_GATE_REACQUIRE_AFTER) -> None:
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 2:
            raise ValueError(f"horizon must be an integer >= 2 (samples in the window); got {horizon!r}")
        if isinstance(gauss_newton_iterations, bool) or not isinstance(gauss_newton_iterations, (int, np.integer)) \
                or gauss_newton_iterations < 1:
            raise ValueError(f"gauss_newton_iterations must be a positive integer; got {gauss_newton_iterations!r}")
        self.ekf = ExtendedKalmanFilter(
            model, sensor, dt, x0=x0, P0=P0, d0=d0, process_std=process_std,
            process_covariance=process_covariance, disturbance=disturbance, disturbance_std=disturbance_std,
            measurement_covariance=measurement_covariance, integrator=integrator, integrator_steps=integrator_steps,
            gate_probability=gate_probability, gate_reacquire_after=gate_reacquire_after)
        ekf = self.ekf
        self.model, self.measurement, self.dt = ekf.model, ekf.measurement, ekf.dt
        self.nx, self.nu, self.nd, self.nz, self.ny = ekf.nx, ekf.nu, ekf.nd, ekf.nz, ekf.ny
        self.horizon = M = int(horizon)
        if ekf.delay_samples > M - 1:
            raise ValueError(f"the sensor's delay ({self.measurement.delay!r} s, {ekf.delay_samples} samples of dt = "
                             f"{self.dt}) must fit in the window: at most horizon - 1 = {M - 1} samples (a late "
                             "reading takes its place at its own sample)")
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
        self._lock = threading.Lock()
        self.reset(x0, P0, d0)

    def _build_window(self, ekf: ExtendedKalmanFilter) -> ca.Function:
        """(Z, Y, W, U, z_bar, S0) -> (dZ, P_last, cost, H, g): one Gauss-Newton step of the window's least squares."""
        M, nx, nd, nz, ny, nu = self.horizon, self.nx, self.nd, self.nz, self.ny, self.nu
        Zv = ca.SX.sym("Z", nz * M)
        Yv, Wv, Uv = ca.SX.sym("Y", ny * M), ca.SX.sym("W", ny * ny * M), ca.SX.sym("U", nu * (M - 1))
        z_bar, S0v = ca.SX.sym("z_bar", nz), ca.SX.sym("S0", nz * nz)
        Z, Y, W, U = ca.reshape(Zv, nz, M), ca.reshape(Yv, ny, M), ca.reshape(Wv, ny * ny, M), ca.reshape(Uv, nu, M - 1)
        Sx = ca.DM(inverse_cholesky("process_covariance", ekf.noise.process_covariance))
        residuals = [ca.reshape(S0v, nz, nz) @ (Z[:, 0] - z_bar)]
        if nd:
            Sd = ca.DM(inverse_cholesky("disturbance covariance", ekf.noise.disturbance_covariance))
        for i in range(M):
            x = Z[:nx, i]
            e = wrap_rows(Y[:, i] - self.measurement.h(x), self.measurement.angle_rows)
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

    @property
    def t(self) -> float | None:
        """Time of the last update (None before the first): the EKF run alongside keeps the clock."""
        return self.ekf.t

    def reset(self, x0: ArrayLike, P0: ArrayLike | None = None, d0: ArrayLike | None = None) -> None:
        """Start again from ``x0`` (``d0``) with covariance ``P0`` (default the initial one); the window empties."""
        with self._lock:
            self._reset(x0, P0, d0)

    def _reset(self, x0: ArrayLike, P0: ArrayLike | None, d0: ArrayLike | None) -> None:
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

    def update(self, y: ArrayLike, u_prev: ArrayLike | None, t: float, *,
               measured_at: float | None = None) -> Estimate:
        """One sample: the EKF alongside, then the window's Gauss-Newton step(s) (see the class docstring).

        Parameters and exceptions as :meth:`ExtendedKalmanFilter.update`; ``innovation`` is the EKF's. A
        late reading (``measured_at`` before t) takes its place in the window at its own sample.
        """
        with self._lock:
            return self._update(y, u_prev, t, measured_at)

    def _update(self, y: ArrayLike, u_prev: ArrayLike | None, t: float, measured_at: float | None) -> Estimate:
        start = time.perf_counter()
        first = self.ekf.t is None
        ekf = self.ekf.update(y, u_prev, t, measured_at=measured_at)  # validates y, u_prev, t and measured_at
        lag = self.ekf.last_lag
        node = self.horizon - 1 - lag  # the reading's place in the window
        z_prior, P_prior = self.ekf.last_prior
        y = np.asarray(y, dtype=float)
        for arr in (self._Z, self._Y, self._W, self._z_bar, self._P_bar, self._ekf_z):
            arr[:-1] = arr[1:]
        if not first:
            self._U[:-1] = self._U[1:]
            self._U[-1] = u_prev
        if self._returned is None or u_prev is None:  # the first sample: the EKF's prior (x0, or x0 predicted)
            self._z_bar[-1] = z_prior
        else:
            self._z_bar[-1] = self._propagate(self._returned, u_prev)[0]
            if not math.isfinite(self._z_bar[-1].sum()):  # an overflowing prediction: the EKF's prior instead
                self._z_bar[-1] = z_prior
        self._P_bar[-1] = P_prior
        z_ekf = np.concatenate([ekf.x, ekf.d[:self.nd]])
        self._ekf_z[-1] = z_ekf
        self._Z[-1] = z_ekf
        self._Y[-1] = 0.0
        self._W[-1] = 0.0
        if ekf.updated:
            R = self.ekf.last_measurement_covariance
            assert R is not None
            self._Y[node] = y
            self._W[node] = inverse_cholesky("the measurement covariance", R).ravel(order="F")
        if lag and ekf.updated:  # the EKF's samples from the reading's on, revised with it
            for j, (_, z_j, P_j) in enumerate(self.ekf.last_revised):
                self._ekf_z[node + j] = z_j
                if j:
                    self._P_bar[node + j] = P_j
        estimate = self._solve(ekf, z_ekf, start)
        if lag:  # the arrival cost of the sample after the reading's: the estimate there, given the readings to it
            at_reading = self._ekf_z[node] if self._fresh else self._Z[node]
            z_bar = self._propagate(at_reading, self._U[node])[0]
            if math.isfinite(z_bar.sum()):
                self._z_bar[node + 1] = z_bar
        return estimate

    def _solve(self, ekf: Estimate, z_ekf: np.ndarray, start: float) -> Estimate:
        """The window's estimate (or the EKF's while it fills, or after a failure)."""
        nx, nz, M = self.nx, self.nz, self.horizon
        self._count += 1
        if self._count < M:
            return self._fallback(ekf, z_ekf, start, f"EKF estimate while the MHE window fills "
                                  f"({self._count} of {M} samples)")
        if self._fresh:
            self._Z[:] = self._ekf_z
        S0 = inverse_cholesky("the EKF's prior covariance", self._P_bar[0]).ravel(order="F")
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
        return Estimate(x=z[:nx], d=d, P=P, t=ekf.t, updated=ekf.updated, message=self._note() + message,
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
        return Estimate(x=ekf.x, d=ekf.d, P=ekf.P, t=ekf.t, updated=ekf.updated, message=self._note() + message,
                        innovation=ekf.innovation, solve_time=time.perf_counter() - start)

    def _note(self) -> str:
        """What the EKF alongside did with the reading when it was not used as given ("" when it was)."""
        note = self.ekf.last_note
        return f"{note}; " if note else ""
