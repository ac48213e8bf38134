"""Nonlinear MPC in CasADi: multiple shooting over the reduced model.

Decision variables, stage by stage (the order structure-exploiting solvers
need): w = [x_0, s_0, (slack_0), x_1, s_1, ..., x_N], with s = u / u_scale.
Constraints: x_0 = x_measured, the gaps x_{k+1} - F(x_k, u_k) = 0 with the
shared discrete map F, wheel-speed bounds on x_1..x_N, soft state bounds on
x_0..x_{N-1}; |s| <= torque_limit / u_scale as simple bounds. The cost and the
reference come from :class:`mpc.problem.TrackingProblem`.

Solvers (``solver=``):

- ``"ipopt"``: full solve, interior point, exact Hessian;
- ``"fatrop"``: full solve, structure-exploiting interior point;
- ``"sqp"``: full solve, CasADi's sqpmethod with the qrqp QP solver;
- ``"rti"``: real-time iteration: one Gauss-Newton QP per step, linearised at
  the shifted previous solution. :meth:`NonlinearMPC.prepare` (shift and the
  whole linearisation, one CasADi call) can run before the measurement
  arrives; :meth:`NonlinearMPC.step` then only solves the QP (feedback phase).

Warm start: on the first step (and after :meth:`reset`) the reference states
and the feedforward torques; after it the previous solution shifted by one
sample with the feedforward appended at the tail.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import casadi as ca
import numpy as np

from models.diffdrive import DiffDrive
from models.reference import Reference

from .base import NU, NX, MPCConfig, SolverFailure, Status, StepResult, check_state, validate_typed_options
from .problem import TWO_PI, TrackingProblem

SOLVERS = ("ipopt", "fatrop", "sqp", "rti")
FAILURE_POLICIES = ("fallback", "raise")

# Typed options per solver: name -> (type, default, help).
SOLVER_OPTIONS: dict[str, dict[str, tuple[type, Any, str]]] = {
    "ipopt": {
        "max_iter": (int, 100, "iteration cap"),
        "tol": (float, 1e-6, "IPOPT's convergence tolerance"),
        "acceptable_tol": (float, 1e-5, "tolerance for 'solved to acceptable level'"),
        "mu_init": (float, 1e-3, "initial barrier parameter (small: warm start)"),
        "warm_start": (bool, True, "warm_start_init_point with the previous multipliers"),
        "jit": (bool, False, "compile the NLP functions with CasADi's JIT (needs a C compiler)"),
    },
    "fatrop": {
        "max_iter": (int, 100, "iteration cap"),
        "tol": (float, 1e-6, "fatrop's convergence tolerance"),
        "mu_init": (float, 1e-3, "initial barrier parameter"),
        "warm_start": (bool, True, "pass the previous multipliers"),
        "jit": (bool, False, "compile the NLP functions with CasADi's JIT"),
    },
    "sqp": {
        "max_iter": (int, 50, "SQP iteration cap"),
        "tol": (float, 1e-8, "primal and dual tolerance"),
    },
    "rti": {
        "qp_solver": (str, "qrqp", "CasADi conic plugin for the QP: qrqp, osqp, hpipm, daqp"),
        "max_qp_iter": (int, 1000, "iteration cap of the QP solver"),
        "codegen": (bool, False, "compile the preparation Function to C (cached on disk)"),
    },
}
RTI_QP_SOLVERS = ("qrqp", "osqp", "hpipm", "daqp")
#: Solver return statuses that mean "stopped early"; used when the iterate is feasible.
INEXACT_RETURNS = frozenset({"Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded",
                             "Search_Direction_Becomes_Too_Small", "Maximum_Iterations_Reached", "max_iter"})
#: Clock jitter, as a fraction of dt, up to which a step still counts as the next sample (warm start).
WARM_START_JITTER = 0.25
#: Relative excess over the torque bound taken as solver round-off (see NonlinearMPC._honour_bounds).
BOUND_ROUNDOFF = 1e-8
#: KKT tolerance with which an RTI QP counts as solved (scaled variables).
RTI_KKT_TOL = 1e-6


def validate_options(solver: str, options: Mapping[str, Any] | None) -> dict[str, Any]:
    """Options for ``solver`` with defaults filled in; unknown keys or wrong types raise."""
    if solver not in SOLVERS:
        raise ValueError(f"solver={solver!r}: expected one of {SOLVERS}")
    out = validate_typed_options(SOLVER_OPTIONS[solver], options, f"solver {solver!r}")
    if solver == "rti" and out["qp_solver"] not in RTI_QP_SOLVERS:
        raise ValueError(f"option 'qp_solver'={out['qp_solver']!r}: expected one of {RTI_QP_SOLVERS}")
    return out


@dataclass(frozen=True)
class _Layout:
    """Index maps of the stage-wise decision vector."""

    N: int
    nslack: int

    @property
    def stage(self) -> int:
        return NX + NU + self.nslack

    @property
    def nw(self) -> int:
        return self.N * self.stage + NX

    def x_index(self) -> np.ndarray:
        return np.array([[k * self.stage + i for i in range(NX)] for k in range(self.N + 1)])

    def s_index(self) -> np.ndarray:
        return np.array([[k * self.stage + NX + i for i in range(NU)] for k in range(self.N)])


class NonlinearMPC:
    """Nonlinear tracking MPC (multiple shooting, CasADi).

    Parameters
    ----------
    model : DiffDrive
        Controller model, e.g. ``diff_drive(DiffDriveParams())``.
    reference : Reference
        Axle-midpoint path, e.g. ``figure_eight()``.
    config : MPCConfig, optional
    solver : {"ipopt", "fatrop", "sqp", "rti"}
    options : mapping, optional
        Per-solver options, see :data:`SOLVER_OPTIONS`; unknown keys raise.
    on_failure : {"fallback", "raise"}
        On a failed solve: return the next input of the shifted previous plan
        (else the feedforward) with status FAILED_FALLBACK / INFEASIBLE_FALLBACK,
        or raise :class:`SolverFailure`.
    """

    def __init__(
        self,
        model: DiffDrive,
        reference: Reference,
        config: MPCConfig | None = None,
        solver: str = "ipopt",
        options: Mapping[str, Any] | None = None,
        on_failure: str = "fallback",
    ) -> None:
        config = MPCConfig() if config is None else config
        self.options = validate_options(solver, options)
        if on_failure not in FAILURE_POLICIES:
            raise ValueError(f"on_failure={on_failure!r}: expected one of {FAILURE_POLICIES}")
        self.problem = TrackingProblem(model, reference, config)
        self.config, self.solver, self.on_failure = config, solver, on_failure
        self.name = f"nmpc-{solver}"
        pr = self.problem
        self._soft_lo, self._soft_hi, self._soft_idx = pr.soft_lower, pr.soft_upper, pr.soft_indices
        self.layout = _Layout(config.horizon, len(self._soft_idx))
        self._xi, self._si = self.layout.x_index(), self.layout.s_index()
        self._build_nlp()
        self._build_guess()
        if solver == "rti":
            self._build_rti()
        else:
            self._build_full_solver()
        self.reset()

    # ------------------------------------------------------------------ building
    def _build_nlp(self) -> None:
        pr, c, lay = self.problem, self.config, self.layout
        N = c.horizon
        w = ca.SX.sym("w", lay.nw)
        X_ref, U_ff = ca.SX.sym("X_ref", NX, N + 1), ca.SX.sym("U_ff", NU, N)
        t = ca.SX.sym("t")
        X = [w[self._xi[k]] for k in range(N + 1)]
        S = [w[self._si[k]] for k in range(N)]
        E = [w[k * lay.stage + NX + NU + np.arange(lay.nslack)] for k in range(N)] if lay.nslack else []

        residuals, g, lbg, ubg, equality = [], [], [], [], []

        def add(expr, lo, hi, eq):
            g.append(expr)
            lbg.extend(np.broadcast_to(lo, expr.shape[0]))
            ubg.extend(np.broadcast_to(hi, expr.shape[0]))
            equality.extend([eq] * expr.shape[0])

        # Row order, stage by stage: gap_k, then the path constraints of stage k
        # (the layout hpipm and fatrop detect). x_0 is fixed through its bounds.
        slack_cost = 0
        C = ca.DM(pr.wheel_matrix)
        wlim = c.wheel_speed_limit
        for k in range(N):
            add(X[k + 1] - pr.F(X[k], pr.u_scale * S[k]), 0.0, 0.0, True)
            if k > 0 and np.isfinite(wlim):
                add(ca.mtimes(C, X[k]), -wlim, wlim, False)
            if lay.nslack:
                for j, i in enumerate(self._soft_idx):
                    if np.isfinite(self._soft_lo[i]):
                        add(X[k][i] + E[k][j], self._soft_lo[i], np.inf, False)
                    if np.isfinite(self._soft_hi[i]):
                        add(X[k][i] - E[k][j], -np.inf, self._soft_hi[i], False)
                slack_cost += c.soft_penalty * (ca.sumsqr(E[k]) + ca.sum1(E[k]))
            residuals.append(pr.stage_residual(X[k], S[k], X_ref[:, k], U_ff[:, k]))
        if np.isfinite(wlim):
            add(ca.mtimes(C, X[N]), -wlim, wlim, False)
        residuals.append(pr.terminal_residual(X[N], X_ref[:, N], t + N * c.dt))

        r = ca.vertcat(*residuals)
        self._w, self._p = w, ca.vertcat(ca.vec(X_ref), ca.vec(U_ff), t)
        self._r, self._g = r, ca.vertcat(*g)
        self._slack_cost = slack_cost
        self._f = ca.sumsqr(r) + slack_cost
        self._lbg, self._ubg = np.array(lbg, float), np.array(ubg, float)
        self._equality = equality
        lbw, ubw = np.full(lay.nw, -np.inf), np.full(lay.nw, np.inf)
        lbw[self._si.ravel()], ubw[self._si.ravel()] = -pr.s_bound, pr.s_bound
        for k in range(N):
            lbw[k * lay.stage + NX + NU + np.arange(lay.nslack)] = 0.0
        self._lbw, self._ubw = lbw, ubw
        self._g_function = ca.Function("constraints", [w, self._p], [self._g])

    def _build_guess(self) -> None:
        """guess(w_prev, X_ref, U_ff, cold) -> initial guess / linearisation point (one Function).

        cold = 1: the reference states and the feedforward (inside the bounds); cold = 0: the
        previous solution shifted by one sample, the feedforward appended, the heading moved
        into the branch of the new reference.
        """
        pr, lay, N = self.problem, self.layout, self.config.horizon
        w_prev, cold = ca.SX.sym("w_prev", lay.nw), ca.SX.sym("cold")
        X_ref, U_ff = ca.SX.sym("X_ref", NX, N + 1), ca.SX.sym("U_ff", NU, N)
        s_ff = ca.fmin(ca.fmax(U_ff / pr.u_scale, -pr.s_bound), pr.s_bound)  # guess inside the bounds
        Xp = [w_prev[self._xi[k]] for k in range(N + 1)]
        Sp = [w_prev[self._si[k]] for k in range(N)]
        X_shift = Xp[1:] + [pr.F(Xp[N], pr.u_scale * s_ff[:, N - 1])]
        S_shift = Sp[1:] + [s_ff[:, N - 1]]
        branch = TWO_PI * ca.floor((X_ref[2, 0] - X_shift[0][2]) / TWO_PI + 0.5)
        parts = []
        for k in range(N + 1):
            xs = X_shift[k] + ca.vertcat(0, 0, branch, 0, 0)
            parts.append(ca.if_else(cold, X_ref[:, k], xs))
            if k < N:
                parts.append(ca.if_else(cold, s_ff[:, k], S_shift[k]))
                if lay.nslack:
                    parts.append(ca.SX.zeros(lay.nslack))
        self._guess = ca.Function("guess", [w_prev, X_ref, U_ff, cold], [ca.vertcat(*parts)])

    def _build_full_solver(self) -> None:
        o, solver = self.options, self.solver
        # Reference, parameters and initial guess of a step in one Function call.
        w_prev, t, cold = ca.SX.sym("w_prev", self.layout.nw), ca.SX.sym("t"), ca.SX.sym("cold")
        X_ref, U_ff = self.problem.horizon_reference(t)
        self._full_prep = ca.Function(
            "full_prep", [w_prev, t, cold],
            [ca.vertcat(ca.vec(X_ref), ca.vec(U_ff), t), self._guess(w_prev, X_ref, U_ff, cold), X_ref[2, 0]],
            ["w_prev", "t", "cold"], ["p", "w0", "phi_ref0"])
        self._full_prep_buf = _Buffered(self._full_prep)
        self._zero_x, self._zero_g = np.zeros(self.layout.nw), np.zeros(self._lbg.size)
        nlp = {"x": self._w, "p": self._p, "f": self._f, "g": self._g}
        common = {"expand": True, "print_time": False}
        if o.get("jit"):
            common.update({"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"], "verbose": False}})
        if solver == "ipopt":
            ipopt = {"print_level": 0, "max_iter": o["max_iter"], "tol": o["tol"],
                     "acceptable_tol": o["acceptable_tol"], "mu_init": o["mu_init"], "sb": "yes",
                     "bound_relax_factor": 0.0}  # bounds (torque, slack >= 0) hold exactly
            if o["warm_start"]:
                ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                              "warm_start_mult_bound_push": 1e-9, "warm_start_slack_bound_push": 1e-9})
            self._solver = ca.nlpsol("nmpc", "ipopt", nlp, {**common, "ipopt": ipopt})
        elif solver == "fatrop":
            fat = {"print_level": 0, "max_iter": o["max_iter"], "tol": o["tol"], "mu_init": o["mu_init"]}
            self._solver = ca.nlpsol("nmpc", "fatrop", nlp, {**common, "structure_detection": "auto",
                                                            "equality": self._equality, "fatrop": fat,
                                                            "debug": False})
        else:  # sqp
            self._solver = ca.nlpsol("nmpc", "sqpmethod", nlp, {
                **common, "qpsol": "qrqp", "max_iter": o["max_iter"], "tol_pr": o["tol"], "tol_du": o["tol"],
                "print_header": False, "print_iteration": False, "print_status": False,
                "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
                "error_on_fail": False})
        self._solver_buf = _Buffered(self._solver)
        self._solver_in = [self._solver.name_in(i) for i in range(self._solver.n_in())]
        self._solver_out = [self._solver.name_out(i) for i in range(self._solver.n_out())]

    def _build_rti(self) -> None:
        """Preparation Function (shift + Gauss-Newton linearisation) and feedback Function (the QP).

        QP in dw = w - w_lin:  min 1/2 dw' H dw + q' dw  s.t.  lbg <= g(w_lin) + J_g dw <= ubg,
        lbw <= w_lin + dw <= ubw, with H = 2 J_r' J_r (Gauss-Newton, exact for the
        least-squares cost) plus the slack penalty. The measured state enters only
        the bounds of dx_0, so everything but the QP is prepared before it arrives.
        """
        lay = self.layout
        w_prev, t, cold = ca.SX.sym("w_prev", lay.nw), ca.SX.sym("t"), ca.SX.sym("cold")
        X_ref, U_ff = self.problem.horizon_reference(t)
        wbar = self._guess(w_prev, X_ref, U_ff, cold)
        wl = ca.SX.sym("w_lin", lay.nw)
        ref = ca.SX.sym("ref", self._p.shape[0])
        r_l = ca.substitute(self._r, ca.vertcat(self._w, self._p), ca.vertcat(wl, ref))
        g_l = ca.substitute(self._g, ca.vertcat(self._w, self._p), ca.vertcat(wl, ref))
        fs_l = ca.substitute(self._slack_cost, self._w, wl) if self.layout.nslack else ca.SX(0)
        Jr, Jg = ca.jacobian(r_l, wl), ca.jacobian(g_l, wl)
        H = 2 * ca.mtimes(Jr.T, Jr)
        q = 2 * ca.mtimes(Jr.T, r_l)
        if self.layout.nslack:
            Hs, qs = ca.hessian(fs_l, wl)
            H, q = H + Hs, q + qs
        lin = ca.Function("lin", [wl, ref], [H, q, Jg, g_l, ca.sumsqr(r_l) + fs_l])
        Hb, qb, Ab, gb, fb = lin(wbar, ca.vertcat(ca.vec(X_ref), ca.vec(U_ff), t))
        phi_ref0 = X_ref[2, 0]
        # With no state constraints the only inequalities are the input bounds: the
        # equality-constrained QP is solved by a Riccati recursion in the preparation
        # phase, as dw = M e0 + m in the error e0 = x_measured - x_lin,0. When that
        # solution satisfies the bounds it is the QP's optimum (convex QP); else the
        # feedback phase falls back to the general QP solver.
        self._riccati = not self.layout.nslack and not np.isfinite(self.config.wheel_speed_limit)
        gains = self._riccati_gains(Hb, qb, Ab, gb) if self._riccati else ca.SX.zeros(1)
        self._prep = ca.Function("rti_prep", [w_prev, t, cold], [wbar, Hb, qb, Ab, gb, fb, phi_ref0, gains],
                                 ["w_prev", "t", "cold"],
                                 ["w_lin", "H", "q", "A", "g", "cost_lin", "phi_ref0", "gains"])
        self._H_sp, self._A_sp = Hb.sparsity(), Ab.sparsity()

        qp_name = self.options["qp_solver"]
        qp_opts: dict[str, Any] = {"error_on_fail": False}
        if qp_name == "qrqp":
            qp_opts.update({"print_iter": False, "print_header": False, "max_iter": self.options["max_qp_iter"]})
        elif qp_name == "osqp":
            qp_opts.update({"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True,
                                     "max_iter": self.options["max_qp_iter"]}, "warm_start_primal": True})
        elif qp_name == "hpipm":
            qp_opts.update({"hpipm": {"mode": "balance", "iter_max": self.options["max_qp_iter"]}})
        self._qp = ca.conic("rti_qp", qp_name, {"h": self._H_sp, "a": self._A_sp}, qp_opts)

        # Feedback: bounds from the measurement, the QP, and the new iterate, in one MX Function.
        m_w = ca.MX.sym("w_lin", lay.nw)
        m_H, m_A = ca.MX.sym("H", self._H_sp), ca.MX.sym("A", self._A_sp)
        m_q, m_g = ca.MX.sym("q", lay.nw), ca.MX.sym("g", self._lbg.size)
        m_x = ca.MX.sym("x_meas", NX)
        lbw, ubw = ca.MX(ca.DM(self._lbw)), ca.MX(ca.DM(self._ubw))
        lo = ca.vertcat(m_x - m_w[:NX], (lbw - m_w)[NX:])
        hi = ca.vertcat(m_x - m_w[:NX], (ubw - m_w)[NX:])
        lba, uba = ca.DM(self._lbg) - m_g, ca.DM(self._ubg) - m_g
        # No dual warm start: qrqp embedded in a Function failed with shifted multipliers in
        # tests (it succeeds with the same multipliers called directly); cold duals are robust.
        sol = self._qp(h=m_H, g=m_q, a=m_A, lba=lba, uba=uba, lbx=lo, ubx=hi)
        # The QP's own stats are not reachable from inside a Function: check its KKT conditions here.
        dw, Adw = sol["x"], ca.mtimes(m_A, sol["x"])
        primal = ca.mmax(ca.vertcat(ca.fmax(0, lba - Adw), ca.fmax(0, Adw - uba),
                                    ca.fmax(0, lo - dw), ca.fmax(0, dw - hi)))
        dual = ca.norm_inf(ca.mtimes(m_H, dw) + m_q + ca.mtimes(m_A.T, sol["lam_a"]) + sol["lam_x"])
        self._feedback = ca.Function(
            "rti_feedback", [m_w, m_H, m_q, m_A, m_g, m_x],
            [m_w + dw, sol["cost"], primal, dual],
            ["w_lin", "H", "q", "A", "g", "x_meas"],
            ["w", "cost", "primal_residual", "dual_residual"])
        self._sweep = self._build_sweep() if self._riccati else None
        # A step that was not prepared beforehand: preparation, heading alignment and
        # sweep in one call (one pass of CasADi's virtual machine, no Python in between).
        self._whole = None
        if self._riccati:
            x_meas = ca.SX.sym("x_meas", NX)
            outs = self._prep(w_prev, t, cold)
            shift = TWO_PI * ca.floor((outs[6] - x_meas[2]) / TWO_PI + 0.5)
            x_al = x_meas + ca.vertcat(0, 0, shift, 0, 0)
            w, s_max, cost = self._sweep(outs[7], x_al, outs[0], outs[1], outs[2], outs[5])
            self._whole = ca.Function("rti_step", [w_prev, t, cold, x_meas], [*outs, x_al, w, s_max, cost])
        if self.options["codegen"]:
            self._prep = compile_function(self._prep)
            self._sweep = compile_function(self._sweep) if self._riccati else None
            self._whole = compile_function(self._whole) if self._riccati else None
        self._prep_buf = _Buffered(self._prep)
        self._feedback_buf = _Buffered(self._feedback)
        self._sweep_buf = _Buffered(self._sweep) if self._riccati else None
        self._whole_buf = _Buffered(self._whole) if self._riccati else None

    def _riccati_gains(self, H: ca.SX, q: ca.SX, A: ca.SX, g: ca.SX) -> ca.SX:
        """Riccati recursion for the equality-constrained RTI QP: per stage (K, k, A, B, c), flattened.

        The feedback is du_k = K_k dx_k + k_k along dx_{k+1} = A_k dx_k + B_k du_k + c_k.

        The stage blocks are sliced out of the same H, q, J_g and g(w_lin) that the
        general QP receives. Gap rows k: x_{k+1} - F(x_k, u_k), so
        dx_{k+1} = A_k dx_k + B_k du_k + c_k with A_k = -dg/dx_k, B_k = -dg/du_k, c_k = -g_k.
        """
        N = self.config.horizon
        xi, si = self._xi, self._si
        rows = [np.arange(k * NX, (k + 1) * NX) for k in range(N)]
        Ak = [-A[rows[k], xi[k]] for k in range(N)]
        Bk = [-A[rows[k], si[k]] for k in range(N)]
        ck = [-g[rows[k]] for k in range(N)]
        P, p = H[xi[N], xi[N]], q[xi[N]]
        gains = [None] * N
        for k in reversed(range(N)):
            PA, PB = ca.mtimes(P, Ak[k]), ca.mtimes(P, Bk[k])  # shared products
            Pc_p = ca.mtimes(P, ck[k]) + p
            Qxx = H[xi[k], xi[k]] + ca.mtimes(Ak[k].T, PA)
            Quu = H[si[k], si[k]] + ca.mtimes(Bk[k].T, PB)
            Qux = H[si[k], xi[k]] + ca.mtimes(Bk[k].T, PA)
            qx = q[xi[k]] + ca.mtimes(Ak[k].T, Pc_p)
            qu = q[si[k]] + ca.mtimes(Bk[k].T, Pc_p)
            sol = ca.mtimes(_inv_small(Quu), ca.horzcat(Qux, qu))
            K, kff = -sol[:, :NX], -sol[:, NX]
            gains[k] = (K, kff)
            P = _symmetric_from_upper(Qxx + ca.mtimes(Qux.T, K))
            p = qx + ca.mtimes(Qux.T, kff)
        return ca.densify(ca.vertcat(*[ca.vertcat(ca.vec(ca.densify(gains[k][0])), ca.densify(gains[k][1]),
                                                  ca.vec(ca.densify(Ak[k])), ca.vec(ca.densify(Bk[k])),
                                                  ca.densify(ck[k])) for k in range(N)]))

    def _build_sweep(self) -> ca.Function:
        """Feedback phase of the Riccati path: forward sweep from the measured state.

        ``(gains, x_meas, w_lin, H, q, cost_lin) -> (w, max |s|, cost)``.
        """
        N, lay = self.config.horizon, self.layout
        per = NU * NX + NU + NX * NX + NX * NU + NX
        G, x_meas = ca.SX.sym("gains", per * N), ca.SX.sym("x_meas", NX)
        wl, q, f_lin = ca.SX.sym("w_lin", lay.nw), ca.SX.sym("q", lay.nw), ca.SX.sym("cost_lin")
        H = ca.SX.sym("H", self._H_sp)
        dx = x_meas - wl[:NX]
        dw = [None] * lay.nw
        for k in range(N):
            o = k * per
            K = ca.reshape(G[o:o + NU * NX], NU, NX)
            o += NU * NX
            kff = G[o:o + NU]
            o += NU
            A = ca.reshape(G[o:o + NX * NX], NX, NX)
            o += NX * NX
            B = ca.reshape(G[o:o + NX * NU], NX, NU)
            o += NX * NU
            c = G[o:o + NX]
            du = ca.mtimes(K, dx) + kff
            for j, i in enumerate(self._xi[k]):
                dw[i] = dx[j]
            for j, i in enumerate(self._si[k]):
                dw[i] = du[j]
            dx = ca.mtimes(A, dx) + ca.mtimes(B, du) + c
        for j, i in enumerate(self._xi[N]):
            dw[i] = dx[j]
        dw = ca.vertcat(*dw)
        w = wl + dw
        s_max = ca.mmax(ca.fabs(w[self._si.ravel()]))
        cost = f_lin + 0.5 * ca.mtimes([dw.T, H, dw]) + ca.dot(q, dw)
        return ca.Function("rti_sweep", [G, x_meas, wl, H, q, f_lin], [w, s_max, cost],
                           ["gains", "x_meas", "w_lin", "H", "q", "cost_lin"], ["w", "s_max", "cost"])

    # ------------------------------------------------------------------ stepping
    def reset(self) -> None:
        """Forget the warm start (next step starts from reference and feedforward) and failure count."""
        self._w_prev = np.zeros(self.layout.nw)
        self._lam_x = np.zeros(self.layout.nw)
        self._lam_g = np.zeros(self._lbg.size)
        self._t_prev: float | None = None
        self._cold = True
        self._prepared: tuple[float, tuple] | None = None
        self.failures = 0

    def _is_cold(self, t: float) -> float:
        """0 when ``t`` is one sample after the stored plan (to a quarter sample of clock jitter), else 1.

        The reference is always evaluated at ``t`` itself; only the guess is shifted.
        """
        if self._cold or self._t_prev is None:
            return 1.0
        return 0.0 if abs((t - self._t_prev) - self.config.dt) < WARM_START_JITTER * self.config.dt else 1.0

    def prepare(self, t: float) -> None:
        """RTI preparation phase for time ``t``: shift and linearise before the measurement arrives."""
        if self.solver != "rti":
            raise ValueError("prepare() is the preparation phase of solver='rti'")
        _, t = check_state(np.zeros(NX), t)
        self._prepare(t)

    def _prepare(self, t: float) -> None:
        cold = self._is_cold(t)
        self._prepared = (t, cold, self._prep_buf(self._w_prev, t, cold))

    def step(self, x: np.ndarray, t: float) -> StepResult:
        """Torques to hold over [t, t + dt) for the measured state ``x``.

        ``x`` may carry its heading in any 2 pi branch; the plan is unwrapped
        against the reference and reported back in the branch of ``x``.
        """
        t_start = time.perf_counter()
        x, t = check_state(x, t)
        swept = None
        if self.solver == "rti":
            if self._whole is not None and (self._prepared is None or self._prepared[0] != t):
                cold = self._is_cold(t)
                outs = self._whole_buf(self._w_prev, t, cold, x)
                self._prepared, x_al, swept = (t, cold, outs[:8]), outs[8], outs[9:]
                shift = float(x_al[2] - x[2])
            else:
                if self._prepared is None or self._prepared[0] != t:
                    self._prepare(t)
                x_al, shift = self.problem.align_heading(x, float(self._prepared[2][6][0]))
            w, iters, message, status, cost = self._rti_step(x_al, swept)
        else:
            cold = self._is_cold(t)
            p, w0, phi = self._full_prep_buf(self._w_prev, t, cold)
            x_al, shift = self.problem.align_heading(x, float(phi[0]))
            w, iters, message, status, cost = self._full_step(x_al, p, w0.copy(), cold)
        if status.ok:
            w, status, message = self._honour_bounds(w, status, message)
        if status.ok:
            self._w_prev, self._t_prev, self._cold = w, t, False
            u_pred = w[self._si] * self.problem.u_scale
            x_pred = w[self._xi].copy()
        else:
            self.failures += 1
            if self.on_failure == "raise":
                raise SolverFailure(f"{self.name} failed at t={t:.4f} s: {message}")
            # w is the guess: the shifted previous plan, or reference and feedforward when cold.
            # It becomes the stored plan, so consecutive failures keep walking along the last
            # good plan (its tail is the feedforward) instead of dropping to a cold start.
            x_pred, u_pred = w[self._xi].copy(), w[self._si] * self.problem.u_scale
            self._w_prev, self._t_prev = w, t
        x_pred[:, 2] -= shift
        return StepResult(u=u_pred[0].copy(), status=status, solve_time=time.perf_counter() - t_start,
                          iterations=int(iters), x_pred=x_pred, u_pred=u_pred, cost=float(cost), t=t,
                          message=str(message), failures=self.failures)

    def _full_step(self, x: np.ndarray, p: np.ndarray, w0: np.ndarray, cold: float):
        """One full solve from guess ``w0``; returns (w, iterations, message, status, cost)."""
        w0[:NX] = x
        lbw, ubw = self._lbw.copy(), self._ubw.copy()
        lbw[:NX] = ubw[:NX] = x
        warm = self.options.get("warm_start") and not cold
        lam_x, lam_g = (self._lam_x, self._lam_g) if warm else (self._zero_x, self._zero_g)
        args = {"x0": w0, "p": p, "lbx": lbw, "ubx": ubw, "lbg": self._lbg, "ubg": self._ubg,
                "lam_x0": lam_x, "lam_g0": lam_g}
        try:
            out = dict(zip(self._solver_out, self._solver_buf(*(args[n] for n in self._solver_in))))
            stats = self._solver_buf.stats()
        except RuntimeError as err:  # a failing callback, NaN in a function
            return w0, 0, f"exception: {err}", Status.FAILED_FALLBACK, np.nan
        w = out["x"].copy()
        status = self._classify(stats, w, p, x)
        iters, message = stats.get("iter_count", 0), stats.get("return_status", "")
        if not status.ok:
            return w0, iters, message, status, np.nan
        self._lam_x, self._lam_g = out["lam_x"].copy(), out["lam_g"].copy()
        return w, iters, message, status, float(out["f"][0])

    def _honour_bounds(self, w: np.ndarray, status: Status, message: str) -> tuple[np.ndarray, Status, str]:
        """Inputs beyond the torque bound by solver round-off (<= 1e-8 relative) are put on the bound,
        and the message says so (as IPOPT's honor_original_bounds does); larger excesses are failures."""
        bound = self.problem.s_bound
        excess = float(np.abs(w[self._si]).max()) - bound
        if excess <= 0:
            return w, status, message
        excess_nm = excess * self.problem.u_scale
        if excess <= BOUND_ROUNDOFF * bound:
            w = w.copy()
            w[self._si] = np.clip(w[self._si], -bound, bound)
            return w, status, f"{message}; inputs within {excess_nm:.1e} N m of the bound put on it"
        return w, Status.FAILED_FALLBACK, f"{message}; inputs exceed the bound by {excess_nm:.3g} N m"

    def _classify(self, stats: Mapping[str, Any], w: np.ndarray, p: np.ndarray, x: np.ndarray) -> Status:
        ret = str(stats.get("return_status", ""))
        if "nfeasib" in ret:
            return Status.INFEASIBLE_FALLBACK
        if not np.all(np.isfinite(w)):
            return Status.FAILED_FALLBACK
        if ret in ("Solve_Succeeded", "0") or (
                stats.get("success", False) and ret not in INEXACT_RETURNS):
            return Status.SOLVED
        if ret in INEXACT_RETURNS and self._feasible(w, p, x):
            return Status.SOLVED_INEXACT
        return Status.FAILED_FALLBACK

    def _feasible(self, w: np.ndarray, p: np.ndarray, x: np.ndarray, tol: float = 1e-6) -> bool:
        """Input bounds, x_0 = x and every constraint (gaps, path) hold to ``tol``."""
        if np.any(np.abs(w[self._si]) > self.problem.s_bound) or np.abs(w[:NX] - x).max() > tol:
            return False
        g = np.asarray(self._g_function(w, p)).ravel()
        return bool(np.all(g >= self._lbg - tol) and np.all(g <= self._ubg + tol))

    def _rti_step(self, x: np.ndarray, swept: tuple | None):
        """Feedback phase: the Riccati sweep (``swept``: already done) or the general QP."""
        _, cold, (wbar, H, q, A, g, f_lin, _phi, gains) = self._prepared
        self._prepared = None
        if self._riccati:
            w, s_max, cost = self._sweep_buf(gains, x, wbar, H, q, f_lin) if swept is None else swept
            if s_max[0] <= self.problem.s_bound and np.isfinite(cost[0]):  # NaN fails both
                return w.copy(), 1, "Riccati solution, input bounds inactive", Status.SOLVED, float(cost[0])
        w, cost, primal, dual = self._feedback_buf(wbar, H, q, A, g, x)
        finite = bool(np.all(np.isfinite(w)) and np.isfinite(primal[0]) and np.isfinite(dual[0]))
        tol = RTI_KKT_TOL * (1.0 + float(np.abs(q).max()))
        message = f"QP KKT residuals: primal {primal[0]:.2e}, dual {dual[0]:.2e}"
        # The embedded QP cannot certify infeasibility to us, so a failed KKT check is a failure.
        status = Status.SOLVED if finite and primal[0] <= RTI_KKT_TOL and dual[0] <= tol else Status.FAILED_FALLBACK
        if not status.ok:
            return wbar.copy(), 1, message, status, np.nan
        return w.copy(), 1, message, status, float(f_lin[0] + cost[0])


def _symmetric_from_upper(M: ca.SX) -> ca.SX:
    """The symmetric matrix with the upper triangle of ``M`` (removes round-off asymmetry, no arithmetic)."""
    n = M.shape[0]
    return ca.vertcat(*[ca.horzcat(*[M[min(i, j), max(i, j)] for j in range(n)]) for i in range(n)])


def _inv_small(A: ca.SX) -> ca.SX:
    """Explicit inverse of a symbolic 1 x 1 or 2 x 2 matrix (cheaper than a symbolic QR)."""
    if A.shape == (1, 1):
        return 1 / A
    if A.shape == (2, 2):
        det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
        return ca.vertcat(ca.horzcat(A[1, 1], -A[0, 1]), ca.horzcat(-A[1, 0], A[0, 0])) / det
    return ca.inv(A)


class _Buffered:
    """Evaluate a CasADi Function through ``Function.buffer()`` (no copies, ~0.1 us overhead)."""

    def __init__(self, f: ca.Function) -> None:
        self.f = f
        self._buf, self._trigger = f.buffer()
        self._args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self, *args) -> tuple[np.ndarray, ...]:
        """Outputs as views of the buffers: valid until the next call (copy what you keep)."""
        for dst, src in zip(self._args, args):
            dst[...] = src
        self._trigger()
        return tuple(self._res)

    def stats(self) -> dict:
        """Statistics of the last buffered call (``Function.stats`` does not see buffered calls)."""
        return self._buf.stats()


def cache_dir() -> Path:
    """Folder for compiled code: $WMR_MPC_CACHE, else $XDG_CACHE_HOME/wmr-mpc, else ~/.cache/wmr-mpc."""
    root = os.environ.get("WMR_MPC_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "wmr-mpc")
    return Path(root)


def compile_function(f: ca.Function, flags: tuple[str, ...] = ("-O2",)) -> ca.Function:
    """C code of ``f``, compiled once into the cache folder and loaded with ``casadi.external``.

    The cache key is a hash of the Function's serialisation, the flags and the
    machine's architecture, so a changed problem never loads stale code. The
    flags are portable (no ``-march=native``): a shared cache cannot hand a
    machine code for another CPU.
    """
    key = hashlib.sha256((f.serialize() + " ".join(flags) + platform.machine()).encode()).hexdigest()[:16]
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    name = f"{f.name()}_{key}"
    lib = folder / f"{name}.so"
    if not lib.exists():
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(f)
        tmp = gen.generate(str(folder) + os.sep)
        tmp_lib = folder / f"{name}.{os.getpid()}.so"
        try:
            subprocess.run(["gcc", *flags, "-fPIC", "-shared", str(tmp), "-o", str(tmp_lib), "-lm"],
                           check=True, capture_output=True)
        except (OSError, subprocess.CalledProcessError) as err:
            detail = getattr(err, "stderr", b"") or b""
            raise RuntimeError(f"codegen=True needs a working C compiler (gcc) to build {tmp}: {err} "
                               f"{detail.decode(errors='replace')[:500]}") from err
        os.replace(tmp_lib, lib)
    return ca.external(f.name(), str(lib))
