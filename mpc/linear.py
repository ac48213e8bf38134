"""Linearised (LTV) tracking MPC solved with OSQP.

The NMPC's prediction model ``x_{k+1} = F(x_k, u_k)`` (:class:`mpc.problem.TrackingProblem`)
is expanded to first order along the reference and its feedforward
(x_ref,k, u_ff,k), k = 0..N-1 (DESIGN.md sec. 3):

    e_{k+1} = A_k e_k + B_k du_k + c_k,
    A_k, B_k = dF/dx, dF/du at (x_ref,k, u_ff,k)  (``problem.jacobians``),
    c_k = F(x_ref,k, u_ff,k) - x_ref,k+1          (the defect),

with e = x - x_ref and u = u_ff + du, so the prediction is the first-order
expansion of exactly the NMPC's discrete map. Cost and constraints are the
NMPC's: sum_k |e_k|_Q^2 + |du_k|_R^2 + |e_N|_P^2 with P the Riccati terminal
weight rotated to the horizon end's reference heading, |u_k| <= torque_limit,
optional wheel-speed bounds on x_1..x_N and soft state bounds on x_0..x_{N-1}
with slacks costing soft_penalty (slack^2 + slack).

The QP (sparse, states and inputs as decision variables, stage-wise) is built
once; a step only updates numbers (``l``, ``u`` and the values of A and of
the terminal block of P) with the sparsity fixed, and warm starts OSQP from
the previous solution shifted by one sample. Scaled variables, so that
OSQP's absolute tolerances mean something at torques of 1e-3 N m:

    e_k = D z_k (D: :func:`state_scale`),   du_k = u_scale ds_k,   slack = D_ii sigma.

Everything a step needs from the model and the reference comes from one
CasADi Function call evaluated through ``Function.buffer()``: on a cold step
the data of all N stages (a Function of t mapped over the horizon); on a step
at t_prev + dt only the new last stage, since stage k at t is stage k + 1 at
t - dt (the window of stage data is shifted in place).
"""

from __future__ import annotations

import math
import time
from typing import Any, Mapping

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sparse

from models.diffdrive import DiffDrive
from models.reference import Reference

from .base import NU, NX, MPCConfig, SolverFailure, Status, StepResult, check_state
from .nonlinear import FAILURE_POLICIES, _Buffered
from .problem import TrackingProblem, wrap_angle

# Typed options: name -> (type, default, help).
OSQP_OPTIONS: dict[str, tuple[type, Any, str]] = {
    "eps_abs": (float, 1e-4, "OSQP's absolute tolerance (in the scaled variables)"),
    "eps_rel": (float, 1e-4, "OSQP's relative tolerance"),
    "max_iter": (int, 4000, "ADMM iteration cap (>= 1)"),
    "check_termination": (int, 5, "check the termination criteria every this many iterations (0: never)"),
    "polish": (bool, False, "polish the ADMM solution (an extra active-set solve)"),
    "warm_start": (bool, True, "warm start from the shifted previous solution"),
}

# OSQP statuses by name (osqp.SolverStatus members are OSQP_<NAME>).
_SOLVED = {"OSQP_SOLVED"}
_INEXACT = {"OSQP_SOLVED_INACCURATE", "OSQP_MAX_ITER_REACHED"}
_INFEASIBLE = {"OSQP_PRIMAL_INFEASIBLE", "OSQP_PRIMAL_INFEASIBLE_INACCURATE",
               "OSQP_DUAL_INFEASIBLE", "OSQP_DUAL_INFEASIBLE_INACCURATE"}


def validate_options(options: Mapping[str, Any] | None) -> dict[str, Any]:
    """Options of :class:`LinearMPC` with defaults filled in; unknown keys or wrong types raise ValueError."""
    options = dict(options or {})
    unknown = sorted(set(options) - set(OSQP_OPTIONS))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for LinearMPC; allowed: {sorted(OSQP_OPTIONS)}")
    out = {}
    for key, (typ, default, _) in OSQP_OPTIONS.items():
        value = options.get(key, default)
        if typ is float and isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            value = float(value)
        if typ is int:
            low = 1 if key == "max_iter" else 0
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"option {key!r} of LinearMPC must be an int >= {low}; got {value!r}")
            value = int(value)
        elif not isinstance(value, typ):
            raise ValueError(f"option {key!r} of LinearMPC must be {typ.__name__}; got {value!r}")
        if typ is float and not (math.isfinite(value) and value > 0):
            raise ValueError(f"option {key!r} of LinearMPC must be a positive finite number; got {value!r}")
        out[key] = value
    return out


def state_scale(problem: TrackingProblem) -> np.ndarray:
    """Units D of the state error in the QP (e = D z).

    One unit of z_i is the change of state i over one sample caused by one
    unit of scaled input (u_scale on both wheels, sum and difference), at the
    reference's first point: the prediction's own resolution, so that
    OSQP's absolute tolerance on the dynamics rows is as fine on the states as
    it is on the torques. Positions use the norm over (x, y), so the scale
    does not depend on the heading.
    """
    X0, U0 = (np.asarray(a) for a in problem.horizon_reference(0.0))
    _, B = (np.asarray(m) for m in problem.jacobians(X0[:, 0], U0[:, 0]))
    reach = np.abs(B).max(axis=1) * problem.u_scale
    reach[:2] = np.hypot(*np.abs(B[:2])).max() * problem.u_scale
    floor = 1e-6 * max(float(reach.max()), 1e-12)
    return np.maximum(reach, floor)


class LinearMPC:
    """Linearised tracking MPC (LTV along the reference, OSQP).

    Parameters
    ----------
    model : DiffDrive
        Controller model, e.g. ``diff_drive(DiffDriveParams())``.
    reference : Reference
        Axle-midpoint path, e.g. ``figure_eight()``.
    config : MPCConfig, optional
        Horizon, weights and constraints, shared with the NMPC.
    options : mapping, optional
        Solver options, see :data:`OSQP_OPTIONS`; unknown keys raise.
    on_failure : {"fallback", "raise"}
        On a failed solve: return the next input of the shifted previous plan
        (else the feedforward, clipped to the torque bounds) with status
        FAILED_FALLBACK / INFEASIBLE_FALLBACK, or raise :class:`SolverFailure`.
    """

    name = "lmpc"

    def __init__(
        self,
        model: DiffDrive,
        reference: Reference,
        config: MPCConfig | None = None,
        options: Mapping[str, Any] | None = None,
        on_failure: str = "fallback",
    ) -> None:
        config = MPCConfig() if config is None else config
        self.options = validate_options(options)
        if on_failure not in FAILURE_POLICIES:
            raise ValueError(f"on_failure={on_failure!r}: expected one of {FAILURE_POLICIES}")
        self.problem = TrackingProblem(model, reference, config)
        self.config, self.on_failure = config, on_failure
        self.scale = state_scale(self.problem)
        self._build_layout()
        self._build_data_functions()
        self._build_qp()
        self.reset()

    # ------------------------------------------------------------------ building
    def _build_layout(self) -> None:
        """Stage-wise variables [z_k, ds_k, sigma_k], k < N, then z_N; rows [x_0 = x_meas; stage blocks]."""
        c, pr = self.config, self.problem
        lo = np.full(NX, -np.inf) if c.state_lower is None else np.asarray(c.state_lower, float)
        hi = np.full(NX, np.inf) if c.state_upper is None else np.asarray(c.state_upper, float)
        self._soft_lo, self._soft_hi = lo, hi
        self._soft_idx = [i for i in range(NX) if np.isfinite(lo[i]) or np.isfinite(hi[i])]
        self._soft_rows = [(i, j, side) for j, i in enumerate(self._soft_idx)
                           for side, b in ((-1, lo[i]), (1, hi[i])) if np.isfinite(b)]
        N, ns = c.horizon, len(self._soft_idx)
        self._ns = ns
        self._sv = NX + NU + ns                        # variables per stage
        self._nw = N * self._sv + NX
        self._has_torque = math.isfinite(c.torque_limit)
        self._has_wheel = math.isfinite(c.wheel_speed_limit)
        # rows per stage: dynamics, torque bounds, wheel speeds of x_{k+1}, soft bounds, slack >= 0
        self._rps = NX + NU * self._has_torque + NU * self._has_wheel + len(self._soft_rows) + ns
        self._nrows = NX + N * self._rps
        k = np.arange(N)[:, None]
        self._xi = np.vstack([k * self._sv + np.arange(NX), N * self._sv + np.arange(NX)])  # (N+1, NX)
        self._si = k * self._sv + NX + np.arange(NU)                                        # (N, NU)
        self._ei = k * self._sv + NX + NU + np.arange(ns)                                   # (N, ns)
        self._ds_rows = (NX + k * self._rps + NX + np.arange(NU)) if self._has_torque else None

    def _build_data_functions(self) -> None:
        """Stage data as CasADi Functions: ``window(t)`` (all N stages) and ``tail(t)`` (the last one)."""
        pr, c, N, dt = self.problem, self.config, self.config.horizon, self.config.dt
        D = self.scale
        tau = ca.SX.sym("tau")
        X, U = pr.horizon_reference(tau)              # the shared reference; only columns 0, 1 are used
        xr, xr_next, uff = X[:, 0], X[:, 1], U[:, 0]
        A, B = pr.jacobians(xr, uff)                  # the NMPC's Jacobians of F
        defect = pr.F(xr, uff) - xr_next              # c_k
        A_sp, B_sp = pr.jacobians.sparsity_out(0), pr.jacobians.sparsity_out(1)
        if A.sparsity() != A_sp or B.sparsity() != B_sp:  # pragma: no cover - CasADi invariant
            raise RuntimeError("unexpected sparsity of the Jacobians")
        # Scaled dynamics z_{k+1} - A^ z_k - B^ ds_k = c^ with A^ = D^-1 A D, B^ = D^-1 B u_scale, c^ = D^-1 c.
        A_hat = A * ca.DM(D[None, :] / D[:, None])
        B_hat = B * ca.DM(np.outer(1.0 / D, np.full(NU, pr.u_scale)))
        lo, hi = [defect / D], [defect / D]
        if self._has_torque:
            lo.append(-pr.s_bound - uff / pr.u_scale)
            hi.append(pr.s_bound - uff / pr.u_scale)
        if self._has_wheel:
            w_ref = ca.mtimes(ca.DM(pr.wheel_matrix), xr_next)
            lo.append(-c.wheel_speed_limit - w_ref)
            hi.append(c.wheel_speed_limit - w_ref)
        for i, _, side in self._soft_rows:
            bound = (self._soft_lo if side < 0 else self._soft_hi)[i]
            b = (bound - xr[i]) / D[i]
            lo.append(b if side < 0 else -np.inf)
            hi.append(np.inf if side < 0 else b)
        lo.append(ca.DM.zeros(self._ns))
        hi.append(ca.DM.inf(self._ns))
        dh = wrap_angle(xr_next[2] - xr[2])
        parts = [ca.vertcat(*lo), ca.vertcat(*hi), -A_hat.nz[:], -B_hat.nz[:], xr, uff, dh]
        sizes = np.cumsum([0] + [p.shape[0] for p in parts])
        self._lo_sl, self._hi_sl, self._a_sl, self._b_sl, self._xr_sl, self._uff_sl, self._dh_sl = (
            slice(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        stage = ca.Function("lmpc_stage", [tau], [ca.vertcat(*parts)])
        self._A_sp, self._B_sp = A_sp, B_sp
        self._a_rc = tuple(np.asarray(v) for v in A_sp.get_triplet())
        self._b_rc = tuple(np.asarray(v) for v in B_sp.get_triplet())
        self._tail_mode = True

        # Terminal data at t + N dt: reference state and the scaled terminal block 2 D P D (upper triangle).
        xN = pr.horizon_reference(tau)[0][:, 0]
        PN = pr.terminal_weight(xN[2])
        PN_hat = 2 * PN * ca.DM(np.outer(D, D))
        iu, ju = np.triu_indices(NX)
        order = np.lexsort((iu, ju))                  # CSC order of a dense upper triangle
        self._triu = (iu[order], ju[order])
        p_vals = ca.vertcat(*[PN_hat[int(i), int(j)] for i, j in zip(*self._triu)])
        terminal = ca.Function("lmpc_terminal", [tau], [ca.vertcat(xN, p_vals)])

        t = ca.SX.sym("t")
        taus = t + dt * ca.DM(np.arange(N)).T
        window = ca.Function("lmpc_window", [t], [stage.map(N)(taus), terminal(t + N * dt)])
        tail = ca.Function("lmpc_tail", [t], [stage(t + (N - 1) * dt), terminal(t + N * dt)])
        self._window, self._tail = _Buffered(window), _Buffered(tail)
        self._nstage = stage.nnz_out(0)

    def _build_qp(self) -> None:
        """Sparsity, constant values and update index maps of the QP; OSQP set up once."""
        pr, c, N = self.problem, self.config, self.config.horizon
        D, sv, rps = self.scale, self._sv, self._rps
        rows, cols, vals, src = [], [], [], []   # src: -1 constant, else flat index into stage data (k, entry)

        def put(r, cc, v, s=-1):
            rows.append(r)
            cols.append(cc)
            vals.append(v)
            src.append(s)

        for i in range(NX):
            put(i, i, 1.0)                            # z_0 = z_measured
        a_r, a_c = (np.asarray(v) for v in self._A_sp.get_triplet())
        b_r, b_c = (np.asarray(v) for v in self._B_sp.get_triplet())
        W = pr.wheel_matrix * D[None, :]
        for k in range(N):
            r0, zk, zk1, dsk, ek = NX + k * rps, k * sv, (k + 1) * sv, k * sv + NX, k * sv + NX + NU
            base = k * self._nstage
            for i in range(NX):
                put(r0 + i, zk1 + i, 1.0)
            for j, (r, cc) in enumerate(zip(a_r, a_c)):
                put(r0 + r, zk + cc, 0.0, base + self._a_sl.start + j)
            for j, (r, cc) in enumerate(zip(b_r, b_c)):
                put(r0 + r, dsk + cc, 0.0, base + self._b_sl.start + j)
            r = r0 + NX
            if self._has_torque:
                for i in range(NU):
                    put(r + i, dsk + i, 1.0)
                r += NU
            if self._has_wheel:
                for i in range(NU):
                    for j in range(NX):
                        if W[i, j] != 0:
                            put(r + i, zk1 + j, W[i, j])
                r += NU
            for i, j, side in self._soft_rows:        # z_i + sigma >= lo^, z_i - sigma <= hi^
                put(r, zk + i, 1.0)
                put(r, ek + j, -float(side))
                r += 1
            for j in range(self._ns):
                put(r + j, ek + j, 1.0)
        n = len(rows)
        marker = sparse.coo_matrix((np.arange(1, n + 1, dtype=float), (rows, cols)),
                                   shape=(self._nrows, self._nw)).tocsc()
        perm = marker.data.astype(np.int64) - 1       # CSC slot -> triplet
        if perm.size != n:  # pragma: no cover - duplicates would be summed
            raise RuntimeError("duplicate entries in the QP constraint matrix")
        src = np.asarray(src)[perm]
        self._Ax = np.asarray(vals, float)[perm]
        dyn = np.flatnonzero(src >= 0)
        self._ax_pos, self._ax_src = dyn, src[dyn]
        A_csc = sparse.csc_matrix((self._Ax.copy(), marker.indices, marker.indptr), shape=marker.shape)

        # Cost: 1/2 w'Pw + q'w (P upper triangle); the terminal block is updated with the heading.
        prow, pcol, pval, pdyn = [], [], [], []
        Qh = 2 * np.asarray(pr.Q) * np.outer(D, D)
        Rh = 2 * np.asarray(pr.R) * pr.u_scale ** 2
        q = np.zeros(self._nw)
        for k in range(N):
            zk, dsk, ek = k * sv, k * sv + NX, k * sv + NX + NU
            for i, j in zip(*np.triu_indices(NX)):
                if Qh[i, j] != 0:
                    prow.append(zk + i), pcol.append(zk + j), pval.append(Qh[i, j]), pdyn.append(-1)
            for i, j in zip(*np.triu_indices(NU)):
                if Rh[i, j] != 0:
                    prow.append(dsk + i), pcol.append(dsk + j), pval.append(Rh[i, j]), pdyn.append(-1)
            for j, i in enumerate(self._soft_idx):  # soft_penalty (e^2 + e), e = D_ii sigma
                prow.append(ek + j), pcol.append(ek + j), pval.append(2 * c.soft_penalty * D[i] ** 2)
                pdyn.append(-1)
                q[ek + j] = c.soft_penalty * D[i]
        zN = N * sv
        for m, (i, j) in enumerate(zip(*self._triu)):
            prow.append(zN + i), pcol.append(zN + j), pval.append(0.0), pdyn.append(m)
        n = len(prow)
        pmark = sparse.coo_matrix((np.arange(1, n + 1, dtype=float), (prow, pcol)),
                                  shape=(self._nw, self._nw)).tocsc()
        pperm = pmark.data.astype(np.int64) - 1
        pdyn = np.asarray(pdyn)[pperm]
        self._Px = np.asarray(pval, float)[pperm]
        pslot = np.flatnonzero(pdyn >= 0)
        self._px_pos, self._px_src = pslot, pdyn[pslot]
        self._Px[self._px_pos] = self._tail(0.0)[1][NX:][self._px_src]
        P_csc = sparse.csc_matrix((self._Px.copy(), pmark.indices, pmark.indptr), shape=pmark.shape)
        self._q = q
        self._fixed_P = c.Q_terminal is not None

        self._l, self._u = np.zeros(self._nrows), np.zeros(self._nrows)
        self._l_stage = self._l[NX:].reshape(N, rps)
        self._u_stage = self._u[NX:].reshape(N, rps)
        o = self.options
        self._osqp = osqp.OSQP()
        self._osqp.setup(P_csc, q, A_csc, self._l, self._u, verbose=False, eps_abs=o["eps_abs"],
                         eps_rel=o["eps_rel"], max_iter=o["max_iter"], check_termination=o["check_termination"],
                         polishing=o["polish"], warm_starting=o["warm_start"], adaptive_rho=True)
        self._status_names = {int(s): s.name for s in osqp.SolverStatus}

    # ------------------------------------------------------------------ public helpers
    def linearisation(self, t: float) -> "control.StateSpace":  # noqa: F821
        """Error dynamics e_{k+1} = A e_k + B du_k at time ``t`` as a discrete ``control.StateSpace``.

        A, B are the Jacobians of the shared discrete map at the reference state
        and the held feedforward of [t, t + dt) (torques in N m, unscaled);
        C = I, D = 0, dt = config.dt.
        """
        import control

        _, t = check_state(np.zeros(NX), t)
        X, U = (np.asarray(a) for a in self.problem.horizon_reference(t))
        A, B = (np.asarray(m) for m in self.problem.jacobians(X[:, 0], U[:, 0]))
        return control.ss(A, B, np.eye(NX), np.zeros((NX, NU)), self.config.dt,
                          states=["x", "y", "phi", "v", "omega"], inputs=["tau_r", "tau_l"])

    # ------------------------------------------------------------------ stepping
    def reset(self) -> None:
        """Forget the warm start (next step starts from reference and feedforward) and the failure count."""
        self._w_prev: np.ndarray | None = None
        self._y_prev: np.ndarray | None = None
        self._t_plan: float | None = None
        self._t_data: float | None = None
        self._stage = np.zeros((self.config.horizon, self._nstage))
        self._terminal = np.zeros(NX + len(self._triu[0]))
        self.failures = 0

    def _follows(self, t_prev: float | None, t: float) -> bool:
        """True when ``t`` is one sample after ``t_prev``."""
        return t_prev is not None and abs((t - t_prev) - self.config.dt) < 1e-9

    def _update_data(self, t: float) -> None:
        """Stage data of the horizon at t: shift in the new last stage when t follows the last call."""
        if self._follows(self._t_data, t):
            new_stage, self._terminal = self._tail(t)
            self._stage[:-1] = self._stage[1:]
            self._stage[-1] = new_stage
        else:
            stages, self._terminal = self._window(t)
            self._stage[...] = stages.reshape(self.config.horizon, self._nstage)
        self._t_data = t

    def _reference_window(self) -> tuple[np.ndarray, np.ndarray]:
        """X_ref (N+1, NX) with the heading unwrapped along the horizon, and U_ff (N, NU)."""
        X = np.empty((self.config.horizon + 1, NX))
        X[:-1] = self._stage[:, self._xr_sl]
        X[-1] = self._terminal[:NX]
        X[1:, 2] = X[0, 2] + np.cumsum(self._stage[:, self._dh_sl.start])
        return X, self._stage[:, self._uff_sl]

    def step(self, x: np.ndarray, t: float) -> StepResult:
        """Torques to hold over [t, t + dt) for the measured state ``x``.

        ``x`` may carry its heading in any 2 pi branch; it is aligned with the
        horizon's first reference heading and the plan is reported back in
        the branch of ``x``.
        """
        t_start = time.perf_counter()
        x, t = check_state(x, t)
        self._update_data(t)
        X_ref, U_ff = self._reference_window()
        x_al, shift = self.problem.align_heading(x, float(X_ref[0, 2]))
        z0 = (x_al - X_ref[0]) / self.scale

        st = self._stage
        self._l_stage[...] = st[:, self._lo_sl]
        self._u_stage[...] = st[:, self._hi_sl]
        self._l[:NX] = self._u[:NX] = z0
        self._Ax[self._ax_pos] = st.ravel()[self._ax_src]
        if self._fixed_P:
            self._osqp.update(l=self._l, u=self._u, Ax=self._Ax)
        else:
            self._Px[self._px_pos] = self._terminal[NX:][self._px_src]
            self._osqp.update(l=self._l, u=self._u, Ax=self._Ax, Px=self._Px)

        warm = self._follows(self._t_plan, t)
        w0, y0 = self._initial_guess(z0, warm)
        if self.options["warm_start"]:
            self._osqp.warm_start(x=w0, y=y0)
        res = self._osqp.solve(raise_error=False)
        w = res.x
        status = self._classify(res.info.status_val, w)
        message = self._status_names.get(int(res.info.status_val), str(res.info.status))
        if status.ok:
            self._w_prev, self._y_prev, self._t_plan = w.copy(), res.y.copy(), t
            plan, cost = w, float(res.info.obj_val)
        else:
            self.failures += 1
            if self.on_failure == "raise":
                raise SolverFailure(f"{self.name} failed at t={t:.4f} s: {message}")
            self._t_plan = None
            plan, cost = w0, math.nan
        x_pred = X_ref + plan[self._xi] * self.scale
        x_pred[:, 2] -= shift
        u_pred = U_ff + plan[self._si] * self.problem.u_scale
        return StepResult(u=u_pred[0].copy(), status=status, solve_time=time.perf_counter() - t_start,
                          iterations=int(res.info.iter), x_pred=x_pred, u_pred=u_pred, cost=cost, t=t,
                          message=message, failures=self.failures)

    def _initial_guess(self, z0: np.ndarray, warm: bool) -> tuple[np.ndarray, np.ndarray]:
        """Previous solution shifted by one stage (tail: feedforward, last state held), else zero deviation."""
        sv, rps = self._sv, self._rps
        w = np.zeros(self._nw)
        y = np.zeros(self._nrows)
        if warm and self._w_prev is not None:
            w[:-sv] = self._w_prev[sv:]
            w[-sv:-NX] = self._w_prev[-sv:-NX]         # hold the last input (and slack) deviation
            y[:NX] = self._y_prev[NX:2 * NX]          # multiplier of x_1's dynamics pins the new x_0
            y[NX:-rps] = self._y_prev[NX + rps:]
            if self._tail_mode:
                last = self._stage[-1]
                A = np.zeros((NX, NX)); A[self._a_rc] = -last[self._a_sl]
                B = np.zeros((NX, NU)); B[self._b_rc] = -last[self._b_sl]
                zN = A @ w[-sv - NX:-sv] + B @ w[-sv:-sv + NU] + last[self._lo_sl.start:self._lo_sl.start + NX]
                w[-NX:] = zN
                PN = np.zeros((NX, NX)); PN[self._triu] = self._terminal[NX:]; PN[self._triu[::-1]] = self._terminal[NX:]
                y[-rps:-rps + NX] = -PN @ zN
            else:
                w[-NX:] = w[-sv - NX:-sv]
        if self._has_torque:                           # feedforward clipped to the torque bounds
            ds = w[self._si]
            w[self._si] = np.clip(ds, self._l[self._ds_rows], self._u[self._ds_rows])
        w[:NX] = z0
        return w, y

    def _classify(self, status_val: int, w: np.ndarray) -> Status:
        name = self._status_names.get(int(status_val), "")
        if name in _INFEASIBLE:
            return Status.INFEASIBLE_FALLBACK
        if not np.all(np.isfinite(w)):
            return Status.FAILED_FALLBACK
        if name in _SOLVED:
            return Status.SOLVED
        if name in _INEXACT and self._respects_torque_bounds(w):
            return Status.SOLVED_INEXACT
        return Status.FAILED_FALLBACK

    def _respects_torque_bounds(self, w: np.ndarray) -> bool:
        """Torques within their bounds to OSQP's primal tolerance (ten times, as for 'solved inaccurate')."""
        if not self._has_torque:
            return True
        o = self.options
        ds = w[self._si]
        lo, hi = self._l[self._ds_rows], self._u[self._ds_rows]
        tol = 10 * (o["eps_abs"] + o["eps_rel"] * max(1.0, float(np.abs(ds).max())))
        return bool(np.all(ds >= lo - tol) and np.all(ds <= hi + tol))
