"""Multiple shooting of the tracking problem: the NLP that the NLP and RTI backends share.

Decision variables, stage by stage (the order structure-exploiting solvers
need): w = [x_0, s_0, (slack_0), x_1, s_1, ..., x_N], with s = u / u_scale.
Constraints: x_0 = x_measured (through its bounds), the gaps
x_{k+1} - F(x_k, u_k) = 0 with the shared discrete map F, soft state bounds
on x_0..x_{N-1}, soft general constraints (the wheel-speed limit among them; the
torque-rate rows of :mod:`mpc.actuation` without slack: hard, always feasible)
h(x_k, u_k, t_k) <= e_k for k = 0..N-1 (at k = 0 only u_0 is free: the input
that is applied, and only the rows that depend on it) and
h(F(x_{N-1}, u_{N-1}), u_{N-1}, t_N) <= e_{N-1} on the
terminal state (stage k's slacks after the state bounds';
every row in the variables of its own stage, the layout fatrop detects);
|s| <= torque_limit / u_scale as simple bounds. The cost and the reference come from
:class:`mpc.problem.TrackingProblem`.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .path_problem import PathFollowingProblem
from .problem import TrackingProblem


@dataclass(frozen=True)
class Layout:
    """Index maps of the stage-wise decision vector."""

    N: int
    nx: int
    nu: int
    nslack: int

    @property
    def stage(self) -> int:
        """Variables per stage: x_k, s_k and the slacks."""
        return self.nx + self.nu + self.nslack

    @property
    def nw(self) -> int:
        """Number of decision variables."""
        return self.N * self.stage + self.nx

    def x_index(self) -> np.ndarray:
        """(N + 1, nx) positions of the states in w."""
        return np.array([[k * self.stage + i for i in range(self.nx)] for k in range(self.N + 1)])

    def s_index(self) -> np.ndarray:
        """(N, nu) positions of the scaled inputs in w."""
        return np.array([[k * self.stage + self.nx + i for i in range(self.nu)] for k in range(self.N)])

    def slack_index(self, k: int) -> np.ndarray:
        """Positions of stage k's slacks in w."""
        return k * self.stage + self.nx + self.nu + np.arange(self.nslack)


class MultipleShooting:
    """The NLP min f(w, p) s.t. lbg <= g(w, p) <= ubg, lbw <= w <= ubw of a :class:`TrackingProblem`.

    Attributes
    ----------
    layout : Layout
    xi, si : ndarray
        State and scaled-input positions in w (:meth:`Layout.x_index`, :meth:`Layout.s_index`).
    w, p : casadi.SX
        Decision variables and parameters p = [vec(X_ref), vec(U_ff), t].
    r : casadi.SX
        Least-squares residual (cost = |r|^2 + slack cost).
    rows, row_values, row_jacobian, r_rows : casadi.SX or None
        With a problem that has ``table_rows`` (:class:`mpc.path_problem.PathFollowingProblem`): a symbol of each
        stage's table row, their values and Jacobian in w, and r written in those symbols (r is r_rows at the
        values); else None.
    g, lbg, ubg, equality
        Constraints (stage by stage: gap, then path constraints), their bounds
        and which rows are equalities.
    gap_rows : ndarray (N, nx)
        The rows of g that hold the gaps x_{k+1} - F(x_k, u_k).
    slack_cost, f : casadi.SX
    lbw, ubw : ndarray
        Simple bounds (x_0's are set to the measurement per step).
    g_function : casadi.Function
        ``(w, p) -> g``.
    guess : casadi.Function
        ``(w_prev, X_ref, U_ff, cold) -> w0``: cold = 1 gives the reference states and the
        feedforward inside the bounds; cold = 0 the previous solution shifted by one sample
        with the feedforward appended, the angles moved into the new reference's branch.
    """

    def __init__(self, problem: TrackingProblem) -> None:
        self.problem = pr = problem
        c = pr.config
        N, nx, nu = c.horizon, pr.nx, pr.nu
        n_soft = len(pr.soft_indices)
        n_hard = pr.n_rate_rows  # the torque-rate rows (the last ones) are hard: always feasible (mpc.actuation)
        lay = self.layout = Layout(N, nx, nu, n_soft + pr.n_constraints - n_hard)
        self.xi, self.si = lay.x_index(), lay.s_index()
        u_scale = ca.DM(pr.u_scale)
        w = ca.SX.sym("w", lay.nw)
        X_ref, U_ff = ca.SX.sym("X_ref", nx, N + 1), ca.SX.sym("U_ff", nu, N)
        t = ca.SX.sym("t")
        X = [w[self.xi[k]] for k in range(N + 1)]
        S = [w[self.si[k]] for k in range(N)]
        E = [w[lay.slack_index(k)] for k in range(N)] if lay.nslack else []

        residuals, g, lbg, ubg, equality = [], [], [], [], []

        def add(expr, lo, hi, eq):
            g.append(expr)
            lbg.extend(np.broadcast_to(lo, expr.shape[0]))
            ubg.extend(np.broadcast_to(hi, expr.shape[0]))
            equality.extend([eq] * expr.shape[0])

        # Row order, stage by stage: gap_k, then the path constraints of stage k
        # (the layout hpipm and fatrop detect). x_0 is fixed through its bounds.
        slack_cost: ca.SX | float = 0
        lo_soft, hi_soft = pr.soft_lower, pr.soft_upper
        gap_rows = []
        for k in range(N):
            gap_rows.append(np.arange(len(lbg), len(lbg) + nx))
            add(X[k + 1] - pr.F(X[k], u_scale * S[k]), 0.0, 0.0, True)
            if pr.path_constraints is not None:  # h(x_k, u_k, t_k) <= e_k, in stage k's variables (x_0 fixed)
                # (a 1-element SX sliced past its end is 1x0, not 0x1: only slice when soft rows remain)
                e = ca.vertcat(E[k][n_soft:] if lay.nslack > n_soft else ca.SX(0, 1), ca.SX.zeros(n_hard))
                h = pr.path_constraints(X[k], u_scale * S[k], t + k * c.dt) - e
                if k > 0:
                    add(h, -np.inf, 0.0, False)
                elif pr.input_rows.size:  # at x_0 the rows without u are constants (problem.input_rows)
                    add(h[list(pr.input_rows)], -np.inf, 0.0, False)
                n_term = pr.n_constraints - n_hard  # (a rate row of the terminal state is the constant -1)
                if k == N - 1 and n_term:  # the terminal state, as F(x_{N-1}, u_{N-1}) (its slack shared)
                    u_last = u_scale * S[k]
                    h_term = pr.path_constraints(pr.F(X[k], u_last), u_last, t + N * c.dt)[:n_term]
                    add(h_term - e[:n_term], -np.inf, 0.0, False)
            if lay.nslack:
                for j, i in enumerate(pr.soft_indices):
                    if np.isfinite(lo_soft[i]):
                        add(X[k][i] + E[k][j], lo_soft[i], np.inf, False)
                    if np.isfinite(hi_soft[i]):
                        add(X[k][i] - E[k][j], -np.inf, hi_soft[i], False)
                slack_cost += c.soft_penalty * (ca.sumsqr(E[k]) + ca.sum1(E[k]))
            residuals.append(pr.stage_residual(X[k], S[k], X_ref[:, k], U_ff[:, k]))
        residuals.append(pr.terminal_residual(X[N], X_ref[:, N], t + N * c.dt))

        self.w, self.p = w, ca.vertcat(ca.vec(X_ref), ca.vec(U_ff), t)
        self.r, self.g = ca.vertcat(*residuals), ca.vertcat(*g)
        self.rows = self.row_values = self.row_jacobian = self.r_rows = None
        if isinstance(pr, PathFollowingProblem) and pr.table_rows is not None:  # a symbol per stage for its row
            table_rows, i = pr.table_rows, pr.progress_index
            stage_rows, terminal_rows = pr.stage_residual_rows, pr.terminal_residual_rows
            rows = [ca.SX.sym(f"row_{k}", table_rows.numel_out(0)) for k in range(N + 1)]
            looked_up = [table_rows(X[k][i]) for k in range(N + 1)]
            self.rows = ca.vertcat(*rows)
            self.row_values = ca.vertcat(*[value for value, _ in looked_up])
            self.row_jacobian = ca.vertcat(*[ca.mtimes(slope, ca.jacobian(X[k][i], w))
                                             for k, (_, slope) in enumerate(looked_up)])
            self.r_rows = ca.vertcat(*[stage_rows(X[k], S[k], rows[k]) for k in range(N)],
                                     terminal_rows(X[N], rows[N]))
        self.slack_cost = slack_cost
        self.f = ca.sumsqr(self.r) + slack_cost
        self.lbg, self.ubg = np.array(lbg, float), np.array(ubg, float)
        self.equality = equality
        self.gap_rows = np.array(gap_rows)
        lbw, ubw = np.full(lay.nw, -np.inf), np.full(lay.nw, np.inf)
        lbw[self.si], ubw[self.si] = -pr.s_bound, pr.s_bound
        for k in range(N):
            lbw[lay.slack_index(k)] = 0.0
        self.lbw, self.ubw = lbw, ubw
        self.g_function = ca.Function("constraints", [w, self.p], [self.g])
        self.guess = self._build_guess()

    def _build_guess(self) -> ca.Function:
        pr, lay = self.problem, self.layout
        N, nx, nu = lay.N, lay.nx, lay.nu
        w_prev, cold = ca.SX.sym("w_prev", lay.nw), ca.SX.sym("cold")
        X_ref, U_ff = ca.SX.sym("X_ref", nx, N + 1), ca.SX.sym("U_ff", nu, N)
        scale, bound = ca.repmat(ca.DM(pr.u_scale), 1, N), ca.repmat(ca.DM(pr.s_bound), 1, N)
        s_ff = ca.fmin(ca.fmax(U_ff / scale, -bound), bound)  # guess inside the bounds
        Xp = [w_prev[self.xi[k]] for k in range(N + 1)]
        Sp = [w_prev[self.si[k]] for k in range(N)]
        X_shift = Xp[1:] + [pr.F(Xp[N], ca.DM(pr.u_scale) * s_ff[:, N - 1])]
        S_shift = Sp[1:] + [s_ff[:, N - 1]]
        angles = [int(i) for i in pr.angle_indices]
        branch = pr.branch_shift(X_ref[angles, 0], X_shift[0][angles])
        parts = []
        for k in range(N + 1):
            parts.append(ca.if_else(cold, X_ref[:, k], X_shift[k] + branch))
            if k < N:
                parts.append(ca.if_else(cold, s_ff[:, k], S_shift[k]))
                if lay.nslack:
                    parts.append(ca.SX.zeros(lay.nslack))
        return ca.Function("guess", [w_prev, X_ref, U_ff, cold], [ca.vertcat(*parts)])

    def feasible(self, w: np.ndarray, p: np.ndarray, x: np.ndarray, tol: float = 1e-6,
                 offset: np.ndarray | None = None) -> bool:
        """Input bounds (moved by ``offset``, see :meth:`mpc.controller.Backend.solve`), x_0 = x and every
        constraint (gaps, path) hold to ``tol``."""
        nx = self.layout.nx
        s = w[self.si] if offset is None else w[self.si] - offset
        if np.any(np.abs(s) > self.problem.s_bound) or np.abs(w[:nx] - x).max() > tol:
            return False
        g = np.asarray(self.g_function(w, p)).ravel()
        return bool(np.all(g >= self.lbg - tol) and np.all(g <= self.ubg + tol))

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(x_pred (N + 1, nx), u_pred (N, nu))`` of a decision vector (fresh arrays, inputs unscaled)."""
        return w[self.xi], w[self.si] * self.problem.u_scale
