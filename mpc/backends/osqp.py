"""Linearised (LTV) tracking MPC solved with OSQP.

The NMPC's prediction model ``x_{k+1} = F(x_k, u_k)`` (:class:`mpc.problem.TrackingProblem`)
is expanded to first order along the reference and its feedforward
(x_ref,k, u_ff,k), k = 0..N-1:

    e_{k+1} = A_k e_k + B_k du_k + c_k,
    A_k, B_k = dF/dx, dF/du at (x_ref,k, u_ff,k)   (``problem.jacobians``),
    c_k = F(x_ref,k, u_ff,k) - x_ref,k+1           (the defect),

with e = x - x_ref and u = u_ff + du, so the prediction is the first-order
expansion of exactly the NMPC's discrete map. Cost and constraints are the
NMPC's: sum_k |e_k|_Q^2 + |du_k|_R^2 + |e_N|_P^2 with P the Riccati terminal
weight rotated to the horizon end's reference heading, |u_k| <= torque_limit,
soft state bounds on x_0..x_{N-1} whose slacks cost soft_penalty (slack^2 +
slack), and the soft general constraints (the wheel-speed limit among them).

The QP is sparse (states and inputs are decision variables, stage by stage),
built once and set up once; a step only updates numbers with the sparsity
fixed (``l``, ``u``, the values of the constraint matrix and of the terminal
block of the cost) and warm starts OSQP from the previous solution shifted by
one sample. Variables are scaled so that OSQP's tolerances mean something at
torques of 1e-3 N m:

    du_k = u_scale ds_k,   e_k = D z_k  (D: :func:`state_scale`),   slack = sigma / sqrt(2 soft_penalty).

Everything a step needs from the model and the reference comes from one
CasADi Function call evaluated through ``Function.buffer()``. The data of a
stage depend only on its time t + k dt, so on a step at t_prev + dt the data
of stages 1..N-1 of the previous step are shifted in place and the call
evaluates only the new last stage (and the shifted warm start); on any other
step (the first, after :meth:`LinearMPC.reset`, a jump in time) it evaluates
the whole horizon (a stage Function mapped over the N sample times).

Far from the reference the expansion along it does not hold (a robot
kidnapped 7 m away never came back). A step whose measured state is more
than ``max_state_error`` from the reference, or whose first step's expansion
is more than ``max_linearisation_error`` off the model's own step, is solved
again with its dynamics rows expanded along the model's rollout of the
shifted previous plan from the measured state instead (the real-time
iteration's point of linearisation, single-shooting style):

    x_bar,0 = x,  x_bar,k+1 = F(x_bar,k, u_bar,k),  u_bar: the shifted plan's inputs,
    e_{k+1} = A_k e_k + B_k du_k + c_k,  A_k, B_k at (x_bar,k, u_bar,k),
    c_k = (x_bar,k+1 - x_ref,k+1) - A_k (x_bar,k - x_ref,k) - B_k (u_bar,k - u_ff,k),

in the same variables (deviations from the reference and feedforward), with
the same cost, bounds and sparsity; only numbers change (A's values, the
dynamics rows' bounds, and for that solve the linear cost, since OSQP solves
for the step from the rollout). The following steps linearise along the
rollout of their shifted plan too, until a solution's first step is back in
the reference expansion's region; then they return to the reference. Option
``far_linearisation="reference"`` keeps the expansion along the reference
and flags such steps ``solved-inexact`` instead.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Mapping

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sparse

from models.angles import wrap_angle
from models.integrate import discrete_map

from ..casadi_tools import Buffered
from ..contract import Status
from ..options import Option, OptionTable
from ..problem import TrackingProblem
from .base import Backend, Outcome

if TYPE_CHECKING:  # pragma: no cover
    pass

#: Declared options of :class:`LinearMPC` (targets: the keyword arguments of ``osqp.OSQP.setup``).
OSQP_OPTIONS = OptionTable(
    eps_abs=Option(float, 1e-4, "OSQP's absolute tolerance, in the scaled variables", target="eps_abs"),
    eps_rel=Option(float, 1e-4, "OSQP's relative tolerance", target="eps_rel"),
    max_iter=Option(int, 4000, "ADMM iteration cap (>= 1)", target="max_iter", minimum=1),
    check_termination=Option(int, 5, "check the termination criteria every this many iterations (0: never)",
                             target="check_termination"),
    polish=Option(bool, False, "polish the ADMM solution (an extra active-set solve)", target="polishing"),
    warm_start=Option(bool, True, "warm start from the shifted previous solution", target="warm_starting"),
    adaptive_rho_interval=Option(int, 0, "iterations between adaptations of the ADMM step rho; 0: OSQP's "
                                 "choice (osqp 1.x: 4 x check_termination)", target="adaptive_rho_interval"),
    scaling=Option(int, 2, "Ruiz equilibration passes at set-up and on every matrix update (>= 1)",
                   target="scaling", minimum=1),
    max_linearisation_error=Option(float, 10.0, "largest error of the first step's expansion along the "
                                   "reference against the model's own step from the measured state, in units of "
                                   "the state scale (state_scale), before the state is taken to have left the "
                                   "linearisation's region (see far_linearisation)"),
    max_state_error=Option(float, 300.0, "largest error of the measured state against the reference, in units "
                           "of the state scale, before the linearisation along the reference is taken not to "
                           "hold (diff drive: 0.48 m, 27 m/s; see far_linearisation)"),
    far_linearisation=Option(str, "rollout", "what a step linearises along once the state has left the reference "
                             "expansion's region (max_state_error, max_linearisation_error): 'rollout', the "
                             "model's rollout of the shifted plan from the measured state (the step solved "
                             "again; status solved unless that expansion's own first step is "
                             "max_linearisation_error off; the message says so; the next steps too, until a "
                             "solution is back in the region), or 'reference' (the step flagged "
                             "solved-inexact)", choices=("rollout", "reference")),
)
# scaling: OSQP's default is 10 passes; the QP's variables are scaled here already, and at N = 20 the
# ten passes add about 40 us to every step's matrix update for the same ADMM iteration counts.

_STATUS_NAMES = {int(s): s.name for s in osqp.SolverStatus}
#: Largest torque excess over a bound, as a fraction of it, that is taken as OSQP's round-off (clipped and
#: reported); a larger one is a failure. (1 % failed a step of a robot kidnapped by 0.5 m / 2 rad with an
#: excess of 1.4 %, within OSQP's own tolerance there.)
MAX_BOUND_EXCESS = 0.05
#: The plan of a step whose QP data are not finite: the last plan, shifted (see OSQPBackend.unpack).
_SHIFT_LAST_PLAN = ("shift-last-plan",)
_INFTY = float(osqp.constant("OSQP_INFTY"))


def state_scale(problem: TrackingProblem, samples: float = 10.0) -> np.ndarray:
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
    chosen by measurement on the figure-eight from the offset start (909
    steps, mean ADMM iterations): nominal 7.3 / 7.6 / 12.9 and with
    torque_limit = 1e-3 N m 107 / 31 / 40 for 1 / 10 / 100 samples. With 1 the
    scaled errors of a large transient reach hundreds of units, which slows
    ADMM and loosens OSQP's relative tolerance.
    """
    X0, U0 = (np.asarray(a) for a in problem.horizon_reference(0.0))
    step = discrete_map(problem.model, problem.config.dt, "rk4", 1)
    x, u = ca.SX.sym("x", problem.nx), ca.SX.sym("u", problem.nu)
    B = np.asarray(ca.Function("B", [x, u], [ca.jacobian(step(x, u), u)])(X0[:, 0], U0[:, 0]))
    reach = (np.abs(B) * problem.u_scale).max(axis=1)
    i, j = problem.model.position_indices
    reach[[i, j]] = (np.hypot(B[i], B[j]) * problem.u_scale).max()
    return samples * np.maximum(reach, 1e-9 * max(float(reach.max()), 1e-300))


class OSQPBackend(Backend):
    """The LTV QP of the module docstring, set up once in OSQP and updated in place every step.

    Attributes
    ----------
    scale : ndarray (nx,)
        Units of the state error in the QP (:func:`state_scale`).
    """

    options = OSQP_OPTIONS
    #: OSQP statuses by name (members of osqp.SolverStatus); SOLVED_INEXACT ones only with bounds respected.
    status_map: dict[str, Status] = {
        "OSQP_SOLVED": Status.SOLVED,
        "OSQP_SOLVED_INACCURATE": Status.SOLVED_INEXACT,
        "OSQP_MAX_ITER_REACHED": Status.SOLVED_INEXACT,
        **{name: Status.INFEASIBLE_FALLBACK for name in (
            "OSQP_PRIMAL_INFEASIBLE", "OSQP_PRIMAL_INFEASIBLE_INACCURATE",
            "OSQP_DUAL_INFEASIBLE", "OSQP_DUAL_INFEASIBLE_INACCURATE")},
    }

    def __init__(self, problem: TrackingProblem, values: Mapping[str, Any]) -> None:
        super().__init__(problem, values)
        self.config = problem.config
        self._nx, self._nu = problem.nx, problem.nu
        self._angles = problem.angle_indices
        self.scale = state_scale(problem)
        self._build_layout()
        self._build_data_functions()
        self._build_qp()
        self.reset()

    # ------------------------------------------------------------------ building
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
        # (Measured on the figure-eight: with 1 / soft_penalty, which makes sigma's linear cost 1, the
        # slack's coefficient in its rows falls below OSQP's infeasibility tolerance and OSQP reports
        # feasible QPs as primal infeasible as soon as a slack is needed; with the state's own unit D_i
        # the loop needs about three times more ADMM iterations.)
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
        lo, hi = (ca.fmin(ca.fmax(ca.vertcat(*b), -_INFTY), _INFTY) for b in (lo_parts, hi_parts))  # OSQP's infinity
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
        self._constraint_lin = None
        if self._mc:  # h and its Jacobians at the N points of the shifted plan, scaled to the QP's units
            xs, us_, ts = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("t")
            assert pr.path_constraints is not None  # n_constraints > 0
            h = pr.path_constraints(xs, us_, ts)
            lin = ca.Function("constraint_lin", [xs, us_, ts],
                              [h, ca.densify(ca.mtimes(ca.jacobian(h, xs), ca.diag(ca.DM(D)))),
                               ca.densify(ca.mtimes(ca.jacobian(h, us_), ca.diag(ca.DM(pr.u_scale))))])
            self._constraint_lin = Buffered(lin.map(N + 1))
            # The plan's inputs rolled out twice from the measured state: through the model (where the
            # rows are linearised) and through this step's LTV model (what the QP predicts for them).
            # The rows then constrain the model's trajectory to first order in the QP's deviation from
            # the plan, not the LTV one, which drifts by about a millimetre on a 7 cm detour.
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
        self._Px[-n_term:] = self._tail(0.0, np.zeros(self._nw), np.zeros(self._nrows))[1][nx:]
        P_csc.data[:] = self._Px
        self._n_term = n_term
        self._fixed_P = c.Q_terminal is not None

        self._l, self._u = np.zeros(self._nrows), np.zeros(self._nrows)
        self._l_stage = self._l[nx:].reshape(N, rps)
        self._u_stage = self._u[nx:].reshape(N, rps)
        self.solver_options = {"verbose": False, "adaptive_rho": True,
                               **self.options.solver_options(self.values, "osqp")}
        self._templates = (P_csc, q, A_csc)
        self._setup_osqp()

    def _setup_osqp(self) -> None:
        """(Re)create the OSQP workspace from the QP's templates (after OSQP was given bad numbers)."""
        P_csc, q, A_csc = self._templates
        self.solver = osqp.OSQP()
        self.solver.setup(P_csc, q, A_csc, np.zeros(self._nrows), np.zeros(self._nrows), **self.solver_options)
        self._qp = _OSQPCalls(self.solver)
        self._rho0 = float(self.solver.settings.rho)

    # ------------------------------------------------------------------ stepping
    def reset(self) -> None:
        """Forget the warm start (the next step starts from reference and feedforward, linearised along the
        reference) and OSQP's adapted rho."""
        self.solver.update_settings(rho=self._rho0)
        self._w_prev = np.zeros(self._nw)
        self._y_prev = np.zeros(self._nrows)
        self._t_data: float | None = None
        self._stage = np.zeros((self.config.horizon, self._nstage))
        self._terminal = np.zeros(self._nx + len(self._triu[0]))
        self._X_ref = np.zeros((self.config.horizon + 1, self._nx))
        self._u_ff = np.zeros((self.config.horizon, self._nu))
        self._last_plan = (self._X_ref.copy(), self._u_ff.copy())
        self._rollout_stage = np.zeros_like(self._stage)  # the stage data with the rollout's dynamics rows
        self._along_rollout = False  # the next step linearises along the plan's rollout (far_linearisation)

    def _follows(self, t_prev: float | None, t: float, jitter: float = 1e-9) -> bool:
        """True when ``t`` is one sample after ``t_prev`` (to ``jitter`` seconds)."""
        return t_prev is not None and abs(t - t_prev - self.config.dt) < jitter

    def solve(self, x: np.ndarray, t: float, warm: bool, offset: np.ndarray | None = None) -> Outcome:
        """Update the QP's numbers for (x, t), warm start it and solve it."""
        nx = self._nx
        st = self._stage
        # Stage data are shifted only for exactly the next sample (they are functions of the
        # sample times); the plan is shifted for the next sample up to the skeleton's clock jitter.
        if self._follows(self._t_data, t):
            new, self._terminal, w0, y0 = self._tail(t, self._w_prev, self._y_prev)
            st[:-1] = st[1:]
            st[-1] = new
        else:
            stages, self._terminal = self._window(t)
            st[...] = stages.reshape(st.shape)
            if warm:
                _, _, w0, y0 = self._tail(t, self._w_prev, self._y_prev)
        self._t_data = t
        X_ref = self._X_ref
        X_ref[:-1] = st[:, self._xr_sl]
        X_ref[-1] = self._terminal[:nx]
        angles = self._angles
        X_ref[1:, angles] = X_ref[0, angles] + np.cumsum(st[:, self._dh_sl], axis=0)
        self._u_ff = st[:, self._uff_sl]
        x_al, shift = self.problem.align_angles(x, X_ref[0, angles])
        z0 = (x_al - X_ref[0]) / self.scale

        self._l_stage[...] = st[:, self._lo_sl]
        self._u_stage[...] = st[:, self._hi_sl]
        if offset is not None and self._has_torque:  # bounds on the torque the plant feels, v = u + d
            self._l[self._ds_rows] += offset
            self._u[self._ds_rows] += offset
        self._l[:nx] = self._u[:nx] = z0
        cost0 = 0.0
        if self._ns:
            if self._angle_rows is not None:          # soft angle bounds in the unwrapped branch
                ia = self._angle_row_states
                lift = (X_ref[:-1, ia] - st[:, self._xr_sl.start + ia]) / self.scale[ia]
                self._l[self._angle_rows] -= lift
                self._u[self._angle_rows] -= lift
            # x_0 is measured: its slack is fixed, so its rows are left free and its cost added
            self._l[self._soft_rows0], self._u[self._soft_rows0] = -_INFTY, _INFTY
            x_soft = x_al[self._soft_ij]
            slack0 = np.maximum(0.0, np.maximum(self._soft_lo[self._soft_ij] - x_soft,
                                                x_soft - self._soft_hi[self._soft_ij]))
            cost0 = self.config.soft_penalty * float(np.sum(slack0 ** 2 + slack0))
        self._Ax[self._ax_pos] = st.ravel()[self._ax_src]
        if not self._fixed_P:
            self._Px[-self._n_term:] = self._terminal[nx:]
        finite = bool(np.isfinite(st).all() and np.isfinite(self._terminal).all() and np.isfinite(z0).all())
        if not finite:  # never hand OSQP NaN: its factorisation stays broken for every later step
            self._t_data = None  # the stage data are evaluated afresh next step
            last = _SHIFT_LAST_PLAN  # the fallback: the last plan in absolute terms, shifted by one sample
            return Outcome(Status.FAILED_FALLBACK, 0, "non-finite QP data (reference or feedforward)", math.nan,
                           last, last, shift)
        if not warm or not (np.isfinite(w0).all() and np.isfinite(y0).all()):
            w0, y0 = self._cold_guess()
        w0[:nx] = z0
        guess = (w0, y0)
        if self._along_rollout:  # the last step left the reference linearisation's region
            return self._solve_along_rollout(t, x_al, w0, y0, shift, cost0, None, 0)
        if self._constraint_lin is not None and not self._linearise_constraints(t, w0, x_al, st):
            return Outcome(Status.FAILED_FALLBACK, 0, "non-finite constraint linearisation at the shifted plan",
                           math.nan, guess, guess, shift)
        error = self._qp.update(self._l, self._u, self._Ax, None if self._fixed_P else self._Px)
        if error:
            self._setup_osqp()
            return Outcome(Status.FAILED_FALLBACK, 0, f"OSQP update error {error} (solver set up afresh)", math.nan,
                           guess, guess, shift)
        if self.values["warm_start"]:
            self._qp.warm_start(w0, y0)
        w, y, info = self._qp.solve()
        message = _STATUS_NAMES.get(int(info.status_val), str(info.status))
        if message == "OSQP_SIGINT":  # OSQP caught a Ctrl-C during its solve: hand it back to the caller
            raise KeyboardInterrupt("interrupted inside OSQP's solve")
        status = self._classify(message, w)
        if status.ok:  # divergence checks: the state against the reference, the LTV model's first step
            far_, off_ = self._divergence(x_al, w[self._ds0], X_ref[0], X_ref[1], st[0])
            far, off = float(far_[0]), float(off_[0])
            if not (far <= self.values["max_state_error"] and off <= self.values["max_linearisation_error"]):
                reason = self._outside_reference_region(far, off)
                if self.values["far_linearisation"] == "rollout":
                    return self._solve_along_rollout(t, x_al, w0, y0, shift, cost0, reason, int(info.iter))
                # flagged, not failed: the QP's input is still the best the LTV model offers (a fallback to
                # the shifted plan was measured to keep a robot kidnapped by 0.5 m / 2 rad from returning)
                status = Status.SOLVED_INEXACT
                message = f"{message}, but {reason}"
        elif self.values["far_linearisation"] == "rollout":  # failed along the reference: was the state far?
            reason = self._outside_reference_region(float(np.abs(z0).max()), 0.0)
            if reason is not None:
                reason = f"{reason} (the QP along it: {message})"
                return self._solve_along_rollout(t, x_al, w0, y0, shift, cost0, reason, int(info.iter))
        return Outcome(status, int(info.iter), message, float(info.obj_val) + cost0, (w, y), guess, shift)

    def _outside_reference_region(self, far: float, off: float) -> str | None:
        """Why the expansion along the reference does not hold at this step (None: it holds).

        ``far``: the measured state's distance from the reference; ``off``: the error of the expansion's
        first step against the model's own step (both in units of the state scale, :meth:`_divergence`).
        """
        if not far <= self.values["max_state_error"]:
            return (f"the state is {far:.3g} state-scale units from the reference (max_state_error "
                    f"{self.values['max_state_error']:g}): the linearisation along it does not hold there")
        if not off <= self.values["max_linearisation_error"]:
            return (f"the state has left the linearisation's region: the LTV one-step prediction along the "
                    f"reference is {off:.3g} state-scale units off the model's "
                    f"(max_linearisation_error {self.values['max_linearisation_error']:g})")
        return None

    def _solve_along_rollout(self, t: float, x_al: np.ndarray, w0: np.ndarray, y0: np.ndarray, shift: Any,
                             cost0: float, reason: str | None, spent: int) -> Outcome:
        """The step's QP with its dynamics rows linearised along the rollout of the shifted plan w0.

        Called with the reference data of the step in place (bounds, cost, stage data); only the
        dynamics rows (values of A and right-hand sides), the general rows and the warm start's states
        change (:meth:`_build_rollout_linearisation`). OSQP solves for the step dw from the rollout
        w_bar (w = w_bar + dw: bounds l - A w_bar, u - A w_bar, linear cost q + P w_bar), so that its
        tolerances, relative to the size of its data, are those of the step and not of the state error
        (solved for w itself, a robot 7 m off got torques 15 % beyond their bound). ``reason``: why the
        step left the reference (None: the last step did, and this step's solution decides whether the
        next one returns); ``spent``: ADMM iterations already spent on this step along the reference.
        """
        nx, N = self._nx, self.config.horizon
        st, lin, X_ref = self._stage, self._rollout_stage, self._X_ref
        dynamics, X_bar, Z_bar = self._rollout_linearisation(x_al, w0[self._si].ravel(), X_ref.ravel(),
                                                             self._u_ff.ravel())
        rows = dynamics.reshape(N, -1)  # column-major (rows, N): per stage -A^, -B^, c^
        self._along_rollout = True
        if not np.isfinite(rows).all():  # (the rollout is in them: c^ holds z_bar)
            return Outcome(Status.FAILED_FALLBACK, spent, "non-finite linearisation along the plan's rollout",
                           math.nan, (w0, y0), (w0, y0), shift)
        na, nb = self._a_sl.stop - self._a_sl.start, self._b_sl.stop - self._b_sl.start
        lin[...] = st
        lin[:, self._a_sl] = rows[:, :na]
        lin[:, self._b_sl] = rows[:, na:na + nb]
        c_hat = rows[:, na + nb:]
        lin[:, self._lo_sl.start:self._lo_sl.start + nx] = lin[:, self._hi_sl.start:self._hi_sl.start + nx] = c_hat
        self._l_stage[:, :nx] = self._u_stage[:, :nx] = c_hat
        self._Ax[self._ax_pos] = lin.ravel()[self._ax_src]
        w0[self._xi] = Z_bar.reshape(N + 1, nx)  # the rollout: on the linearised dynamics rows exactly
        guess = (w0, y0)  # the fallback: the shifted plan's inputs, its states from the measurement
        rollout = (X_bar.reshape(N + 1, nx), Z_bar.reshape(N + 1, nx))
        if self._constraint_lin is not None and not self._linearise_constraints(t, w0, x_al, lin, rollout):
            return Outcome(Status.FAILED_FALLBACK, spent, "non-finite constraint linearisation at the plan's "
                           "rollout", math.nan, guess, guess, shift)
        P_tpl, q, A_tpl = self._templates
        A = sparse.csc_matrix((self._Ax, A_tpl.indices, A_tpl.indptr), shape=A_tpl.shape)
        P = sparse.csc_matrix((self._Px, P_tpl.indices, P_tpl.indptr), shape=P_tpl.shape)  # upper triangle
        w_bar = w0.copy()
        Aw, Pw = A @ w_bar, P @ w_bar + P.T @ w_bar - P.diagonal() * w_bar
        l_step = np.where(self._l <= -_INFTY, -_INFTY, self._l - Aw)  # (free rows stay free)
        u_step = np.where(self._u >= _INFTY, _INFTY, self._u - Aw)
        error = self._qp.update(l_step, u_step, self._Ax, None if self._fixed_P else self._Px) or \
            self._qp.update_q(q + Pw)
        if error:
            self._setup_osqp()
            return Outcome(Status.FAILED_FALLBACK, spent, f"OSQP update error {error} (solver set up afresh)",
                           math.nan, guess, guess, shift)
        if self.values["warm_start"]:
            self._qp.warm_start(np.zeros_like(w_bar), y0)
        dw, y, info = self._qp.solve()
        message = _STATUS_NAMES.get(int(info.status_val), str(info.status))
        w, y, iterations, objective = w_bar + dw, y.copy(), spent + int(info.iter), float(info.obj_val)
        self._qp.update_q(q)  # for the next step's QP (along the reference, or setting its own); resets OSQP's info
        if message == "OSQP_SIGINT":
            raise KeyboardInterrupt("interrupted inside OSQP's solve")
        status = self._classify(message, w)
        if not status.ok:
            why = "" if reason is None else f": {reason}"
            return Outcome(status, iterations, f"{message} (linearised along the model's rollout of the shifted "
                           f"plan from the measured state{why})", math.nan, (w, y), guess, shift)
        cost = objective + 0.5 * float(w_bar @ Pw) + float(q @ w_bar) + cost0
        ds0 = w[self._ds0]
        far_, off_ = self._divergence(x_al, ds0, X_ref[0], X_ref[1], st[0])  # the reference's region
        back = self._outside_reference_region(float(far_[0]), float(off_[0]))
        self._along_rollout = back is not None
        if reason is None:
            reason = back or ("the state is back in the reference linearisation's region: the next step "
                              "linearises along the reference")
        message = (f"{message}, linearised along the model's rollout of the shifted plan from the measured "
                   f"state: {reason}")
        own = float(self._divergence(x_al, ds0, X_ref[0], X_ref[1], lin[0])[1][0])  # this QP's expansion
        if not own <= self.values["max_linearisation_error"]:
            status = Status.SOLVED_INEXACT
            message = (f"{message}; but the QP's one-step prediction along the rollout is {own:.3g} state-scale "
                       f"units off the model's (max_linearisation_error {self.values['max_linearisation_error']:g})")
        return Outcome(status, iterations, message, cost, (w, y), guess, shift)

    def _linearise_constraints(self, t: float, w0: np.ndarray, x_al: np.ndarray, stage: np.ndarray,
                               rollout: tuple[np.ndarray, np.ndarray] | None = None) -> bool:
        """The general rows, linearised along the shifted plan w0 (the reference may run through an obstacle).

        The plan's inputs (ds_bar) are rolled out from the measured state through the model (x_bar, where
        h and its Jacobians are taken) and through the QP's LTV model (z_bar; its dynamics rows are
        ``stage``'s). Row:
        J_x D z + J_u u_scale ds - unit e <= -h(x_bar) + J_x D z_bar + J_u u_scale ds_bar: stage k at
        (x_k, u_k, t + k dt) (x_0 is the measurement), and the terminal rows at (x_N, u_{N-1}, t + N dt)
        with the last stage's slacks. ``rollout``: (x_bar, z_bar), (N + 1, nx) each, when they are known
        already (the dynamics rows linearised along that rollout). False when the data are not finite
        (nothing is handed to OSQP).
        """
        N, nx, nu, mc = self.config.horizon, self._nx, self._nu, self._mc
        S = w0[self._si]                                       # (N, nu)
        U = self._u_ff + S * self.problem.u_scale
        if rollout is None:
            X_nl, Z_ltv = self._plan_rollouts(x_al, U.ravel(), w0[:nx], S.ravel(), stage.ravel())
            rollout = X_nl.reshape(N + 1, nx), Z_ltv.reshape(N + 1, nx)  # column-major (nx, N + 1) = (N + 1, nx)
        X, Z = rollout
        last = np.r_[0:N, N - 1]                               # points 0..N-1: the stages; N: the terminal state
        us, ss = U[last], S[last]
        ts = t + self.config.dt * np.arange(N + 1)
        assert self._constraint_lin is not None  # built whenever there are general rows
        h, Jx, Ju = self._constraint_lin(X.ravel(), us.ravel(), ts)  # column-major (nx, N + 1) blocks
        h = h.reshape(N + 1, mc)                               # mapped outputs: column-major blocks
        Jx = Jx.reshape(N + 1, nx, mc).transpose(0, 2, 1)      # (N + 1, mc, nx)
        Ju = Ju.reshape(N + 1, nu, mc).transpose(0, 2, 1)      # (N + 1, mc, nu)
        rhs = -h + np.einsum("kij,kj->ki", Jx, Z) + np.einsum("kij,kj->ki", Ju, ss)
        J = np.concatenate([Jx, Ju], axis=2)
        if not (np.isfinite(rhs).all() and np.isfinite(J).all()):
            return False
        self._Ax[self._jx_pos] = J.ravel()[self._jx_src]
        self._u[self._g_rows] = np.minimum(rhs[:N], _INFTY)
        self._u[self._t_rows] = np.minimum(rhs[N], _INFTY)
        self._u[self._g_rows[0, self._state_rows0]] = _INFTY  # at z_0 (fixed) the rows without u are constants
        return True

    def keep(self, plan: Any) -> None:
        """Store the plan (and its multipliers) to shift on the next step."""
        if plan is _SHIFT_LAST_PLAN:  # deviations from a non-finite reference mean nothing: start cold
            self._w_prev, self._y_prev = np.zeros(self._nw), np.zeros(self._nrows)
            return
        self._w_prev, self._y_prev = plan

    def unpack(self, plan: Any) -> tuple[np.ndarray, np.ndarray]:
        """States and inputs of a plan of the last solve (deviations added to the reference and feedforward)."""
        if plan is _SHIFT_LAST_PLAN:
            x, u = self._last_plan
            self._last_plan = (np.vstack([x[1:], x[-1:]]), np.vstack([u[1:], u[-1:]]))
            return self._last_plan[0].copy(), self._last_plan[1].copy()
        w = plan[0]
        x, u = self._X_ref + w[self._xi] * self.scale, self._u_ff + w[self._si] * self.problem.u_scale
        self._last_plan = (x, u)
        return x.copy(), u.copy()

    def bound_tolerance(self, plan: Any) -> np.ndarray:
        """OSQP's stopping tolerance on the torque rows, in N m (6 % margin for rounding)."""
        return 1.06 * self._scaled_tolerance(plan[0]) * self.problem.u_scale

    def _cold_guess(self) -> tuple[np.ndarray, np.ndarray]:
        """Zero deviation from the reference and the feedforward clipped to the torque bounds; zero multipliers."""
        w = np.zeros(self._nw)
        if self._has_torque:
            rows = self._ds_rows
            w[self._si] = np.clip(0.0, self._l[rows], self._u[rows])
        return w, np.zeros(self._nrows)

    def _classify(self, name: str, w: np.ndarray) -> Status:
        """Shared Status of an OSQP status name and solution (:attr:`status_map`)."""
        status = self.status_map.get(name, Status.FAILED_FALLBACK)
        if status is Status.INFEASIBLE_FALLBACK:
            return status
        if not np.all(np.isfinite(w)):
            return Status.FAILED_FALLBACK
        if status is Status.SOLVED_INEXACT and not self._respects_torque_bounds(w):
            return Status.FAILED_FALLBACK
        return status

    def _scaled_tolerance(self, w: np.ndarray) -> float:
        """OSQP's stopping tolerance on the scaled rows at solution ``w``, at most :data:`MAX_BOUND_EXCESS`.

        OSQP's own is eps_abs + eps_rel max(1, |w|): relative to the largest row, so with a state
        error of thousands of units (a robot metres off the path) it called a torque excess of 600
        times the bound round-off; the cap (in scaled torque units, 5 % of the bound) keeps it round-off.
        """
        o = self.values
        return min(o["eps_abs"] + o["eps_rel"] * max(1.0, float(np.abs(w).max())), MAX_BOUND_EXCESS)

    def _respects_torque_bounds(self, w: np.ndarray) -> bool:
        """Scaled torques inside their bounds to ten times OSQP's tolerance (its 'inaccurate' level)."""
        if not self._has_torque:
            return True
        ds, tol = w[self._si], min(10 * self._scaled_tolerance(w), MAX_BOUND_EXCESS)
        lo, hi = self._l[self._ds_rows], self._u[self._ds_rows]
        return bool(np.all(ds >= lo - tol) and np.all(ds <= hi + tol))


class _OSQPCalls:
    """The per-step OSQP calls: update numbers, warm start, solve.

    Set up goes through the public ``osqp.OSQP`` interface. The per-step calls
    go to the compiled solver object behind it (``OSQP._solver``, osqp 1.x)
    when it is there: the public wrappers spend about 35 us a step in Python
    (clipping bounds, caches for derivatives, building namespaces of the
    results), a quarter of the step's budget. Bounds passed here must
    already lie within +-OSQP_INFTY. Without that object (another osqp
    version), the public methods are used.
    """

    _NEEDED = ("update_data_vec", "update_data_mat", "warm_start", "solve", "info", "solution")

    def __init__(self, solver: osqp.OSQP, direct: bool = True) -> None:
        self.solver = solver
        ext = getattr(solver, "_solver", None)
        self.direct = direct and ext is not None and all(hasattr(ext, n) for n in self._NEEDED)
        self._ext = ext if self.direct else None

    def update(self, l: np.ndarray, u: np.ndarray, Ax: np.ndarray, Px: np.ndarray | None) -> int:
        """New bounds and matrix values (same sparsity); nonzero: OSQP's error code."""
        if self._ext is None:
            if Px is None:
                self.solver.update(l=l, u=u, Ax=Ax)
            else:
                self.solver.update(l=l, u=u, Ax=Ax, Px=Px)
            return 0
        return self._ext.update_data_vec(None, l, u) or self._ext.update_data_mat(Px, None, Ax, None)

    def update_q(self, q: np.ndarray) -> int:
        """A new linear cost term; nonzero: OSQP's error code."""
        if self._ext is None:
            self.solver.update(q=q)
            return 0
        return self._ext.update_data_vec(q, None, None)

    def warm_start(self, x: np.ndarray, y: np.ndarray) -> None:
        """Primal and dual starting point of the next solve."""
        if self._ext is None:
            self.solver.warm_start(x=x, y=y)
        else:
            self._ext.warm_start(x, y)

    def solve(self) -> tuple[np.ndarray, np.ndarray, Any]:
        """Solve; primal x, dual y and OSQP's info (status_val, iter, obj_val, ...)."""
        if self._ext is None:
            res = self.solver.solve(raise_error=False)
            return res.x, res.y, res.info
        self._ext.solve()
        sol = self._ext.solution
        return sol.x, sol.y, self._ext.info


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
