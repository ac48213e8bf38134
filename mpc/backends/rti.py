"""The real-time iteration backend: one Gauss-Newton QP per step, linearised at the shifted previous plan.

Preparation (before the measurement): shift the previous plan, linearise the
NLP of :class:`mpc.transcription.MultipleShooting` there (Gauss-Newton
Hessian, exact for the least-squares cost) and factorise the QP without its
inequalities by a Riccati recursion. Feedback (with the measurement): a
forward sweep from the measured state. When its inputs leave their bounds,
the active-set Riccati method: the recursion with the inputs of an active set
clamped on their bounds, the set updated from the primal and dual signs
(started from the previous plan's set, shifted by one stage), until it does
not change: the input-bounded QP's optimum, in one to a few O(N) passes, and
the whole QP's when the linearised path constraints (soft state bounds,
general rows) hold there with zero slack. Otherwise (path constraints active,
or a set that has not settled after ``active_set_iter`` passes) the QP goes to
DAQP on the condensed QP (no path constraints) or to a CasADi ``conic``
plugin (qrqp, osqp, hpipm, daqp) on the sparse one. :meth:`RTIBackend.prepare`
runs the preparation alone; a step that was not prepared runs preparation,
angle alignment and sweep (or the first clamped pass) in one call.

The shifted step (option ``reuse_jacobians``): the shifted plan's stage k is
the kept plan's stage k + 1, so on the exact next sample the previous step's
dynamics Jacobians of stages 1..N-1 serve as this step's of stages 0..N-2 and
only the last stage's is evaluated; likewise the horizon reference is shifted
and only its last sample evaluated. The gaps, the cost, its gradient and the
path constraints are evaluated at the new plan as always, so a step is still a
Gauss-Newton step on the same NLP, with its dynamics Jacobians evaluated up to
a few samples earlier at points the plan has since left by at most
``reuse_drift`` (summed over those samples); that is when they are reused
(the first samples after a start offset, a kidnapping or a failure evaluate
everything). This halves the preparation's work (car, N = 20: 71,600 to
36,700 instructions of CasADi's virtual machine; measured Jacobian error
below 6e-3 relative to the fresh ones, 0.2 x the drift).

A fused step returns what the common step needs (the new plan, its checks,
what a shifted next step takes); an unclamped one whose sweep is not the
QP's solution gets the QP's data from the preparation Function with the
same inputs. With the Riccati recursion taking B'PA as (PB)'A (A is
sparse) the car's shifted step is 31,500 instructions, the diff drive's
19,900.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Mapping

import casadi as ca
import numpy as np

from ..casadi_tools import Buffered, compile_function
from ..contract import Status
from ..options import Option, OptionTable, merge_options
from ..problem import TrackingProblem
from ..transcription import MultipleShooting
from .base import Backend, Outcome
from .daqp import DAQP_STATUS, DAQP_WORDS

RTI_QP_SOLVERS = ("qrqp", "osqp", "hpipm", "daqp")
BOUNDED_QP_METHODS = ("auto", "condensed", "sparse")
#: Longest horizon for which "auto" condenses (the condensed QP's cost grows as N^2, the sparse one's as N).
CONDENSE_MAX_HORIZON = 30
#: Options of the RTI's SX Functions that run on most steps: common-subexpression elimination (3-5 % fewer VM
#: instructions; two thirds of the build time).
CSE = {"cse": True}
#: A clamped input leaves its bound when its multiplier is below -ACTIVE_SET_DUAL_TOL (scaled cost gradient).
ACTIVE_SET_DUAL_TOL = 1e-10
#: Outputs of a fused step (preparation and sweep, or its first clamped pass, in one call): the linearisation
#: point, the constraint Jacobian and horizon reference (kept for a shifted next step), the angle shift, the
#: aligned measurement, the new plan, the sweep's check (inequality excess; clamped: active-set changes), the
#: QP's cost, the measurement's distance from the plan, the next active set and the plan's drift.
FUSED_OUTPUTS = ("w_lin", "A", "reference", "shift", "x_al", "w", "check", "cost", "jump", "act", "drift")
#: A clamped fused step's further outputs: the linearised path rows' excess and the QP's data for further
#: active-set passes or the bounded QP (the last, the clamped gains, hold the same stage dynamics).
CLAMPED_QP_DATA = ("H", "q", "g", "cost_lin", "reference_angles", "gains")
#: KKT tolerance with which an RTI QP counts as solved (scaled variables).
RTI_KKT_TOL = 1e-6
#: Fixed options of each QP plugin (merged with the declared ones).
_QP_PLUGIN_OPTIONS: dict[str, dict[str, Any]] = {
    "qrqp": {"print_iter": False, "print_header": False},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True},
             "warm_start_primal": True},
    "hpipm": {"hpipm": {"mode": "balance"}},
    "daqp": {},
}


class RTIBackend(Backend):
    """Real-time iteration (see the module docstring)."""

    options = OptionTable(
        bounded_qp=Option(str, "auto", "how a QP whose only inequalities are input bounds is solved "
                          "when the active-set Riccati method has not settled (active_set_iter): 'condensed' (onto the "
                          "N nu inputs, dense, by DAQP, warm started), 'sparse' "
                          "(qp_solver), or 'auto' (condensed up to N = 30)", choices=BOUNDED_QP_METHODS),
        qp_solver=Option(str, "auto", "CasADi conic plugin for the sparse QP (path constraints active, or "
                         "bounded_qp='sparse'); 'auto': daqp with soft state bounds, else hpipm",
                         choices=("auto", *RTI_QP_SOLVERS)),
        max_qp_iter=Option(int, 1000, "iteration cap of the QP solvers",
                           target={"qrqp": "max_iter", "osqp": "osqp.max_iter", "hpipm": "hpipm.iter_max",
                                   "daqp": "daqp.iter_limit", "condensed": "condensed.iter_limit"}),
        active_set_iter=Option(int, 10, "passes of the active-set Riccati method (inputs clamped on their bounds, "
                               "the set updated from the primal and dual signs) before an input-bounded QP goes "
                               "to bounded_qp; 0: straight to bounded_qp"),
        codegen=Option(bool, False, "compile the preparation and feedback Functions to C (cached on disk)"),
        reuse_jacobians=Option(bool, True, "on an exact next sample whose plan moved by at most reuse_drift since "
                               "the Jacobians in use were evaluated: shift the previous step's dynamics Jacobians "
                               "and horizon reference by one stage and evaluate only the last stage's (about half "
                               "the preparation's work; the gaps, the cost and the path constraints are always "
                               "evaluated at the new plan); False: evaluate everything on every step"),
        reuse_drift=Option(float, 0.03, "largest change of the plan, in the units of the states and of the scaled "
                           "inputs (max over the stages 1..N-1, summed over the steps since the oldest reused "
                           "Jacobian was evaluated), up to which the shifted Jacobians are reused"),
        reinit_distance=Option(float, 0.5, "largest distance (max over the states, in their units) of the "
                               "measurement from the shifted plan's first state, or of a gap x_{k+1} - F(x_k, u_k) "
                               "of that plan, before the plan is rebuilt by rolling its inputs out from the "
                               "measurement (a kidnapped robot, a diverging plan)"),
    )
    supports_prepare = True
    supports_codegen = True

    def __init__(self, problem: TrackingProblem, values: Mapping[str, Any]) -> None:
        super().__init__(problem, values)
        ms = self.transcription = MultipleShooting(problem)
        lay, nx = ms.layout, problem.nx
        self._nx, self._angles = nx, problem.angle_indices
        angles = [int(i) for i in problem.angle_indices]
        w_prev, t, cold = ca.SX.sym("w_prev", lay.nw), ca.SX.sym("t"), ca.SX.sym("cold")
        wl = ca.SX.sym("w_lin", lay.nw)
        ref = ca.SX.sym("ref", ms.p.shape[0])
        r_l = ca.substitute(ms.r, ca.vertcat(ms.w, ms.p), ca.vertcat(wl, ref))
        g_l = ca.substitute(ms.g, ca.vertcat(ms.w, ms.p), ca.vertcat(wl, ref))
        fs_l = ca.substitute(ms.slack_cost, ms.w, wl) if lay.nslack else ca.SX(0)
        Jr, Jg = ca.jacobian(r_l, wl), ca.jacobian(g_l, wl)
        H = 2 * ca.mtimes(Jr.T, Jr)
        q = 2 * ca.mtimes(Jr.T, r_l)
        if lay.nslack:
            Hs, qs = ca.hessian(fs_l, wl)
            H, q = H + Hs, q + qs
        lin = ca.Function("lin", [wl, ref], [H, q, Jg, g_l, ca.sumsqr(r_l) + fs_l])
        self._H_sp, self._A_sp = lin.sparsity_out(0), lin.sparsity_out(2)
        self._reuse_map = self._jacobian_shift_map()
        # the states and inputs whose change moves a reused Jacobian off its point (stages 1..N-1)
        parts = [np.r_[ms.xi[k], ms.si[k]] for k in range(1, lay.N)]
        self._drift_index = np.concatenate(parts) if parts else np.zeros(0, dtype=int)
        n_ref = nx * (lay.N + 1) + problem.nu * lay.N
        A_prev, ref_prev = ca.SX.sym("A_prev", self._A_sp.nnz()), ca.SX.sym("ref_prev", n_ref)

        def preparation(X_ref: ca.SX, U_ff: ca.SX, cold_flag: ca.SX | float, reuse: bool) -> list:
            wbar = ms.guess(w_prev, X_ref, U_ff, cold_flag)
            Hb, qb, Ab, gb, fb = lin(wbar, ca.vertcat(ca.vec(X_ref), ca.vec(U_ff), t))
            if reuse:  # the dynamics Jacobians of stages 0..N-2: the previous step's, shifted by one stage
                nz = [Ab.nz[e] for e in range(self._A_sp.nnz())]
                for e, e_prev in self._reuse_map:
                    if not nz[e].is_constant():
                        nz[e] = A_prev[e_prev]
                Ab = ca.SX(self._A_sp, ca.vertcat(*nz))
            # The QP without its inequalities (input bounds, wheel-speed rows, soft state rows
            # with their slacks at zero) is solved by a Riccati recursion in the preparation
            # phase, as dw = M e0 + m in the error e0 = x_measured - x_lin,0. When that
            # solution satisfies every inequality it is the QP's optimum (convex QP; zero
            # slacks cost nothing); else the feedback phase solves the general QP.
            gains = self._riccati_gains(Hb, qb, Ab, gb)
            return [wbar, Hb, qb, Ab, gb, fb, X_ref[angles, 0], gains, ca.vertcat(ca.vec(X_ref), ca.vec(U_ff))]

        # The Functions that run on few steps (the fresh ones when the shifted ones exist, the condensed QP)
        # are built without common-subexpression elimination: it is two thirds of the build time.
        self._cold_options = {} if self.values["reuse_jacobians"] else CSE
        prep_names = ["w_lin", "H", "q", "A", "g", "cost_lin", "reference_angles", "gains", "reference"]
        X_ref, U_ff = problem.horizon_reference(t)
        prep = ca.Function("rti_prep", [w_prev, t, cold], preparation(X_ref, U_ff, cold, False),
                           ["w_prev", "t", "cold"], prep_names, self._cold_options)
        # The shifted step (exact next sample, the plan moved little since the Jacobians in use were
        # evaluated): the previous step's reference and dynamics Jacobians shifted by one stage, only
        # the last stage's evaluated (see the option reuse_jacobians).
        # Built only with reuse_jacobians (without it no step is shifted).
        prep_shifted = None
        if self.values["reuse_jacobians"]:
            X_prev = ca.reshape(ref_prev[:nx * (lay.N + 1)], nx, lay.N + 1)
            U_prev = ca.reshape(ref_prev[nx * (lay.N + 1):], problem.nu, lay.N)
            X_next, U_next = problem.next_horizon_reference(t, X_prev, U_prev)
            prep_shifted = ca.Function("rti_prep_shifted", [w_prev, t, cold, A_prev, ref_prev],
                                       preparation(X_next, U_next, 0.0, True),
                                       ["w_prev", "t", "cold", "A_prev", "reference_prev"], prep_names, CSE)
        gains = prep.sparsity_out(7)

        qp_name = self.values["qp_solver"]
        if qp_name == "auto":
            # Measured (figure-eight, state_upper x <= 1.5, 300 steps): qrqp failed its KKT check on 212,
            # hpipm and daqp on none; with the car's soft steering bounds hpipm fails its dual check and
            # qrqp 13 steps of car_saturation, daqp none. Without soft bounds hpipm is the fastest that
            # never failed (saturation: qrqp 10 failures; N = 40: hpipm 0.87 ms, qrqp 2.6 ms median).
            # Around an obstacle hpipm failed its dual check on 2 cold steps, daqp on none; with the
            # wheel-speed rows alone (limit 10 rad/s, active on most steps) daqp failed 10 of 909 steps
            # at 11 ms median, hpipm none at 1.1 ms.
            other_soft = bool(problem.soft_indices) or bool(problem.config.constraints)
            qp_name = "daqp" if lay.nslack and other_soft else "hpipm"
        #: The conic plugin of the sparse QP (``qp_solver`` with "auto" resolved).
        self.qp_solver = qp_name
        conic_options = merge_options({"error_on_fail": False}, _QP_PLUGIN_OPTIONS[qp_name],
                                      self.options.solver_options(self.values, qp_name))
        self.solver = ca.conic("rti_qp", qp_name, {"h": self._H_sp, "a": self._A_sp}, conic_options)
        # the condensed input-bound QP (DAQP's settings under "condensed")
        self.solver_options = {**conic_options, **self.options.solver_options(self.values, "condensed")}

        # Feedback: bounds from the measurement, the QP, and the new iterate, in one MX Function.
        m_w = ca.MX.sym("w_lin", lay.nw)
        m_H, m_A = ca.MX.sym("H", self._H_sp), ca.MX.sym("A", self._A_sp)
        m_q, m_g = ca.MX.sym("q", lay.nw), ca.MX.sym("g", ms.lbg.size)
        m_x, m_off = ca.MX.sym("x_meas", nx), ca.MX.sym("s_off", problem.nu)
        # the input bounds move by the scaled disturbance (mpc.controller: offset-free tracking)
        place = np.zeros((lay.nw, problem.nu))
        for k in range(lay.N):
            place[ms.si[k], np.arange(problem.nu)] = 1.0
        moved = ca.mtimes(ca.DM(place), m_off)
        lbw, ubw = ca.MX(ca.DM(ms.lbw)) + moved, ca.MX(ca.DM(ms.ubw)) + moved
        lo = ca.vertcat(m_x - m_w[:nx], (lbw - m_w)[nx:])
        hi = ca.vertcat(m_x - m_w[:nx], (ubw - m_w)[nx:])
        lba, uba = ca.DM(ms.lbg) - m_g, ca.DM(ms.ubg) - m_g
        # No dual warm start: qrqp embedded in a Function failed with shifted multipliers in
        # tests (it succeeds with the same multipliers called directly); cold duals are robust.
        sol = self.solver(h=m_H, g=m_q, a=m_A, lba=lba, uba=uba, lbx=lo, ubx=hi)
        # The QP's own stats are not reachable from inside a Function: check its KKT conditions here.
        dw, Adw = sol["x"], ca.mtimes(m_A, sol["x"])
        primal = ca.mmax(ca.vertcat(ca.fmax(0, lba - Adw), ca.fmax(0, Adw - uba),
                                    ca.fmax(0, lo - dw), ca.fmax(0, dw - hi)))
        dual = ca.norm_inf(ca.mtimes(m_H, dw) + m_q + ca.mtimes(m_A.T, sol["lam_a"]) + sol["lam_x"])
        feedback = ca.Function("rti_feedback", [m_w, m_H, m_q, m_A, m_g, m_x, m_off],
                               [m_w + dw, sol["cost"], primal, dual],
                               ["w_lin", "H", "q", "A", "g", "x_meas", "s_off"],
                               ["w", "cost", "primal_residual", "dual_residual"])
        self._gains_size = int(gains.nnz())
        sweep = self._build_sweep()
        # The condensed QP holds the input bounds only: it serves problems without path constraints.
        path_rows = not all(ms.equality)
        condense = rollout = None
        method = self.values["bounded_qp"]
        if method == "auto":
            method = "condensed" if lay.N <= CONDENSE_MAX_HORIZON else "sparse"
        if method == "condensed" and not path_rows:
            condense, rollout = self._build_condensing()
        # Active input bounds: the active-set Riccati method first (its solution is the QP's when the
        # path constraints hold there with zero slack, as for the sweep; else the sparse QP).
        active_set = self.values["active_set_iter"] > 0 and bool(np.any(np.isfinite(problem.s_bound)))
        resolve = self._build_resolve() if active_set else None
        self._gap_index = np.asarray(ms.gap_rows).ravel()
        variants: list[tuple[str, ca.Function, list]] = [("", prep, [])]
        if prep_shifted is not None:
            variants.append(("_shifted", prep_shifted, [A_prev, ref_prev]))
        fused = self._build_fused(variants, [w_prev, t, cold], prep_names, sweep, resolve)
        replan = self._build_replan()
        if self.values["codegen"]:
            replan = compile_function(replan)
            prep = compile_function(prep)
            prep_shifted = compile_function(prep_shifted) if prep_shifted is not None else None
            sweep = compile_function(sweep)
            fused = {key: compile_function(f) for key, f in fused.items()}
            resolve = compile_function(resolve) if resolve is not None else None
            condense = compile_function(condense) if condense is not None else None
            rollout = compile_function(rollout) if rollout is not None else None
        self._prep = Buffered(prep)
        self._prep_shifted = Buffered(prep_shifted) if prep_shifted is not None else None
        self._feedback = Buffered(feedback)
        self._sweep = Buffered(sweep)
        buffered = {key: Buffered(f) for key, f in fused.items()}
        self._whole, self._whole_clamped = buffered["whole"], buffered.get("whole_clamped")
        self._whole_shifted = buffered.get("whole_shifted")
        self._whole_clamped_shifted = buffered.get("whole_clamped_shifted")
        self._resolve = Buffered(resolve) if resolve is not None else None
        self._condense = Buffered(condense) if condense is not None else None
        self._rollout = Buffered(rollout) if rollout is not None else None
        self._replan = Buffered(replan)
        n = lay.N * lay.nu
        self._no_offset = np.zeros(problem.nu)
        self._dt, self._reuse, self._reuse_drift = problem.config.dt, self.values["reuse_jacobians"], \
            self.values["reuse_drift"]
        self._daqp_empty = (np.zeros((0, n)), np.zeros(n, dtype=np.int32))
        self._daqp: Any = None  # the DAQP workspace, set up on the first condensed QP (warm started after)
        self.reset()

    def _build_fused(self, variants: list, head: list, prep_names: list[str], sweep: ca.Function,
                     resolve: ca.Function | None) -> dict[str, ca.Function]:
        """The fused steps (a step that was not prepared beforehand): preparation, angle alignment and sweep in
        one call (one pass of CasADi's virtual machine, no Python in between); with inputs on their bounds in
        the shifted plan, the clamped recursion instead. Each comes fresh and, with reuse_jacobians, shifted
        (``variants``: (suffix, preparation Function, its inputs after ``head`` = (w_prev, t, cold))).

        Outputs: FUSED_OUTPUTS; a clamped step's also "rows" and CLAMPED_QP_DATA. An unclamped step whose
        sweep is not the QP's solution gets the QP's data from the preparation Function (the same inputs,
        :meth:`_qp_data`): their output would cost the common step 8 % of its instructions (car, N = 20).
        """
        pr, lay = self.problem, self.transcription.layout
        angles = [int(i) for i in pr.angle_indices]
        x_meas, s_off = ca.SX.sym("x_meas", pr.nx), ca.SX.sym("s_off", pr.nu)
        fused: dict[str, ca.Function] = {}  # "whole", "whole_clamped" and their "_shifted"
        for suffix, prep_fn, carry in variants:
            o = dict(zip(prep_names, prep_fn(*head, *carry)))
            x_al = x_meas + pr.branch_shift(o["reference_angles"], x_meas[angles])
            w, s_max, cost, act = sweep(o["gains"], x_al, o["w_lin"], o["H"], o["q"], o["cost_lin"], o["A"],
                                        o["g"], s_off)
            gaps = o["g"][self._gap_index]  # the shifted plan's own gaps x_{k+1} - F(x_k, u_k)
            jump = ca.mmax(ca.fabs(ca.vertcat(x_al - o["w_lin"][:pr.nx], gaps)))  # ... and the measurement's
            shift = x_al[angles] - x_meas[angles]
            common = [o["w_lin"], o["A"], o["reference"], shift, x_al]
            options = CSE if suffix else self._cold_options
            fused["whole" + suffix] = ca.Function(
                f"rti_step{suffix}", [*head, x_meas, s_off, *carry],
                [*common, w, s_max, cost, jump, act, self._drift(w, o["w_lin"])], options)
            if resolve is not None:
                act_in = ca.SX.sym("act", lay.N * lay.nu)
                Gc, w, changes, cost, act, rows = self._active_set_step(
                    o["H"], o["q"], self._dynamics(o["A"], o["g"]), act_in, x_al, o["w_lin"], o["cost_lin"],
                    s_off, o["A"], o["g"])
                fused["whole_clamped" + suffix] = ca.Function(
                    f"rti_step_clamped{suffix}", [*head, x_meas, s_off, act_in, *carry],
                    [*common, w, changes, cost, jump, act, self._drift(w, o["w_lin"]), rows,
                     *[o[name] for name in CLAMPED_QP_DATA[:-1]], Gc], options)
        return fused

    def _jacobian_shift_map(self) -> list[tuple[int, int]]:
        """Pairs (e, e_prev) of nonzeros of the constraint Jacobian: entry e, a derivative of stage k's gap
        row in x_k or s_k (k = 0..N-2), is entry e_prev of the previous step's Jacobian (stage k + 1's).

        The shifted plan's stage k is the previous plan's stage k + 1, so a step that reuses the
        Jacobians takes these entries from the previous step's and evaluates only stage N-1's
        (and the path-constraint rows). Entries of the gap rows in x_{k+1} are the constant identity.
        """
        ms, lay = self.transcription, self.transcription.layout
        rows, cols = self._A_sp.get_triplet()
        index = {(r, c): e for e, (r, c) in enumerate(zip(rows, cols))}
        pairs = []
        for k in range(lay.N - 1):
            for row, row_next in zip(ms.gap_rows[k], ms.gap_rows[k + 1]):
                for col in (*ms.xi[k], *ms.si[k]):
                    e = index.get((int(row), int(col)))
                    if e is not None:
                        pairs.append((e, index[(int(row_next), int(col) + lay.stage)]))
        return pairs

    def _drift(self, w: ca.SX, w_lin: ca.SX) -> ca.SX:
        """The plan's drift from its linearisation point: max |w - w_lin| over the states and scaled inputs of
        stages 1..N-1 (the points of the next step's reused Jacobians; see :meth:`keep`)."""
        idx = [int(i) for i in self._drift_index]
        return ca.mmax(ca.fabs(w[idx] - w_lin[idx])) if idx else ca.SX(0.0)

    def _riccati_gains(self, H: ca.SX, q: ca.SX, A: ca.SX, g: ca.SX) -> ca.SX:
        """Riccati recursion for the equality-constrained RTI QP: per stage (K, k, A, B, c), flattened.

        The feedback is du_k = K_k dx_k + k_k along dx_{k+1} = A_k dx_k + B_k du_k + c_k.

        The stage blocks are sliced out of the same H, q, J_g and g(w_lin) that the
        general QP receives. Gap rows k: x_{k+1} - F(x_k, u_k), so
        dx_{k+1} = A_k dx_k + B_k du_k + c_k with A_k = -dg/dx_k, B_k = -dg/du_k, c_k = -g_k.
        """
        return self._backward(H, q, self._dynamics(A, g))

    def _backward(self, H: ca.SX, q: ca.SX, dynamics: list, clamp: tuple | None = None) -> ca.SX:
        """The backward Riccati pass over the stage dynamics [(A_k, B_k, c_k)], as a flattened gains vector.

        ``clamp = (act, lo, hi)`` holds the inputs with act_i = +1 (-1) on their upper (lower)
        deviation bound hi_i (lo_i): with m the clamped mask, D = I - diag(m) and v the clamp
        values, the stage's input is du = -(D Z D) (Quu_, Qux_ dx + qu_ + Quu_ m v) + m v with
        Z = (D Quu_ D + diag(m))^-1 (block diagonal, the identity on the clamped inputs); the
        cost-to-go keeps the unclamped form P = Qxx_ + Qux_' K, p = qx_ + Qux_' k (the
        clamped rows of K are zero and the free rows of Quu_ du + Qux_ dx + qu_ vanish). The
        clamped gains vector appends (Quu_, Qux_, qu_) per stage after the N stage blocks: the
        forward sweep needs them for the clamped inputs' multipliers.
        """
        ms = self.transcription
        N, nx = ms.layout.N, ms.layout.nx
        xi, si = ms.xi, ms.si
        P, p = H[xi[N], xi[N]], q[xi[N]]
        gains: list[tuple[ca.SX, ca.SX]] = []
        extras: list[ca.SX] = []
        for k in reversed(range(N)):
            Ak, Bk, ck = dynamics[k]
            PA, PB = ca.mtimes(P, Ak), ca.mtimes(P, Bk)  # shared products
            Pc_p = ca.mtimes(P, ck) + p
            Qxx = H[xi[k], xi[k]] + ca.mtimes(Ak.T, PA)
            Quu = _symmetric_from_upper(H[si[k], si[k]] + ca.mtimes(Bk.T, PB))
            Qux = H[si[k], xi[k]] + ca.mtimes(PB.T, Ak)  # B'PA as (PB)'A: A is sparse (fewer products than B'(PA))
            qx = q[xi[k]] + ca.mtimes(Ak.T, Pc_p)
            qu = q[si[k]] + ca.mtimes(Bk.T, Pc_p)
            if clamp is None:
                sol = ca.mtimes(_inv_small(Quu), ca.horzcat(Qux, qu))
                K, kff = -sol[:, :nx], -sol[:, nx]
            else:
                m, v = self._clamped(clamp, k)
                free = 1 - m
                Z = _inv_small(Quu * ca.mtimes(free, free.T) + ca.diag(m))
                ZD = Z - ca.diag(m)  # D Z D
                mv = m * v
                sol = ca.mtimes(ZD, ca.horzcat(Qux, qu + ca.mtimes(Quu, mv)))
                K, kff = -sol[:, :nx], mv - sol[:, nx]
                extras.append(ca.vertcat(ca.vec(_symmetric_from_upper(Quu)), ca.vec(Qux), qu))
            gains.append((K, kff))
            P = _symmetric_from_upper(Qxx + ca.mtimes(Qux.T, K))
            p = qx + ca.mtimes(Qux.T, kff)
        gains.reverse()
        extras.reverse()
        blocks = [ca.vertcat(ca.vec(ca.densify(gains[k][0])), ca.densify(gains[k][1]),
                             *[ca.vec(ca.densify(M)) for M in dynamics[k]]) for k in range(N)]
        return ca.densify(ca.vertcat(*blocks, *[ca.densify(e) for e in extras]))

    def _deviation_bounds(self, wl: ca.SX, s_off: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Bounds lo, hi (N nu) of the input deviations du = s - s_lin, moved by the scaled disturbance;
        the unbounded inputs get 0 (they are never clamped, see :meth:`_clamped`)."""
        ms, pr = self.transcription, self.problem
        N = ms.layout.N
        bound = ca.DM(np.tile(np.where(np.isfinite(pr.s_bound), pr.s_bound, 0.0), N))
        s_lin = wl[ms.si.ravel()] - ca.repmat(s_off, N, 1)
        return -bound - s_lin, bound - s_lin

    def _clamped(self, clamp: tuple, k: int) -> tuple[ca.SX, ca.SX]:
        """Mask m (1: on a bound) and clamp values v of stage ``k``'s inputs from ``clamp = (act, lo, hi)``."""
        act, lo, hi = clamp
        nu = self.transcription.layout.nu
        a = act[k * nu:(k + 1) * nu] * ca.DM(np.isfinite(self.problem.s_bound).astype(float))
        up, down = a > 0, a < 0
        return up + down, up * hi[k * nu:(k + 1) * nu] + down * lo[k * nu:(k + 1) * nu]

    def _stage_blocks(self, G: ca.SX) -> list[tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]]:
        """Per stage (K, k, A, B, c) unpacked from the flattened gains vector of :meth:`_riccati_gains`."""
        lay = self.transcription.layout
        nx, nu = lay.nx, lay.nu
        per = nu * nx + nu + nx * nx + nx * nu + nx
        blocks = []
        for k in range(lay.N):
            o = k * per
            K = ca.reshape(G[o:o + nu * nx], nu, nx)
            o += nu * nx
            kff = G[o:o + nu]
            o += nu
            A = ca.reshape(G[o:o + nx * nx], nx, nx)
            o += nx * nx
            B = ca.reshape(G[o:o + nx * nu], nx, nu)
            o += nx * nu
            blocks.append((K, kff, A, B, G[o:o + nx]))
        return blocks

    def _build_condensing(self) -> tuple[ca.Function, ca.Function]:
        """The input-bounded QP condensed onto the input deviations du (N nu variables), and its rollout.

        ``condense(gains, H, q, x_meas, w_lin) -> (Hc, gc, lo, hi)``: min 1/2 du' Hc du + gc' du with
        lo <= du <= hi, from dx_{k+1} = A_k dx_k + B_k du_k + c_k, dx_0 = x_meas - x_lin,0 (O(N^2 nx nu
        (nx + nu)), see the comments); ``rollout(gains, x_meas, w_lin, du, H, q, cost_lin) -> (w, cost)``.
        """
        ms, pr = self.transcription, self.problem
        lay = ms.layout
        N, nx, nu = lay.N, lay.nx, lay.nu
        n = N * nu
        G, x_meas = ca.SX.sym("gains", self._gains_size), ca.SX.sym("x_meas", nx)
        wl, q = ca.SX.sym("w_lin", lay.nw), ca.SX.sym("q", lay.nw)
        H = ca.SX.sym("H", self._H_sp)
        blocks = self._stage_blocks(G)
        xi, si = ms.xi, ms.si
        Qk = [H[xi[k], xi[k]] for k in range(N + 1)]
        Rk = [H[si[k], si[k]] for k in range(N)]
        Sk = [H[si[k], xi[k]] for k in range(N)]
        qx = [q[xi[k]] for k in range(N + 1)]
        qu = [q[si[k]] for k in range(N)]
        # free response (du = 0) and its costate: the gradient at du = 0
        dx0 = [x_meas - wl[:nx]]
        for k in range(N):
            _, _, A, _, c = blocks[k]
            dx0.append(ca.mtimes(A, dx0[k]) + c)
        lam = ca.mtimes(Qk[N], dx0[N]) + qx[N]
        grad: list[Any] = [None] * N
        for k in reversed(range(N)):
            _, _, A, B, _ = blocks[k]
            grad[k] = qu[k] + ca.mtimes(Sk[k], dx0[k]) + ca.mtimes(B.T, lam)
            lam = ca.mtimes(Qk[k], dx0[k]) + qx[k] + ca.mtimes(A.T, lam)
        # M_k = Q_k + A_k' M_{k+1} A_k (the state weight seen from stage k); with G_{i,j} the response of
        # dx_i to du_j (G_{j+1,j} = B_j, G_{i+1,j} = A_i G_{i,j}):
        # Hc_jj = R_j + B_j' M_{j+1} B_j,  Hc_ij = (M_{i+1} B_i)' G_{i+1,j} + S_i G_{i,j}  (i > j).
        M = Qk[N]
        Y: list[Any] = [None] * N
        for k in reversed(range(N)):
            A, B = blocks[k][2], blocks[k][3]
            Y[k] = ca.mtimes(M, B)
            M = _symmetric_from_upper(Qk[k] + ca.mtimes([A.T, M, A]))
        Hc = ca.SX.zeros(n, n)
        for j in range(N):
            B = blocks[j][3]
            diag = Rk[j] + ca.mtimes(B.T, Y[j])
            Hc[j * nu:(j + 1) * nu, j * nu:(j + 1) * nu] = _symmetric_from_upper(diag)
            resp = B  # G_{j+1,j}
            for i in range(j + 1, N):
                block = ca.mtimes(Sk[i], resp)
                resp = ca.mtimes(blocks[i][2], resp)  # G_{i+1,j}
                block = block + ca.mtimes(Y[i].T, resp)
                Hc[i * nu:(i + 1) * nu, j * nu:(j + 1) * nu] = block
                Hc[j * nu:(j + 1) * nu, i * nu:(i + 1) * nu] = block.T
        s_lin = wl[si.ravel()]
        bound = ca.DM(np.tile(pr.s_bound, N))
        condense = ca.Function("rti_condense", [G, H, q, x_meas, wl],
                               [ca.densify(Hc), ca.vertcat(*grad), -bound - s_lin, bound - s_lin],
                               ["gains", "H", "q", "x_meas", "w_lin"], ["Hc", "gc", "lo", "hi"], {})
        du, f_lin = ca.SX.sym("du", n), ca.SX.sym("cost_lin")
        dw: list[Any] = [-wl[i] for i in range(lay.nw)]  # slacks at zero
        dx = x_meas - wl[:nx]
        for k in range(N):
            _, _, A, B, c = blocks[k]
            duk = du[k * nu:(k + 1) * nu]
            for jj, i in enumerate(xi[k]):
                dw[i] = dx[jj]
            for jj, i in enumerate(si[k]):
                dw[i] = duk[jj]
            dx = ca.mtimes(A, dx) + ca.mtimes(B, duk) + c
        for jj, i in enumerate(xi[N]):
            dw[i] = dx[jj]
        dw_v = ca.vertcat(*dw)
        cost = f_lin + 0.5 * ca.mtimes([dw_v.T, H, dw_v]) + ca.dot(q, dw_v)
        rollout = ca.Function("rti_rollout", [G, x_meas, wl, du, H, q, f_lin], [wl + dw_v, cost],
                              ["gains", "x_meas", "w_lin", "du", "H", "q", "cost_lin"], ["w", "cost"])
        return condense, rollout

    def _build_replan(self) -> ca.Function:
        """``(w_prev, x_start) -> w``: the plan with its inputs rolled out through F from ``x_start`` at stage 1.

        After the shift by one sample the guess then starts at the measurement and has no gaps: the
        linearisation point of a robot moved far from its plan (kidnapped by 7 m, the full Gauss-Newton
        steps from the old plan alternated between the input bounds and never returned; from the
        rolled-out plan the robot was back within 1 mm in 24 s).
        """
        ms, pr = self.transcription, self.problem
        N = ms.layout.N
        w_prev, x_start = ca.SX.sym("w_prev", ms.layout.nw), ca.SX.sym("x_start", pr.nx)
        w = ca.SX(w_prev)
        xk = x_start
        for k in range(1, N + 1):
            for j, i in enumerate(ms.xi[k]):
                w[int(i)] = xk[j]
            if k < N:
                xk = pr.F(xk, ca.DM(pr.u_scale) * w_prev[ms.si[k]])
        return ca.Function("rti_replan", [w_prev, x_start], [w], ["w_prev", "x_start"], ["w"])

    def _forward(self, G: ca.SX, x_meas: ca.SX, wl: ca.SX,
                 clamp: tuple | None = None) -> tuple[ca.SX, ca.SX | None]:
        """The forward sweep from ``x_meas`` with the gains ``G``: dw (slacks at zero) and, for clamped gains
        (``clamp = (act, lo, hi)`` of :meth:`_backward`), the next active set.

        The next active set is the primal-dual active-set rule: a free input beyond a bound goes on
        it; a clamped input leaves its bound when its multiplier has the wrong sign (the gradient
        Quu_ du + Qux_ dx + qu_ of the stage's cost-to-go pushes it inside by more than
        :data:`ACTIVE_SET_DUAL_TOL`). When the set does not change, the sweep satisfies the bounds
        and its multipliers are non-negative: it is the bounded QP's optimum.
        """
        ms = self.transcription
        lay = ms.layout
        N, nx, nu = lay.N, lay.nx, lay.nu
        per = nu * nx + nu + nx * nx + nx * nu + nx  # a stage block of the gains vector
        extra = nu * nu + nu * nx + nu  # (Quu_, Qux_, qu_) of a stage, after the N blocks
        dx = x_meas - wl[:nx]
        dw: list[Any] = [-wl[i] for i in range(lay.nw)]  # slacks at zero; states and inputs below
        acts = []
        bounded = ca.DM(np.isfinite(self.problem.s_bound).astype(float))  # unbounded inputs are never clamped
        for k, (K, kff, A, B, c) in enumerate(self._stage_blocks(G)):
            du = ca.mtimes(K, dx) + kff
            if clamp is not None:
                act, lo, hi = clamp
                o = N * per + k * extra
                Quu = ca.reshape(G[o:o + nu * nu], nu, nu)
                Qux = ca.reshape(G[o + nu * nu:o + nu * nu + nu * nx], nu, nx)
                grad = ca.mtimes(Quu, du) + ca.mtimes(Qux, dx) + G[o + nu * nu + nu * nx:o + extra]
                m, _ = self._clamped(clamp, k)
                a = act[k * nu:(k + 1) * nu]
                up, down = a > 0, a < 0
                stays = up * (grad <= ACTIVE_SET_DUAL_TOL) - down * (grad >= -ACTIVE_SET_DUAL_TOL)
                leaves = (du > hi[k * nu:(k + 1) * nu]) - (du < lo[k * nu:(k + 1) * nu])
                acts.append(bounded * (stays + (1 - m) * leaves))
            for j, i in enumerate(ms.xi[k]):
                dw[i] = dx[j]
            for j, i in enumerate(ms.si[k]):
                dw[i] = du[j]
            dx = ca.mtimes(A, dx) + ca.mtimes(B, du) + c
        for j, i in enumerate(ms.xi[N]):
            dw[i] = dx[j]
        return ca.vertcat(*dw), (ca.vertcat(*acts) if clamp is not None else None)

    def _dynamics(self, A: ca.SX, g: ca.SX) -> list[tuple[ca.SX, ca.SX, ca.SX]]:
        """Stage dynamics (A_k, B_k, c_k) of the linearised gap rows (see :meth:`_riccati_gains`)."""
        ms = self.transcription
        rows = list(ms.gap_rows)
        return [(-A[rows[k], ms.xi[k]], -A[rows[k], ms.si[k]], -g[rows[k]]) for k in range(ms.layout.N)]

    def _active_set_step(self, H: ca.SX, q: ca.SX, dynamics: list, act: ca.SX, x_meas: ca.SX, wl: ca.SX,
                         f_lin: ca.SX, s_off: ca.SX, A_g: ca.SX,
                         g_lin: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
        """One pass of the active-set Riccati method: (clamped gains, w, changes, cost, next active set, the
        largest violation of the linearised path constraints with zero slacks, <= 0: they hold)."""
        lo, hi = self._deviation_bounds(wl, s_off)
        G = self._backward(H, q, dynamics, (act, lo, hi))
        dw, act_next = self._forward(G, x_meas, wl, (act, lo, hi))
        assert act_next is not None  # (clamped gains give the next set)
        m = ca.vertcat(*[self._clamped((act, lo, hi), k)[0] for k in range(self.transcription.layout.N)])
        changes = ca.sum1(ca.fabs(act_next - m * act))
        cost = f_lin + 0.5 * ca.mtimes([dw.T, H, dw]) + ca.dot(q, dw)
        rows = self._row_excess(A_g, g_lin, dw)
        return G, wl + dw, changes, cost, act_next, (ca.SX(-1.0) if rows is None else rows)

    def _row_excess(self, A_g: ca.SX, g_lin: ca.SX, dw: ca.SX) -> ca.SX | None:
        """Largest violation of the linearised path constraints g(w_lin) + A dw (wheel speeds, soft state
        bounds, general rows: slacks at zero) outside [lbg, ubg]; None without path constraints."""
        ms = self.transcription
        rows = [i for i, eq in enumerate(ms.equality) if not eq]
        if not rows:
            return None
        g_rows = g_lin[rows] + ca.mtimes(A_g[rows, :], dw)
        lo, hi = ms.lbg[rows], ms.ubg[rows]
        parts = [g_rows[j] - hi[j] if np.isfinite(hi[j]) else None for j in range(len(rows))]
        parts += [lo[j] - g_rows[j] if np.isfinite(lo[j]) else None for j in range(len(rows))]
        return ca.mmax(ca.vertcat(*[p for p in parts if p is not None]))

    def _build_resolve(self) -> ca.Function:
        """``(act, gains, H, q, x_meas, w_lin, cost_lin, s_off, A, g) -> (w, changes, cost, act_next, rows)``:
        one pass of the active-set Riccati method on a prepared QP (its dynamics from ``gains``)."""
        ms = self.transcription
        lay = ms.layout
        act = ca.SX.sym("act", lay.N * lay.nu)
        G, x_meas = ca.SX.sym("gains", self._gains_size), ca.SX.sym("x_meas", lay.nx)
        wl, q, f_lin = ca.SX.sym("w_lin", lay.nw), ca.SX.sym("q", lay.nw), ca.SX.sym("cost_lin")
        H, s_off = ca.SX.sym("H", self._H_sp), ca.SX.sym("s_off", lay.nu)
        A_g, g_lin = ca.SX.sym("A", self._A_sp), ca.SX.sym("g", ms.lbg.size)
        dynamics = [(A, B, c) for _, _, A, B, c in self._stage_blocks(G)]
        _, w, changes, cost, act_next, rows = self._active_set_step(H, q, dynamics, act, x_meas, wl, f_lin, s_off,
                                                                    A_g, g_lin)
        return ca.Function("rti_active_set", [act, G, H, q, x_meas, wl, f_lin, s_off, A_g, g_lin],
                           [w, changes, cost, act_next, rows],
                           ["act", "gains", "H", "q", "x_meas", "w_lin", "cost_lin", "s_off", "A", "g"],
                           ["w", "changes", "cost", "act_next", "path_excess"], CSE)

    def _build_sweep(self) -> ca.Function:
        """Feedback phase of the Riccati path: forward sweep from the measured state.

        ``(gains, x_meas, w_lin, H, q, cost_lin, A, g, s_off) -> (w, excess, cost, act)``; the excess is the
        largest violation of an inequality the recursion ignored: max_i |s_i - s_off_i| / s_bound_i - 1 over
        the inputs and the linearised path constraints g(w_lin) + A dw outside [lbg, ubg] (<= 0:
        the sweep is the QP's solution); ``act`` marks the inputs beyond their upper (+1) or lower (-1)
        bound, the first active set of the active-set Riccati method. Slack variables are zero on this path.
        """
        ms, pr = self.transcription, self.problem
        lay = ms.layout
        N, nx = lay.N, lay.nx
        G, x_meas = ca.SX.sym("gains", self._gains_size), ca.SX.sym("x_meas", nx)
        wl, q, f_lin = ca.SX.sym("w_lin", lay.nw), ca.SX.sym("q", lay.nw), ca.SX.sym("cost_lin")
        H = ca.SX.sym("H", self._H_sp)
        A_g, g_lin = ca.SX.sym("A", self._A_sp), ca.SX.sym("g", ms.lbg.size)
        s_off = ca.SX.sym("s_off", lay.nu)  # input bounds moved by a disturbance (scaled)
        dw_v, _ = self._forward(G, x_meas, wl)
        w = wl + dw_v
        s_moved = w[ms.si.ravel()] - ca.repmat(s_off, N, 1)
        bound = ca.DM(np.tile(pr.s_bound, N))
        act = (s_moved > bound) - (s_moved < -bound)  # never for an unbounded input (inf)
        s_abs = ca.fabs(s_moved)
        if not np.all(pr.s_bound == 1.0):  # per-input bounds in scaled units (1 / inf = 0: unbounded)
            s_abs = s_abs * ca.DM(np.tile(1.0 / pr.s_bound, N))
        excess = ca.mmax(s_abs) - 1.0
        rows = self._row_excess(A_g, g_lin, dw_v)
        if rows is not None:  # path constraints (wheel speeds, soft state bounds) of the linearised QP
            excess = ca.fmax(excess, rows)
        cost = f_lin + 0.5 * ca.mtimes([dw_v.T, H, dw_v]) + ca.dot(q, dw_v)
        return ca.Function("rti_sweep", [G, x_meas, wl, H, q, f_lin, A_g, g_lin, s_off], [w, excess, cost, act],
                           ["gains", "x_meas", "w_lin", "H", "q", "cost_lin", "A", "g", "s_off"],
                           ["w", "excess", "cost", "act"], CSE)

    # ------------------------------------------------------------------ stepping
    def reset(self) -> None:
        """Forget the previous plan and its active set, any prepared step, the Jacobians and reference kept for
        a shifted step and DAQP's working set."""
        self._daqp = None
        lay = self.transcription.layout
        self._w_prev = np.zeros(lay.nw)
        self._act = self._no_act = np.zeros(lay.N * self.problem.nu)  # (never written)
        self._pending: tuple[Any, np.ndarray] | None = None  # (plan, its active set) until keep()
        self._prepared: tuple[float, tuple, bool] | None = None  # (t, outputs, shifted)
        self._qp: tuple | None = None  # the QP of the step being solved (see _qp_data), or
        self._qp_source: tuple[Buffered, tuple] | None = None  # the Function and inputs that give it
        # For a shifted step: the kept plan's Jacobians and reference (copies), its time, and the plan's
        # drift on each step since the oldest Jacobian in use was evaluated.
        self._carry_A = np.zeros(self._A_sp.nnz())
        self._carry_ref = np.zeros(self._prep.f.nnz_out(8))
        self._carry_t: float | None = None
        self._drifts: deque[float] = deque(maxlen=max(lay.N - 1, 1))  # (stage 0's Jacobian is N - 1 steps old)
        self._linearised: tuple | None = None  # (plan, A, reference, w_lin, shifted, t, drift) of the last solve

    def shifted_step(self, t: float, warm: bool) -> bool:
        """True when the step at ``t`` reuses the previous step's Jacobians and reference (option
        reuse_jacobians): an exact next sample of a kept solution whose plan drifted by at most reuse_drift."""
        return (warm and self._carry_t is not None and abs(t - self._carry_t - self._dt) <= 1e-9 * self._dt
                and sum(self._drifts) <= self._reuse_drift)

    def prepare(self, t: float, warm: bool) -> None:
        """Shift and linearise for time ``t`` (and factorise, on the Riccati path); shifted when
        :meth:`shifted_step`."""
        if self.shifted_step(t, warm):
            assert self._prep_shifted is not None  # (a step is shifted only with reuse_jacobians)
            self._prepared = (t, self._prep_shifted(self._w_prev, t, 0.0, self._carry_A, self._carry_ref), True)
        else:
            self._prepared = (t, self._prep(self._w_prev, t, 0.0 if warm else 1.0), False)

    def solve(self, x: np.ndarray, t: float, warm: bool, offset: np.ndarray | None = None) -> Outcome:
        """Feedback phase from measured state ``x`` (running the preparation first when it was not)."""
        off = self._no_offset if offset is None else offset
        self._pending = None
        act = self._shifted_active_set() if warm else None
        (w_lin, A, ref), shift, x_al, swept, replanned, shifted = self._linearisation(x, t, warm, off, act)
        out = self._feedback_phase(w_lin, shift, x_al, swept, off, offset, act)
        # the fused sweep computed its plan's drift; other plans' is computed in keep()
        drift = float(swept[6][0]) if swept is not None and out.plan is swept[0] else None
        self._linearised = (out.plan, A, ref, w_lin, shifted, t, drift)
        if replanned is not None:
            out.message = f"{out.message}; plan rebuilt from the measurement ({replanned:.3g} off the shifted plan)"
        return out

    def _shifted_active_set(self) -> np.ndarray | None:
        """The kept plan's active set shifted by one stage (the last stage's repeated); None: no input on a
        bound, or no active-set Riccati method."""
        if self._act is self._no_act:
            return None
        nu = self.problem.nu
        return np.concatenate([self._act[nu:], self._act[-nu:]])

    def _qp_data(self) -> tuple:
        """This step's QP (w_lin, H, q, A, g, cost_lin, reference_angles, gains); a fused step without a clamped
        pass does not return it: the preparation Function gives it from the same inputs (on the steps whose
        sweep is not the QP's solution)."""
        if self._qp is None:
            assert self._qp_source is not None  # (set with _qp = None by the fused step)
            fn, args = self._qp_source
            self._qp = fn(*args)[:8]
        return self._qp

    def _linearisation(self, x: np.ndarray, t: float, warm: bool, off: np.ndarray,
                       act: np.ndarray | None) -> tuple:
        """Linearise for ``x`` at ``t`` (prepared now unless :meth:`prepare` did; the QP's data from
        :meth:`_qp_data`): (w_lin, A, reference) of the linearisation, the angle shift, the aligned
        measurement, the fused sweep's outputs (None unless fused: (w, excess or changes, cost, active set,
        path rows' excess of a clamped pass, clamped, drift)), the distance that made the plan be rebuilt from
        the measurement (None: it was not) and whether the step was shifted.

        With inputs on their bounds in the shifted plan (``act``), the fused step runs the clamped
        recursion of the active-set Riccati method with that set."""
        limit, replanned = self.values["reinit_distance"], None
        if self._prepared is None or self._prepared[0] != t:  # the fused step
            clamped = act is not None and self._whole_clamped is not None
            args = (act,) if clamped else ()
            shifted = self.shifted_step(t, warm)
            fresh = self._whole_clamped if clamped and self._whole_clamped is not None else self._whole
            cold = 0.0 if warm else 1.0  # (a shifted step or a replan is warm)
            if shifted:
                fused = self._whole_clamped_shifted if clamped else self._whole_shifted
                assert fused is not None and self._prep_shifted is not None  # (built with reuse_jacobians)
                outs = fused(self._w_prev, t, cold, x, off, *args, self._carry_A, self._carry_ref)
            else:
                outs = fresh(self._w_prev, t, cold, x, off, *args)
            far = outs[FUSED_OUTPUTS.index("jump")]
            if warm and not far[0] <= limit:  # far from the plan (NaN too): rebuild it from the measurement
                replanned, shifted = float(far[0]), False
                self._w_prev = self._replan(self._w_prev, outs[FUSED_OUTPUTS.index("x_al")])[0].copy()
                outs = fresh(self._w_prev, t, cold, x, off, *args)
            w_lin, A, ref, shift, x_al, w, check, cost, _, act_next, drift = outs[:len(FUSED_OUTPUTS)]
            self._prepared = None
            rows = None
            if clamped:
                rows, H, q, g, f_lin, angles, gains = outs[len(FUSED_OUTPUTS):]
                self._qp = (w_lin, H, q, A, g, f_lin, angles, gains)
            elif shifted and self._prep_shifted is not None:  # (always built when a step is shifted)
                self._qp, self._qp_source = None, (self._prep_shifted, (self._w_prev, t, cold, self._carry_A,
                                                                        self._carry_ref))
            else:
                self._qp, self._qp_source = None, (self._prep, (self._w_prev, t, cold))
            return (w_lin, A, ref), shift, x_al, (w, check, cost, act_next, rows, clamped, drift), replanned, shifted
        _, prepared, shifted = self._prepared  # prepared for this t by prepare()
        x_al, shift = self.problem.align_angles(x, prepared[6])
        jump = max(float(np.abs(x_al - prepared[0][:self._nx]).max()),
                   float(np.abs(prepared[4][self._gap_index]).max()))
        if warm and not jump <= limit:
            replanned = jump
            self._w_prev = self._replan(self._w_prev, x_al)[0].copy()
            self._carry_t = None  # (the rebuilt plan is far from where the kept Jacobians were evaluated)
            self.prepare(t, warm)
            _, prepared, shifted = self._prepared
            x_al, shift = self.problem.align_angles(x, prepared[6])
        self._prepared = None
        self._qp = prepared[:8]
        return (prepared[0], prepared[3], prepared[8]), shift, x_al, None, replanned, shifted

    def _feedback_phase(self, wbar: np.ndarray, shift: Any, x_al: np.ndarray, swept: Any, off: np.ndarray,
                        offset: np.ndarray | None, act: np.ndarray | None = None) -> Outcome:
        """The sweep, else the active-set Riccati passes, else the bounded QP (condensed or sparse)."""
        note = ""
        if swept is None:  # a prepared step: the sweep with its gains, or the clamped pass
            _, H, q, A, g, f_lin, _angles, gains = self._qp_data()
            if act is not None and self._resolve is not None:
                swept = (*self._resolve(act, gains[:self._gains_size], H, q, x_al, wbar, f_lin, off, A, g), True)
            else:
                swept = (*self._sweep(gains, x_al, wbar, H, q, f_lin, A, g, off), None, False)
        w, check, cost, act_next, rows, clamped = swept[:6]
        finite = math.isfinite(cost[0])  # (NaN: the QP solvers below say what is wrong)
        if finite and not clamped and check[0] <= 0.0:
            return Outcome(Status.SOLVED, 1, "Riccati solution, inequalities inactive", float(cost[0]),
                           w, wbar, shift)
        if finite and clamped and check[0] == 0.0:
            if rows[0] <= 0.0:
                return self._settled(w, act_next, 1, cost, wbar, shift)
            note = "active set settled, path constraints active; "
        _, H, q, A, g, f_lin, _angles, gains = self._qp_data()
        # the active-set passes, when inputs leave their bounds (path constraints alone: the QP)
        if self._resolve is not None and finite and not note and act_next.any():
            passes, limit = 1, self.values["active_set_iter"]
            act = act_next.copy()  # (a view of the buffer the next pass writes)
            while passes < limit:
                w, changes, cost, act_next, rows = self._resolve(act, gains[:self._gains_size], H, q, x_al,
                                                                 wbar, f_lin, off, A, g)
                passes += 1
                if changes[0] == 0.0 and math.isfinite(cost[0]):
                    if rows[0] <= 0.0:
                        return self._settled(w, act_next, passes, cost, wbar, shift)
                    note = f"active set settled in {passes} Riccati passes, path constraints active; "
                    break
                act = act_next.copy()
            else:
                note = f"active set not settled in {passes} Riccati passes; "
        if not (np.isfinite(q).all() and np.isfinite(H).all() and np.isfinite(A).all() and np.isfinite(g).all()):
            # (a QP solver given NaN raises and prints its matrices; the reference or the plan is not finite)
            return Outcome(Status.FAILED_FALLBACK, 0, "non-finite QP data (reference or linearisation)", np.nan,
                           wbar, wbar, shift)
        if self._condense is not None:
            out = self._solve_condensed(gains[:self._gains_size], x_al, wbar, H, q, f_lin, shift, offset)
        else:
            out = self._solve_sparse(wbar, H, q, A, g, f_lin, x_al, off, shift)
        out.message = note + out.message
        if out.status.ok and self._resolve is not None:  # the next step's first active set
            s = out.plan[self.transcription.si.ravel()] - np.tile(off, self.transcription.layout.N)
            bound = np.tile(self.problem.s_bound, self.transcription.layout.N) * (1 - 1e-9)
            self._pending = (out.plan, (s >= bound).astype(float) - (s <= -bound))
        return out

    def _settled(self, w: np.ndarray, act: np.ndarray, passes: int, cost: np.ndarray, wbar: np.ndarray,
                 shift: Any) -> Outcome:
        """The solution of an active-set Riccati pass whose active set did not change."""
        self._pending = (w, act.copy())
        clamped = int(np.count_nonzero(act))
        return Outcome(Status.SOLVED, passes, f"active-set Riccati: {clamped} inputs on their bounds "
                       f"({passes} pass{'es' if passes > 1 else ''})", float(cost[0]), w, wbar, shift)

    def _solve_sparse(self, wbar: np.ndarray, H: np.ndarray, q: np.ndarray, A: np.ndarray, g: np.ndarray,
                      f_lin: np.ndarray, x_al: np.ndarray, off: np.ndarray, shift: Any) -> Outcome:
        """The general QP (CasADi conic plugin ``qp_solver``), its KKT conditions checked."""
        try:
            w, cost, primal, dual = self._feedback(wbar, H, q, A, g, x_al, off)
        except RuntimeError as err:  # the QP plugin refused its data
            return Outcome(Status.FAILED_FALLBACK, 1, f"QP solver raised: {str(err)[-300:]}", np.nan, wbar, wbar,
                           shift)
        finite = bool(np.all(np.isfinite(w)) and np.isfinite(primal[0]) and np.isfinite(dual[0]))
        tol = RTI_KKT_TOL * (1.0 + float(np.abs(q).max()))
        message = f"QP KKT residuals: primal {primal[0]:.2e}, dual {dual[0]:.2e}"
        # The embedded QP cannot certify infeasibility to us, so a failed KKT check is a failure.
        if not (finite and primal[0] <= RTI_KKT_TOL and dual[0] <= tol):
            return Outcome(Status.FAILED_FALLBACK, 1, message, np.nan, wbar, wbar, shift)
        return Outcome(Status.SOLVED, 1, message, float(f_lin[0] + cost[0]), w, wbar, shift)

    def _solve_condensed(self, gains: np.ndarray, x_al: np.ndarray, wbar: np.ndarray, H: np.ndarray,
                         q: np.ndarray, f_lin: np.ndarray, shift: np.ndarray,
                         offset: np.ndarray | None = None) -> Outcome:
        """The input-bounded QP condensed onto the inputs, solved by DAQP (warm: its last working set)."""
        condense, rollout = self._condense, self._rollout
        assert condense is not None and rollout is not None  # built whenever this path is taken
        Hc, gc, lo, hi = condense(gains, H, q, x_al, wbar)
        if offset is not None:  # bounds on the torque the plant feels (fresh arrays: the views stay intact)
            moved = np.tile(offset, self.transcription.layout.N)
            lo, hi = lo + moved, hi + moved
        n = gc.size
        Hm = Hc.reshape(n, n)
        try:
            if self._daqp is None:
                import daqp

                self._daqp = daqp.Model()
                self._daqp.setup(Hm, gc, self._daqp_empty[0], hi, lo, self._daqp_empty[1])
                self._daqp.settings = {"iter_limit": self.values["max_qp_iter"]}
            else:
                self._daqp.update(H=Hm, f=gc, bupper=hi, blower=lo)
            du, _, flag, info = self._daqp.solve()
        except Exception as err:  # a singular or non-finite Hessian
            self._daqp = None
            return Outcome(Status.FAILED_FALLBACK, 1, f"DAQP raised {type(err).__name__}: {err}", np.nan,
                           wbar, wbar, shift)
        iterations = int(info.get("iterations", 1))
        word = DAQP_WORDS.get(int(flag), "unknown")
        message = f"condensed QP (DAQP exit flag {flag}: {word}, {iterations} iterations)"
        status = DAQP_STATUS.get(int(flag), Status.FAILED_FALLBACK)
        if not status.ok or not np.all(np.isfinite(du)):
            self._daqp = None  # forget a working set that failed
            return Outcome(Status.FAILED_FALLBACK, iterations, message, np.nan, wbar, wbar, shift)
        w, cost = rollout(gains, x_al, wbar, np.clip(du, lo, hi), H, q, f_lin)
        return Outcome(status, iterations, message, float(cost[0]), w, wbar, shift)

    def keep(self, plan: Any) -> None:
        """Store (a copy of) the plan to shift on the next step; plans of :meth:`solve` are buffer views.
        The active set of the step's solution goes with it (none with a fallback guess), and so do its
        Jacobians and reference for a shifted next step, with the plan's drift from the linearisation point."""
        self._w_prev = plan.copy()
        pending, self._pending = self._pending, None
        self._act = pending[1] if pending is not None and pending[0] is plan and pending[1].any() else self._no_act
        lin, self._linearised = self._linearised, None
        if not self._reuse or lin is None or lin[0] is not plan:  # a fallback guess: the next step evaluates all
            self._carry_t = None
            return
        _, A, ref, w_lin, shifted, t, drift = lin
        if drift is None:
            idx = self._drift_index
            drift = float(np.abs(plan[idx] - w_lin[idx]).max()) if idx.size else 0.0
        if not shifted:  # every Jacobian was evaluated at this step's linearisation point
            self._drifts.clear()
        self._drifts.append(drift)
        np.copyto(self._carry_A, A)
        np.copyto(self._carry_ref, ref)
        self._carry_t = t

    def unpack(self, plan: Any) -> tuple[np.ndarray, np.ndarray]:
        """Predicted states and inputs of a plan."""
        return self.transcription.unpack(plan)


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
