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
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import casadi as ca
import numpy as np

from models.diffdrive import DiffDrive
from models.reference import Reference

from .base import NU, NX, MPCConfig, SolverFailure, Status, StepResult, check_state
from .problem import TWO_PI, TrackingProblem

SOLVERS = ("ipopt", "fatrop", "sqp", "rti")
FAILURE_POLICIES = ("fallback", "raise")

# Typed options per solver: name -> (type, default, help).
SOLVER_OPTIONS: dict[str, dict[str, tuple[type, Any, str]]] = {
    "ipopt": {
        "max_iter": (int, 100, "iteration cap"),
        "tol": (float, 1e-8, "IPOPT's convergence tolerance"),
        "acceptable_tol": (float, 1e-5, "tolerance for 'solved to acceptable level'"),
        "mu_init": (float, 1e-3, "initial barrier parameter (small: warm start)"),
        "warm_start": (bool, True, "warm_start_init_point with the previous multipliers"),
        "jit": (bool, False, "compile the NLP functions with CasADi's JIT (needs a C compiler)"),
    },
    "fatrop": {
        "max_iter": (int, 100, "iteration cap"),
        "tol": (float, 1e-8, "fatrop's convergence tolerance"),
        "mu_init": (float, 1e-3, "initial barrier parameter"),
        "warm_start": (bool, True, "warm start from the previous multipliers"),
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


def validate_options(solver: str, options: Mapping[str, Any] | None) -> dict[str, Any]:
    """Options for ``solver`` with defaults filled in; unknown keys or wrong types raise."""
    if solver not in SOLVERS:
        raise ValueError(f"solver={solver!r}: expected one of {SOLVERS}")
    spec = SOLVER_OPTIONS[solver]
    options = dict(options or {})
    unknown = sorted(set(options) - set(spec))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for solver {solver!r}; allowed: {sorted(spec)}")
    out = {}
    for key, (typ, default, _) in spec.items():
        value = options.get(key, default)
        if typ is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if typ is int and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0):
            raise ValueError(f"option {key!r} of solver {solver!r} must be a non-negative int; got {value!r}")
        if not isinstance(value, typ):
            raise ValueError(f"option {key!r} of solver {solver!r} must be {typ.__name__}; got {value!r}")
        if typ is float and not (np.isfinite(value) and value > 0):
            raise ValueError(f"option {key!r} of solver {solver!r} must be a positive number; got {value!r}")
        out[key] = value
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
        self._soft_lo, self._soft_hi = self._soft_bounds()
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
    def _soft_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        lo = np.full(NX, -np.inf) if c.state_lower is None else np.asarray(c.state_lower)
        hi = np.full(NX, np.inf) if c.state_upper is None else np.asarray(c.state_upper)
        self._soft_idx = [i for i in range(NX) if np.isfinite(lo[i]) or np.isfinite(hi[i])]
        return lo, hi

    def _build_nlp(self) -> None:
        pr, c, lay = self.problem, self.config, self.layout
        N = c.horizon
        w = ca.SX.sym("w", lay.nw)
        x_meas = ca.SX.sym("x_meas", NX)
        X_ref, U_ff = ca.SX.sym("X_ref", NX, N + 1), ca.SX.sym("U_ff", NU, N)
        X = [w[self._xi[k]] for k in range(N + 1)]
        S = [w[self._si[k]] for k in range(N)]
        E = [w[k * lay.stage + NX + NU + np.arange(lay.nslack)] for k in range(N)] if lay.nslack else []

        residuals, g, lbg, ubg, equality = [], [], [], [], []

        def add(expr, lo, hi, eq):
            g.append(expr)
            lbg.extend(np.broadcast_to(lo, expr.shape[0]))
            ubg.extend(np.broadcast_to(hi, expr.shape[0]))
            equality.extend([eq] * expr.shape[0])

        add(X[0] - x_meas, 0.0, 0.0, True)
        slack_cost = 0
        C = ca.DM(pr.wheel_matrix)
        wlim = c.wheel_speed_limit
        for k in range(N):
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
            add(X[k + 1] - pr.F(X[k], pr.u_scale * S[k]), 0.0, 0.0, True)
        if np.isfinite(wlim):
            add(ca.mtimes(C, X[N]), -wlim, wlim, False)
        residuals.append(pr.terminal_residual(X[N], X_ref[:, N]))

        r = ca.vertcat(*residuals)
        self._w, self._p = w, ca.vertcat(x_meas, ca.vec(X_ref), ca.vec(U_ff))
        self._ref_p = ca.vertcat(ca.vec(X_ref), ca.vec(U_ff))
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
        self.cost_function = ca.Function("cost", [w, self._p], [self._f])

    def _build_guess(self) -> None:
        """guess(w_prev, t, cold) -> linearisation point / initial guess (one Function)."""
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
        nlp = {"x": self._w, "p": self._p, "f": self._f, "g": self._g}
        common = {"expand": True, "print_time": False}
        if o.get("jit"):
            common.update({"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"], "verbose": False}})
        if solver == "ipopt":
            ipopt = {"print_level": 0, "max_iter": o["max_iter"], "tol": o["tol"],
                     "acceptable_tol": o["acceptable_tol"], "mu_init": o["mu_init"], "sb": "yes"}
            if o["warm_start"]:
                ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                              "warm_start_mult_bound_push": 1e-9, "warm_start_slack_bound_push": 1e-9})
            self._solver = ca.nlpsol("nmpc", "ipopt", nlp, {**common, "ipopt": ipopt})
        elif solver == "fatrop":
            fat = {"print_level": 0, "max_iter": o["max_iter"], "tol": o["tol"], "mu_init": o["mu_init"]}
            if o["warm_start"]:
                fat.update({"warm_start_init_point": True})
            self._solver = ca.nlpsol("nmpc", "fatrop", nlp, {**common, "structure_detection": "auto",
                                                            "equality": self._equality, "fatrop": fat,
                                                            "debug": False})
        else:  # sqp
            self._solver = ca.nlpsol("nmpc", "sqpmethod", nlp, {
                **common, "qpsol": "qrqp", "max_iter": o["max_iter"], "tol_pr": o["tol"], "tol_du": o["tol"],
                "print_header": False, "print_iteration": False, "print_status": False,
                "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
                "error_on_fail": False})

    def _build_rti(self) -> None:
        """Preparation Function (shift + Gauss-Newton linearisation) and the QP (feedback)."""
        lay = self.layout
        w_prev, t, cold = ca.SX.sym("w_prev", lay.nw), ca.SX.sym("t"), ca.SX.sym("cold")
        X_ref, U_ff = self.problem.horizon_reference(t)
        wbar = self._guess(w_prev, X_ref, U_ff, cold)
        # Jacobians w.r.t. the linearisation point: differentiate at a symbolic point, then substitute.
        wl = ca.SX.sym("w_lin", lay.nw)
        ref = ca.SX.sym("ref", self._ref_p.shape[0])
        r_l = ca.substitute(self._r, ca.vertcat(self._w, self._ref_p), ca.vertcat(wl, ref))
        g_l = ca.substitute(self._g, ca.vertcat(self._w, self._p), ca.vertcat(wl, ca.SX.zeros(NX), ref))
        fs_l = ca.substitute(self._slack_cost, self._w, wl) if self.layout.nslack else ca.SX(0)
        Jr, Jg = ca.jacobian(r_l, wl), ca.jacobian(g_l, wl)
        H = 2 * ca.mtimes(Jr.T, Jr)
        q = 2 * ca.mtimes(Jr.T, r_l)
        if self.layout.nslack:
            Hs, qs = ca.hessian(fs_l, wl)
            H, q = H + Hs, q + qs
        lin = ca.Function("lin", [wl, ref], [H, q, Jg, g_l, ca.sumsqr(r_l) + fs_l])
        Hb, qb, Ab, gb, fb = lin(wbar, ca.vertcat(ca.vec(X_ref), ca.vec(U_ff)))
        # x_meas enters only the first NX rows of g (x_0 - x_meas), i.e. the QP's bounds.
        self._prep = ca.Function("rti_prep", [w_prev, t, cold], [wbar, Hb, qb, Ab, gb, fb],
                                 ["w_prev", "t", "cold"], ["w_lin", "H", "q", "A", "g", "cost_lin"])
        self._H_sp = ca.Function("h", [w_prev, t, cold], [Hb]).sparsity_out(0)
        self._A_sp = ca.Function("a", [w_prev, t, cold], [Ab]).sparsity_out(0)
        qp_name = self.options["qp_solver"]
        qp_opts: dict[str, Any] = {"error_on_fail": False}
        if qp_name == "qrqp":
            qp_opts.update({"print_iter": False, "print_header": False, "max_iter": self.options["max_qp_iter"]})
        elif qp_name == "osqp":
            qp_opts.update({"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True,
                                     "max_iter": self.options["max_qp_iter"]}, "warm_start_primal": True})
        elif qp_name == "hpipm":
            qp_opts.update({"hpipm": {"mode": "speed_abs", "iter_max": self.options["max_qp_iter"]}})
        self._qp = ca.conic("rti_qp", qp_name, {"h": self._H_sp, "a": self._A_sp}, qp_opts)
        if self.options["codegen"]:
            self._prep = compile_function(self._prep)
        self._prep_buf = _Buffered(self._prep)

    # ------------------------------------------------------------------ stepping
    def reset(self) -> None:
        """Forget the warm start (next step starts from reference and feedforward) and failure count."""
        self._w_prev = np.zeros(self.layout.nw)
        self._lam_x = np.zeros(self.layout.nw)
        self._lam_g = np.zeros(self._lbg.size)
        self._t_prev: float | None = None
        self._cold = True
        self._prepared: tuple[float, tuple] | None = None
        self._lam_qp_x = np.zeros(self.layout.nw)
        self._lam_qp_a = np.zeros(self._lbg.size)
        self.failures = 0

    def _is_cold(self, t: float) -> float:
        if self._cold or self._t_prev is None:
            return 1.0
        return 0.0 if abs((t - self._t_prev) - self.config.dt) < 1e-9 + 1e-6 * self.config.dt else 1.0

    def prepare(self, t: float) -> None:
        """RTI preparation phase for time ``t``: shift and linearise before the measurement arrives."""
        if self.solver != "rti":
            raise ValueError("prepare() is the preparation phase of solver='rti'")
        _, t = check_state(np.zeros(NX), t)
        cold = self._is_cold(t)
        outs = self._prep_buf(self._w_prev, t, cold)
        self._prepared = (t, cold, outs)

    def step(self, x: np.ndarray, t: float) -> StepResult:
        """Torques to hold over [t, t + dt) for the measured state ``x``.

        ``x`` may carry its heading in any 2 pi branch; the plan is unwrapped
        against the reference and reported back in the branch of ``x``.
        """
        t_start = time.perf_counter()
        x, t = check_state(x, t)
        if self.solver == "rti":
            phi_ref0 = float(self.problem.reference.flat(t)[2])
        else:
            self._ref_now = tuple(np.asarray(a) for a in self.problem.horizon_reference(t))
            phi_ref0 = float(self._ref_now[0][2, 0])
        x_al, shift = self.problem.align_heading(x, phi_ref0)
        if self.solver == "rti":
            w, iters, message, status, cost = self._rti_step(x_al, t)
        else:
            w, iters, message, status, cost = self._full_step(x_al, t)
        if status.ok:
            self._w_prev, self._t_prev, self._cold = w, t, False
            u_pred = w[self._si] * self.problem.u_scale
            x_pred = w[self._xi].copy()
        else:
            self.failures += 1
            if self.on_failure == "raise":
                raise SolverFailure(f"{self.name} failed at t={t:.4f} s: {message}")
            x_pred, u_pred = self._fallback_plan(t)
            self._cold = True
        x_pred[:, 2] -= shift
        return StepResult(u=u_pred[0].copy(), status=status, solve_time=time.perf_counter() - t_start,
                          iterations=int(iters), x_pred=x_pred, u_pred=u_pred, cost=float(cost), t=t,
                          message=str(message), failures=self.failures)

    def _fallback_plan(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Shifted previous plan when it exists for t, else the feedforward (clipped to the bounds)."""
        pr = self.problem
        X_ref, U_ff = pr.horizon_reference(t)
        w = np.asarray(self._guess(self._w_prev, X_ref, U_ff, self._is_cold(t))).ravel()
        return w[self._xi].copy(), w[self._si] * pr.u_scale

    def _full_step(self, x: np.ndarray, t: float):
        cold = self._is_cold(t)
        X_ref, U_ff = self._ref_now
        w0 = np.asarray(self._guess(self._w_prev, X_ref, U_ff, cold)).ravel()
        w0[:NX] = x
        p = np.r_[x, X_ref.ravel(order="F"), U_ff.ravel(order="F")]
        args = dict(x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg)
        warm = self.options.get("warm_start") and not cold
        if warm:
            args.update(lam_x0=self._lam_x, lam_g0=self._lam_g)
        try:
            sol = self._solver(**args)
        except RuntimeError as err:  # a failing callback, NaN in a function
            return w0, 0, f"exception: {err}", Status.FAILED_FALLBACK, np.nan
        stats = self._solver.stats()
        w = np.asarray(sol["x"]).ravel()
        status = self._classify(stats, w)
        if status.ok:
            self._lam_x, self._lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        return w, stats.get("iter_count", 0), stats.get("return_status", ""), status, float(sol["f"])

    def _classify(self, stats: Mapping[str, Any], w: np.ndarray) -> Status:
        ret = str(stats.get("return_status", ""))
        if "nfeasib" in ret:
            return Status.INFEASIBLE_FALLBACK
        if not np.all(np.isfinite(w)):
            return Status.FAILED_FALLBACK
        if stats.get("success", False):
            return Status.SOLVED
        if ret in ("Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded", "Search_Direction_Becomes_Too_Small",
                   "Maximum_Iterations_Reached", "1", "max_iter") and self._feasible(w):
            return Status.SOLVED_INEXACT
        return Status.FAILED_FALLBACK

    def _feasible(self, w: np.ndarray, tol: float = 1e-6) -> bool:
        s = w[self._si]
        return bool(np.all(np.abs(s) <= self.problem.s_bound + tol))

    def _rti_step(self, x: np.ndarray, t: float):
        if self._prepared is None or self._prepared[0] != t:
            self.prepare(t)
        _, cold, (wbar, H, q, A, g, f_lin) = self._prepared
        self._prepared = None
        lba, uba = self._lbg - g, self._ubg - g
        lba[:NX] = uba[:NX] = x - wbar[:NX]  # x_0 + dx_0 = x_measured
        try:
            sol = self._qp(h=self._H_csc(H), g=q, a=self._A_csc(A), lba=lba, uba=uba,
                           lbx=self._lbw - wbar, ubx=self._ubw - wbar,
                           lam_x0=self._lam_qp_x, lam_a0=self._lam_qp_a)
        except RuntimeError as err:
            return wbar, 0, f"exception: {err}", Status.FAILED_FALLBACK, np.nan
        stats = self._qp.stats()
        dw = np.asarray(sol["x"]).ravel()
        w = wbar + dw
        if stats.get("success", False) and np.all(np.isfinite(w)):
            status = Status.SOLVED
            self._lam_qp_x = _shift_stagewise(np.asarray(sol["lam_x"]).ravel(), self.layout)
            self._lam_qp_a = np.asarray(sol["lam_a"]).ravel()
        else:
            ret = str(stats.get("return_status", ""))
            status = Status.INFEASIBLE_FALLBACK if "nfeas" in ret else Status.FAILED_FALLBACK
        cost = f_lin + float(np.asarray(sol["cost"])) if np.all(np.isfinite(w)) else np.nan
        return w, stats.get("iter_count", 0), stats.get("return_status", ""), status, cost

    def _H_csc(self, H):
        return ca.DM(self._H_sp, H)

    def _A_csc(self, A):
        return ca.DM(self._A_sp, A)


def _shift_stagewise(v: np.ndarray, layout: _Layout) -> np.ndarray:
    """Shift a stage-wise vector by one stage (multipliers of simple bounds)."""
    out = v.copy()
    st = layout.stage
    out[: (layout.N - 1) * st] = v[st: layout.N * st]
    return out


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
        for dst, src in zip(self._args, args):
            dst[...] = src
        self._trigger()
        return tuple(r.copy() for r in self._res)


def cache_dir() -> Path:
    """Folder for compiled code: $WMR_MPC_CACHE, else $XDG_CACHE_HOME/wmr-mpc, else ~/.cache/wmr-mpc."""
    root = os.environ.get("WMR_MPC_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "wmr-mpc")
    return Path(root)


def compile_function(f: ca.Function, flags: tuple[str, ...] = ("-O2", "-march=native")) -> ca.Function:
    """C code of ``f``, compiled once into the cache folder and loaded with ``casadi.external``.

    The cache key is a hash of the Function's serialisation and the flags, so a
    changed problem never loads stale code.
    """
    key = hashlib.sha256((f.serialize() + " ".join(flags)).encode()).hexdigest()[:16]
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    name = f"{f.name()}_{key}"
    lib = folder / f"{name}.so"
    if not lib.exists():
        src = folder / f"{name}.c"
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(f)
        tmp = gen.generate(str(folder) + os.sep)
        tmp_lib = folder / f"{name}.{os.getpid()}.so"
        subprocess.run(["gcc", *flags, "-fPIC", "-shared", str(tmp), "-o", str(tmp_lib), "-lm"],
                       check=True, capture_output=True)
        os.replace(tmp_lib, lib)
        del src
    return ca.external(f.name(), str(lib))
