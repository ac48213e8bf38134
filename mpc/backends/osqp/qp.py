"""The sparse QP of the linearised MPC: its layout, the CasADi Functions of its data, its sparsity templates.

:class:`LTVQP` builds what :class:`~mpc.backends.osqp.backend.OSQPBackend`
updates every step (the formulation: :mod:`mpc.backends.osqp`): the order of
the variables and rows, the Functions that evaluate the stages' data along the
reference (``window``, ``tail``), along the rollout of a plan and for the
divergence checks, and the CSC templates of the constraint matrix and of the
cost with the index maps from the data into their values. Every attribute
is left on the instance, where the per-step path reads it.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sparse

from models.angles import wrap_angle
from models.integrate import discrete_map

from ...casadi_tools import Buffered
from ...config import MPCConfig
from ...problem import TrackingProblem

__all__ = ["OSQP_INFTY", "LTVQP", "state_scale"]

#: OSQP's infinity: bounds at or beyond it are free (the QP's bounds are clipped to it).
OSQP_INFTY = float(osqp.constant("OSQP_INFTY"))


def state_scale(problem: TrackingProblem, samples: float = 10.0, t_first: float | None = None) -> np.ndarray:
    """Units D of the state error in the QP (e = D z), shape (nx,).

    D_i is ``samples`` times the change of state i over one sample caused by
    one unit of scaled input (u_scale_j on input j), from the input Jacobian
    of one RK4 step at the reference's first point (RK4 whatever the
    prediction's integrator: one explicit Euler step does not move the
    positions and the heading at all). Positions use the norm over (x, y), so
    that the unit does not depend on the heading. With the defaults
    (u_scale = 5e-3 N m, dt = 0.033 s) that is 1.6 mm, 0.04 rad, 0.09 m/s and
    2.3 rad/s: an absolute tolerance of 1e-4 on the dynamics rows is then
    0.16 um, far below the tracking errors that matter. The factor 10 was
    chosen by the mean ADMM iterations of the closed loop on the figure-eight
    from the offset start, nominal and with torque_limit = 1e-3 N m, against
    1 and 100 samples: with 1 the scaled errors of a large transient are
    large numbers, which slows ADMM and loosens OSQP's relative tolerance.
    ``t_first``: ``problem.first_finite_time(dt)`` when the caller has it (the
    reference's first point is taken there).
    """
    if t_first is None:
        t_first = problem.first_finite_time(problem.config.dt)
    X0, U0 = (np.asarray(a) for a in problem.horizon_reference(t_first))
    nxr = problem.nx_robot
    step = discrete_map(problem.model, problem.config.dt, "rk4", 1)
    x, u = ca.SX.sym("x", nxr), ca.SX.sym("u", problem.nu)
    B = np.asarray(ca.Function("B", [x, u], [ca.jacobian(step(x, u), u)])(X0[:nxr, 0], U0[:, 0]))
    reach = (np.abs(B) * problem.u_scale).max(axis=1)
    i, j = problem.model.position_indices
    reach[[i, j]] = (np.hypot(B[i], B[j]) * problem.u_scale).max()
    scale = samples * np.maximum(reach, 1e-9 * max(float(reach.max()), 1e-300))
    # the drive's extra states (mpc.actuation: applied torques, the last command) in input units
    extra = np.tile(problem.u_scale, (problem.nx - nxr) // problem.nu)
    return np.concatenate([scale, extra])


class LTVQP:
    """The LTV QP's layout, data Functions and sparsity templates (a base class of the OSQP backend).

    Parameters
    ----------
    problem : TrackingProblem
        The shared discretisation, reference, cost and constraints.

    Attributes
    ----------
    problem : TrackingProblem
    config : MPCConfig
        ``problem.config``.
    scale : ndarray (nx,)
        Units of the state error in the QP (:func:`state_scale`).
    """

    def __init__(self, problem: TrackingProblem) -> None:
        self.problem = problem
        self.config: MPCConfig = problem.config
        self._nx, self._nu = problem.nx, problem.nu
        self._angles = problem.angle_indices
        self._t_first = problem.first_finite_time(self.config.dt)  # (a reference from rest: one sample on)
        self.scale = state_scale(problem, t_first=self._t_first)
        self._build_layout()
        self._build_data_functions()
        self._build_qp()

    def _build_layout(self) -> None:
        """Variables [z_k, ds_k, sigma_k] for k < N, then z_N; rows [z_0 = z_measured; N stage blocks]."""
        nx, nu = self._nx, self._nu
        c, pr = self.config, self.problem
        lo, hi = pr.soft_lower, pr.soft_upper
        self._soft_lo, self._soft_hi, self._soft_idx = lo, hi, pr.soft_indices
        # one row per finite side: (state i, slack j, side), side -1: x_i + slack_j >= lo_i, +1: x_i - slack_j <= hi_i
        self._soft_rows = [(i, j, side) for j, i in enumerate(self._soft_idx)
                           for side, b in ((-1, lo[i]), (1, hi[i])) if np.isfinite(b)]
        N, ns, mc = c.horizon, len(self._soft_idx), pr.n_constraints
        self._ns, self._mc = ns, mc
        self._sv = nx + nu + ns + mc                   # variables per stage (general constraints' slacks last)
        self._nw = N * self._sv + nx
        self._has_torque = bool(np.any(np.isfinite(pr.torque_limit)))
        # rows per stage: dynamics, torque bounds, soft bounds, slack >= 0, general (the wheel-speed limit among them)
        # constraints on (x_k, u_k), their slacks >= 0, and the terminal state's general rows (only the last
        # stage's are used, with its slacks; the others are free rows without entries)
        self._rps = nx + nu * self._has_torque + len(self._soft_rows) + ns + 3 * mc
        self._nrows = nx + N * self._rps
        k = np.arange(N)[:, None]
        self._xi = np.vstack([k * self._sv + np.arange(nx), N * self._sv + np.arange(nx)])  # (N+1, nx)
        self._si = k * self._sv + nx + np.arange(nu)                                        # (N, nu)
        self._gi = k * self._sv + nx + nu + ns + np.arange(mc)                              # (N, mc) slacks
        # the general rows of each stage (N, mc) and of the terminal state (mc,) in the row vector
        self._g_rows = nx + k * self._rps + (self._rps - 3 * mc) + np.arange(mc)
        self._t_rows = nx + (N - 1) * self._rps + (self._rps - mc) + np.arange(mc)
        self._state_rows0 = np.setdiff1d(np.arange(mc), pr.input_rows)  # not imposed at stage 0 (as in the NLP)
        first = nx + nu * self._has_torque
        self._ds_rows = nx + k * self._rps + nx + np.arange(nu) if self._has_torque else None
        angle_rows = [(first + r, i) for r, (i, _, _) in enumerate(self._soft_rows) if i in pr.angle_indices]
        self._soft_rows0 = nx + first + np.arange(len(self._soft_rows))  # stage 0's soft rows
        self._soft_ij = np.array(self._soft_idx, dtype=int)
        # slack = unit * sigma with unit = 1 / sqrt(2 soft_penalty): sigma's curvature in the QP is 1.
        # (With 1 / soft_penalty, which makes sigma's linear cost 1, the slack's coefficient in its rows
        # falls below OSQP's infeasibility tolerance and OSQP reports feasible QPs as primal infeasible
        # as soon as a slack is needed; with the state's own unit D_i ADMM needs more iterations.)
        self._slack_unit = np.full(ns, 1.0 / math.sqrt(2.0 * c.soft_penalty))
        self._g_unit = 1.0 / math.sqrt(2.0 * c.soft_penalty)  # the general constraints' slacks (their rows in m)
        # soft bounds on angles: rows moved into the unwrapped branch of the reference every step
        self._angle_rows = nx + k * self._rps + np.array([r for r, _ in angle_rows]) if angle_rows else None
        self._angle_row_states = np.array([i for _, i in angle_rows], dtype=int)

    def _scaled_jacobians(self, x: Any, u: Any) -> tuple[Any, Any]:
        """The Jacobians of F at (x, u) in the QP's scaled variables: A^ = D^-1 A D, B^ = D^-1 B u_scale."""
        D = self.scale
        A, B = self.problem.jacobians(x, u)
        return A * ca.DM(D[None, :] / D[:, None]), B * ca.DM(np.outer(1.0 / D, self.problem.u_scale))

    def _build_data_functions(self) -> None:
        """``window(t)``: data of all N stages; ``tail(t, w, y)``: the new last stage and the shifted warm start."""
        nx, nu = self._nx, self._nu
        pr, N, dt = self.problem, self.config.horizon, self.config.dt
        D, sv, rps = self.scale, self._sv, self._rps
        tau = ca.SX.sym("tau")
        X, U = pr.horizon_reference(tau)              # the shared reference; columns 0 and 1 are used
        xr, xr_next, uff = X[:, 0], X[:, 1], U[:, 0]
        A_hat, B_hat = self._scaled_jacobians(xr, uff)  # the NMPC's Jacobians of F, scaled
        defect = pr.F(xr, uff) - xr_next              # c_k
        A_sp, B_sp = pr.jacobians.sparsity_out(0), pr.jacobians.sparsity_out(1)
        if A_hat.sparsity() != A_sp or B_hat.sparsity() != B_sp:  # pragma: no cover - CasADi invariant
            raise RuntimeError("unexpected sparsity of the Jacobians")
        # Scaled dynamics rows z_{k+1} - A^ z_k - B^ ds_k = c^ with c^ = D^-1 c.
        lo_parts: list[Any] = [defect / D]           # SX, DM and float blocks
        hi_parts: list[Any] = [defect / D]
        if self._has_torque:                          # |u_ff + u_scale ds| <= torque_limit
            lo_parts.append(ca.DM(-pr.s_bound) - uff / ca.DM(pr.u_scale))
            hi_parts.append(ca.DM(pr.s_bound) - uff / ca.DM(pr.u_scale))
        for i, _, side in self._soft_rows:
            bound = (self._soft_lo if side < 0 else self._soft_hi)[i]
            b = (bound - xr[i]) / D[i]
            lo_parts.append(b if side < 0 else -np.inf)
            hi_parts.append(np.inf if side < 0 else b)
        lo_parts.append(ca.DM.zeros(self._ns))
        hi_parts.append(ca.DM.inf(self._ns))
        if self._mc:  # general rows (upper bounds set every step from the linearisation), slacks >= 0, terminal
            lo_parts += [-ca.DM.inf(self._mc), ca.DM.zeros(self._mc), -ca.DM.inf(self._mc)]
            hi_parts += [ca.DM.zeros(self._mc), ca.DM.inf(self._mc), ca.DM.inf(self._mc)]
        lo, hi = (ca.fmin(ca.fmax(ca.vertcat(*b), -OSQP_INFTY), OSQP_INFTY) for b in (lo_parts, hi_parts))
        angles = [int(i) for i in pr.angle_indices]
        dh = wrap_angle(xr_next[angles] - xr[angles])  # angle increments (the reference is unwrapped)
        parts = [lo, hi, -A_hat.nz[:], -B_hat.nz[:], xr, uff, dh]
        ends = np.cumsum([0] + [p.shape[0] for p in parts])
        (self._lo_sl, self._hi_sl, self._a_sl, self._b_sl,
         self._xr_sl, self._uff_sl, self._dh_sl) = (slice(a, b) for a, b in zip(ends[:-1], ends[1:]))
        stage = ca.Function("lmpc_stage", [tau], [ca.vertcat(*parts)])
        self._nstage = int(ends[-1])
        self._A_sp, self._B_sp = A_sp, B_sp

        # Terminal data at t + N dt: reference state and the scaled weight 2 D P D (upper triangle, CSC order).
        xN = pr.horizon_reference(tau)[0][:, 0]
        PN_hat = 2 * pr.terminal_weight(tau, xN[pr.model.heading_index]) * ca.DM(np.outer(D, D))
        iu, ju = np.triu_indices(nx)
        order = np.lexsort((iu, ju))
        self._triu = (iu[order], ju[order])
        p_vals = ca.vertcat(*[PN_hat[int(i), int(j)] for i, j in zip(*self._triu)])
        terminal = ca.Function("lmpc_terminal", [tau], [ca.vertcat(xN, p_vals)])

        t = ca.SX.sym("t")
        window = ca.Function("lmpc_window", [t], [stage.map(N)(t + dt * ca.DM(np.arange(N)).T),
                                                  terminal(t + N * dt)])

        # Shifted warm start: stage k <- stage k + 1; the new last input holds the old one (clipped to
        # its bounds), the new z_N follows the new last stage's dynamics, and the multiplier of that
        # stage's dynamics rows is -P^ z_N (stationarity in z_N).
        w_prev, y_prev = ca.SX.sym("w_prev", self._nw), ca.SX.sym("y_prev", self._nrows)
        new, term = stage(t + (N - 1) * dt), terminal(t + N * dt)
        z_last = w_prev[N * sv:]
        ds_last = w_prev[(N - 1) * sv + nx:(N - 1) * sv + nx + nu]
        if self._has_torque:
            ds_last = ca.fmin(ca.fmax(ds_last, new[self._lo_sl][nx:nx + nu]), new[self._hi_sl][nx:nx + nu])
        A_new = ca.SX(A_sp, -new[self._a_sl])
        B_new = ca.SX(B_sp, -new[self._b_sl])
        z_end = ca.mtimes(A_new, z_last) + ca.mtimes(B_new, ds_last) + new[self._lo_sl][:nx]
        P_end = ca.SX.zeros(nx, nx)
        for m, (i, j) in enumerate(zip(*self._triu)):
            P_end[int(i), int(j)] = P_end[int(j), int(i)] = term[nx + m]
        w0 = ca.vertcat(w_prev[sv:], ds_last, w_prev[(N - 1) * sv + nx + nu:N * sv], z_end)
        y0 = ca.vertcat(y_prev[nx:2 * nx], y_prev[nx + rps:], -ca.mtimes(P_end, z_end), ca.SX.zeros(rps - nx))
        tail = ca.Function("lmpc_tail", [t, w_prev, y_prev], [new, term, w0, y0])
        self._window, self._tail = Buffered(window), Buffered(tail)
        # divergence checks, in one call: the measured state's distance from the reference, and the model's
        # first step from it against the QP's own expansion of that step (stage 0's scaled LTV data: the
        # expansion at the reference, x_ref,1 + D (A^ z_0 + B^ ds_0 + c^)), both in units of the state scale D
        xm, ds0, xr0, xr1 = (ca.SX.sym(n, m) for n, m in (("x", nx), ("ds", nu), ("x_ref", nx), ("x_ref1", nx)))
        st0 = ca.SX.sym("stage0", self._nstage)
        z0 = (xm - xr0) / ca.DM(D)
        ltv = (ca.mtimes(ca.SX(A_sp, -st0[self._a_sl]), z0) + ca.mtimes(ca.SX(B_sp, -st0[self._b_sl]), ds0)
               + st0[self._lo_sl][:nx])
        vm = st0[self._uff_sl] + ca.DM(pr.u_scale) * ds0
        self._divergence = Buffered(ca.Function(
            "divergence", [xm, ds0, xr0, xr1, st0],
            [ca.mmax(ca.fabs(z0)), ca.mmax(ca.fabs((pr.F(xm, vm) - xr1) / ca.DM(D) - ltv))],
            ["x", "ds", "x_ref", "x_ref1", "stage0"], ["state_error", "linearisation_error"]))
        self._ds0 = slice(nx, nx + nu)  # stage 0's scaled inputs in w
        self._general_rows: Buffered | None = None
        if self._mc:  # h and its Jacobians at the N points of the shifted plan, scaled to the QP's units
            xs, us_, ts = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("t")
            assert pr.path_constraints is not None  # n_constraints > 0
            h = pr.path_constraints(xs, us_, ts)
            lin = ca.Function("constraint_lin", [xs, us_, ts],
                              [h, ca.densify(ca.mtimes(ca.jacobian(h, xs), ca.diag(ca.DM(D)))),
                               ca.densify(ca.mtimes(ca.jacobian(h, us_), ca.diag(ca.DM(pr.u_scale))))])
            # The rows' numbers in one call: J = [J_x, J_u] at the N + 1 points and the right-hand sides
            # -h(x_bar) + J_x z_bar + J_u ds_bar (module docstring of OSQPBackend._linearise_constraints)
            Xp, Zp = ca.SX.sym("X", nx, N + 1), ca.SX.sym("Z", nx, N + 1)
            Up, Sp, Tp = ca.SX.sym("U", nu, N + 1), ca.SX.sym("S", nu, N + 1), ca.SX.sym("T", 1, N + 1)
            hs, Jxs, Jus = lin.map(N + 1)(Xp, Up, Tp)
            rhs, jac = [], []
            for k in range(N + 1):
                Jx_k, Ju_k = Jxs[:, k * nx:(k + 1) * nx], Jus[:, k * nu:(k + 1) * nu]
                rhs.append(-hs[:, k] + ca.mtimes(Jx_k, Zp[:, k]) + ca.mtimes(Ju_k, Sp[:, k]))
                jac.append(ca.reshape(ca.horzcat(Jx_k, Ju_k).T, -1, 1))  # row by row: (point, row, column)
            self._general_rows = Buffered(ca.Function(
                "lmpc_general_rows", [Xp, Up, Tp, Zp, Sp], [ca.horzcat(*rhs), ca.horzcat(*jac)],
                ["X", "U", "t", "Z", "S"], ["rhs", "J"], {"cse": True}))
            # The plan's inputs rolled out twice from the measured state: through the model (where the
            # rows are linearised) and through this step's LTV model (what the QP predicts for them).
            # The rows then constrain the model's trajectory to first order in the QP's deviation from
            # the plan, not the LTV one, which drifts away from the model's along a detour.
            x0s, z0s = ca.SX.sym("x0", nx), ca.SX.sym("z0", nx)
            V, DS = ca.SX.sym("V", nu, N), ca.SX.sym("DS", nu, N)
            ST = ca.SX.sym("ST", self._nstage, N)
            xk, zk, X_nl, Z_ltv = x0s, z0s, [x0s], [z0s]
            for k in range(N):
                xk = pr.F(xk, V[:, k])
                A_k = ca.SX(A_sp, -ST[self._a_sl, k])
                B_k = ca.SX(B_sp, -ST[self._b_sl, k])
                zk = ca.mtimes(A_k, zk) + ca.mtimes(B_k, DS[:, k]) + ST[self._lo_sl, k][:nx]
                X_nl.append(xk)
                Z_ltv.append(zk)
            self._plan_rollouts = Buffered(ca.Function("plan_rollouts", [x0s, V, z0s, DS, ST],
                                                       [ca.horzcat(*X_nl), ca.horzcat(*Z_ltv)]))
        self._rollout_linearisation = Buffered(self._build_rollout_linearisation())

    def _build_rollout_linearisation(self) -> ca.Function:
        """``(x, ds, x_ref, u_ff) -> (dynamics, X, Z)``: the dynamics rows linearised along the plan's rollout.

        The plan's scaled inputs ds (nu, N) are rolled out through F from the measured state x (aligned
        to the reference), x_bar,k+1 = F(x_bar,k, u_bar,k) with u_bar = u_ff + u_scale ds, and F is
        expanded there, in the QP's variables (z = D^-1 (x - x_ref)):

            z_{k+1} = A^_k z_k + B^_k ds_k + c^_k,   A^_k, B^_k at (x_bar,k, u_bar,k),
            c^_k = z_bar,k+1 - A^_k z_bar,k - B^_k ds_bar,k,

        the reference's expansion with its point moved (at x_bar = x_ref, u_bar = u_ff it is that one).
        ``dynamics`` (nA + nB + nx, N): per stage -A^ and -B^ (nonzeros, as in the stage data) and c^;
        X, Z (nx, N + 1): the rollout in absolute and in scaled units (the LTV model of these rows
        reproduces it exactly).
        """
        nx, nu, N = self._nx, self._nu, self.config.horizon
        pr, D = self.problem, ca.DM(self.scale)
        x0, DS = ca.SX.sym("x", nx), ca.SX.sym("ds", nu, N)
        XR, UFF = ca.SX.sym("x_ref", nx, N + 1), ca.SX.sym("u_ff", nu, N)
        xk, zk, X, Z, rows = x0, (x0 - XR[:, 0]) / D, [x0], [(x0 - XR[:, 0]) / D], []
        for k in range(N):
            uk = UFF[:, k] + ca.DM(pr.u_scale) * DS[:, k]
            A_hat, B_hat = self._scaled_jacobians(xk, uk)
            xk = pr.F(xk, uk)
            z_next = (xk - XR[:, k + 1]) / D
            rows.append(ca.vertcat(-A_hat.nz[:], -B_hat.nz[:],
                                   z_next - ca.mtimes(A_hat, zk) - ca.mtimes(B_hat, DS[:, k])))
            zk = z_next
            X.append(xk)
            Z.append(zk)
        return ca.Function("lmpc_rollout_linearisation", [x0, DS, XR, UFF],
                           [ca.horzcat(*rows), ca.horzcat(*X), ca.horzcat(*Z)],
                           ["x", "ds", "x_ref", "u_ff"], ["dynamics", "X", "Z"], {"cse": True})

    def _build_qp(self) -> None:
        """Sparsity, constant values and update index maps of the QP; OSQP set up once."""
        nx, nu = self._nx, self._nu
        pr, c, N = self.problem, self.config, self.config.horizon
        D, sv, rps = self.scale, self._sv, self._rps
        rows, cols, vals, src = [], [], [], []   # src: -1 constant, else flat index into the stage data (N, nstage)
        jsrc: list[int] = []                     # -1, else flat index into the constraint Jacobians (N, mc, nx + nu)

        def put(r: int, col: int, v: float, s: int = -1, j: int = -1) -> None:
            rows.append(r)
            cols.append(col)
            vals.append(v)
            src.append(s)
            jsrc.append(j)

        for i in range(nx):
            put(i, i, 1.0)                            # z_0 = z_measured
        a_r, a_c = self._A_sp.get_triplet()
        b_r, b_c = self._B_sp.get_triplet()
        for k in range(N):
            r0, zk, zk1, dsk, ek = nx + k * rps, k * sv, (k + 1) * sv, k * sv + nx, k * sv + nx + nu
            base = k * self._nstage
            for i in range(nx):
                put(r0 + i, zk1 + i, 1.0)
            for j, (r, col) in enumerate(zip(a_r, a_c)):
                put(r0 + r, zk + col, 0.0, base + self._a_sl.start + j)
            for j, (r, col) in enumerate(zip(b_r, b_c)):
                put(r0 + r, dsk + col, 0.0, base + self._b_sl.start + j)
            r = r0 + nx
            if self._has_torque:
                for i in range(nu):
                    put(r + i, dsk + i, 1.0)
                r += nu
            for i, j, side in self._soft_rows:      # x_i + slack >= lo, x_i - slack <= hi, scaled by D_i
                put(r, zk + i, 1.0)
                put(r, ek + j, -float(side) * self._slack_unit[j] / D[i])
                r += 1
            for j in range(self._ns):
                put(r + j, ek + j, 1.0)
            r += self._ns
            mc = self._mc
            if mc:  # h(x_k, u_k) (z_0 is fixed: at k = 0 the rows bound u_0); the last stage: also h(x_N, u_{N-1})
                blocks = [(0, zk, dsk, k)] + ([(2 * mc, N * sv, dsk, N)] if k == N - 1 else [])
                for offset, zc, dsc, point in blocks:
                    for i in range(mc):
                        for j in range(nx):
                            put(r + offset + i, zc + j, 0.0, j=(point * mc + i) * (nx + nu) + j)
                        for j in range(nu):
                            put(r + offset + i, dsc + j, 0.0, j=(point * mc + i) * (nx + nu) + nx + j)
                        put(r + offset + i, self._gi[k, i], -self._g_unit)
                for i in range(mc):
                    put(r + mc + i, self._gi[k, i], 1.0)
        A_csc, perm = _csc_with_permutation(rows, cols, (self._nrows, self._nw))
        jsrc_arr = np.asarray(jsrc)[perm]
        self._jx_pos = np.flatnonzero(jsrc_arr >= 0)
        self._jx_src = jsrc_arr[self._jx_pos]
        src = np.asarray(src)[perm]
        self._Ax = np.asarray(vals, float)[perm]
        self._ax_pos = np.flatnonzero(src >= 0)
        self._ax_src = src[self._ax_pos]
        A_csc.data[:] = self._Ax

        # Cost 1/2 w'Pw + q'w, P upper triangular. z_N is last, so its block is the last entries of Px.
        prow, pcol, pval = [], [], []
        Qh = 2 * np.asarray(pr.Q) * np.outer(D, D)
        Rh = 2 * np.asarray(pr.R) * np.outer(pr.u_scale, pr.u_scale)
        q = np.zeros(self._nw)
        for k in range(N):
            zk, dsk, ek = k * sv, k * sv + nx, k * sv + nx + nu
            for ii, jj in zip(*np.triu_indices(nx)):
                if Qh[ii, jj] != 0:
                    prow.append(zk + ii)
                    pcol.append(zk + jj)
                    pval.append(Qh[ii, jj])
            for ii, jj in zip(*np.triu_indices(nu)):
                if Rh[ii, jj] != 0:
                    prow.append(dsk + ii)
                    pcol.append(dsk + jj)
                    pval.append(Rh[ii, jj])
            for j in range(self._ns):               # soft_penalty (e^2 + e) with e = unit sigma
                unit = self._slack_unit[j]
                prow.append(ek + j)
                pcol.append(ek + j)
                pval.append(2 * c.soft_penalty * unit ** 2)
                q[ek + j] = c.soft_penalty * unit
            for j in self._gi[k]:                    # the same for the general constraints' slacks
                prow.append(int(j))
                pcol.append(int(j))
                pval.append(2 * c.soft_penalty * self._g_unit ** 2)
                q[int(j)] = c.soft_penalty * self._g_unit
        n_term = len(self._triu[0])
        for i, j in zip(*self._triu):
            prow.append(N * sv + i)
            pcol.append(N * sv + j)
            pval.append(1.0)
        P_csc, pperm = _csc_with_permutation(prow, pcol, (self._nw, self._nw))
        if not np.array_equal(pperm[-n_term:], np.arange(len(prow) - n_term, len(prow))):  # pragma: no cover
            raise RuntimeError("terminal block is not the tail of P's nonzeros")
        self._Px = np.asarray(pval, float)[pperm]
        # a reference from rest has no heading at t = 0: the values one sample on
        self._Px[-n_term:] = self._tail(self._t_first, np.zeros(self._nw), np.zeros(self._nrows))[1][nx:]
        P_csc.data[:] = self._Px
        self._n_term = n_term
        self._fixed_P = c.Q_terminal is not None

        self._l, self._u = np.zeros(self._nrows), np.zeros(self._nrows)
        self._l_stage = self._l[nx:].reshape(N, rps)
        self._u_stage = self._u[nx:].reshape(N, rps)
        self._templates = (P_csc, q, A_csc)


    def export_layout(self) -> dict[str, Any]:
        """What a C export of this QP needs (:mod:`mpc.export.lmpc_c`): sizes, index maps, templates, Functions.

        Keys: sizes ``nx nu horizon nw nrows nstage rps n_term ns mc`` and flags ``has_torque fixed_P``;
        the slices of a stage's data ``lo hi a b xr uff dh`` (start, stop); the Functions ``window tail
        divergence rollout_linearisation`` (CasADi); index arrays ``ax_pos ax_src xi si ds_rows
        soft_rows0 soft_ij angle_rows angle_row_states``; ``soft_lo soft_hi`` (of ``soft_ij``),
        ``slack_unit``; the templates ``P`` and ``A`` (CSC), ``q``, the current values ``Ax`` and
        ``Px``; ``scale``; the general rows' (``mc`` of them per point): the Functions ``plan_rollouts``
        and ``general_rows`` (None without rows), the index arrays ``jx_pos jx_src`` (their Jacobians'
        places in A's values), ``g_rows`` (N mc, stage by stage), ``t_rows`` (the terminal point's) and
        ``state_rows0`` (stage 0's rows without an input, left free).
        """
        P_csc, q, A_csc = self._templates
        sl = {k: (s.start, s.stop) for k, s in (("lo", self._lo_sl), ("hi", self._hi_sl), ("a", self._a_sl),
                                                ("b", self._b_sl), ("xr", self._xr_sl), ("uff", self._uff_sl),
                                                ("dh", self._dh_sl))}
        empty = np.zeros(0, dtype=int)
        return {"nx": self._nx, "nu": self._nu, "horizon": self.config.horizon, "nw": self._nw,
                "nrows": self._nrows, "nstage": self._nstage, "rps": self._rps, "n_term": self._n_term,
                "ns": self._ns, "mc": self._mc, "has_torque": self._has_torque, "fixed_P": self._fixed_P,
                "slices": sl, "window": self._window.f, "tail": self._tail.f, "divergence": self._divergence.f,
                "rollout_linearisation": self._rollout_linearisation.f,
                "ax_pos": self._ax_pos, "ax_src": self._ax_src, "xi": self._xi, "si": self._si,
                "ds_rows": self._ds_rows if self._ds_rows is not None else empty,
                "soft_rows0": self._soft_rows0, "soft_ij": self._soft_ij,
                "soft_lo": self._soft_lo[self._soft_ij], "soft_hi": self._soft_hi[self._soft_ij],
                "angle_rows": self._angle_rows if self._angle_rows is not None else empty,
                "angle_row_states": self._angle_row_states, "P": P_csc, "A": A_csc, "q": q,
                "Ax": self._Ax.copy(), "Px": self._Px.copy(), "scale": self.scale.copy(),
                **self._general_rows_layout()}

    def _general_rows_layout(self) -> dict[str, Any]:
        """The general rows' part of :meth:`export_layout` (Functions None and index arrays empty without them)."""
        empty = np.zeros(0, dtype=int)
        if self._general_rows is None:
            return {"plan_rollouts": None, "general_rows": None, "jx_pos": empty, "jx_src": empty,
                    "g_rows": empty, "t_rows": empty, "state_rows0": empty}
        return {"plan_rollouts": self._plan_rollouts.f, "general_rows": self._general_rows.f,
                "jx_pos": self._jx_pos, "jx_src": self._jx_src, "g_rows": self._g_rows.ravel(),
                "t_rows": self._t_rows, "state_rows0": self._g_rows[0, self._state_rows0]}

def _csc_with_permutation(rows: list[int], cols: list[int],
                          shape: tuple[int, int]) -> tuple[sparse.csc_matrix, np.ndarray]:
    """CSC pattern of the triplets and, for each CSC slot, the index of its triplet."""
    n = len(rows)
    marker = sparse.coo_matrix((np.arange(1, n + 1, dtype=float), (rows, cols)), shape=shape).tocsc()
    marker.sort_indices()
    perm = marker.data.astype(np.int64) - 1
    if perm.size != n:  # pragma: no cover - duplicates would have been summed
        raise RuntimeError("duplicate entries in a QP matrix")
    return sparse.csc_matrix((np.zeros(n), marker.indices, marker.indptr), shape=shape), perm
