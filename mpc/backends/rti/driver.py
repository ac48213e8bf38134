"""The RTI's per-step driver: :class:`RTIBackend`, the real-time iteration behind the skeleton.

A step shifts the kept plan and linearises there (the preparation, or
:meth:`RTIBackend.prepare` ahead of the measurement), then from the measured
state runs, in order, until one solves the QP: the Riccati sweep (its
inequalities inactive), the active-set Riccati passes (inputs clamped on their
bounds, started from the kept plan's set shifted by one stage), the bounded QP
(condensed by DAQP: onto the inputs, a torque-rate limit's rows as general rows,
or with other path rows onto the inputs and slacks, all path rows general rows;
or sparse by the conic plugin). A measurement or a plan far
from the shifted plan (``reinit_distance``) rebuilds the plan from the
measurement first. :meth:`RTIBackend.keep` stores the accepted plan with its
active set and, for a shifted next step, its Jacobians, reference and drift.
The Functions come from :func:`.build.build_functions`.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Mapping

import numpy as np

from ...casadi_tools import Buffered
from ...contract import Status
from ...options import Option, OptionTable
from ...problem import TrackingProblem
from ..base import Backend, Outcome
from ..daqp import DAQP_SOLVED, DAQP_STATUS, DAQP_WORDS
from . import build
from .build import BOUNDED_QP_METHODS, RTI_QP_SOLVERS, build_functions

# Bound by assignment, not by import: CPython 3.11 compiles a method call on an imported name
# (FUSED_OUTPUTS.index, on every fused step) without its LOAD_METHOD fast path.
FUSED_OUTPUTS = build.FUSED_OUTPUTS
#: KKT tolerance with which an RTI QP counts as solved (scaled variables).
RTI_KKT_TOL = 1e-6


class RTIBackend(Backend):
    """Real-time iteration (see :mod:`mpc.backends.rti`)."""

    options = OptionTable(
        bounded_qp=Option(str, "auto", "how the QP is solved when the active-set Riccati method has not settled "
                          "(active_set_iter) or path constraints are active at its solution: 'condensed' (dense, "
                          "by DAQP, warm started: onto the N nu inputs, a torque-rate limit's rows as general rows; "
                          "with other path rows onto the inputs and slacks, all path rows as general rows, the "
                          "exported C step's QP, when those are at most 200 variables), 'sparse' (the sparse QP by "
                          "the conic plugin qp_solver), or 'auto' (condensed up to N = 30)",
                          choices=BOUNDED_QP_METHODS),
        qp_solver=Option(str, "auto", "CasADi conic plugin for the sparse QP (bounded_qp='sparse', or a QP not "
                         "condensed: N > 30, more than 200 inputs and slacks); 'auto': osqp with a torque-rate "
                         "limit, else daqp with soft state bounds, else hpipm",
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
                               "by one stage and evaluate only the last stage's (the gaps, the cost and the path "
                               "constraints are always evaluated at the new plan; the horizon reference is shifted "
                               "on every exact next sample); False: evaluate every Jacobian on every step"),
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
        fns = build_functions(problem, self.values, self.options)
        # a torque-rate limit: the active-set Riccati passes hold it (codes +-2, mpc.backends.rti.riccati)
        self._rate = fns.rate
        self.transcription = fns.transcription
        lay = self.transcription.layout
        self._nx = problem.nx
        self._A_sp = fns.A_sp
        self._reuse_map = fns.reuse_map
        self._drift_index = fns.drift_index
        self._gap_index = fns.gap_index
        self._gains_size = fns.gains_size
        #: The conic plugin of the sparse QP (``qp_solver`` with "auto" resolved).
        self.qp_solver = fns.qp_solver
        self.solver = fns.solver
        # the condensed input-bound QP (DAQP's settings under "condensed")
        self.solver_options = fns.solver_options
        self._prep = Buffered(fns.prep)
        self._prep_shifted = Buffered(fns.prep_shifted) if fns.prep_shifted is not None else None
        self._feedback = Buffered(fns.feedback)
        self._sweep = Buffered(fns.sweep)
        self._whole = Buffered(fns.whole)
        self._whole_clamped = Buffered(fns.whole_clamped) if fns.whole_clamped is not None else None
        self._whole_shifted = Buffered(fns.whole_shifted) if fns.whole_shifted is not None else None
        self._whole_clamped_shifted = (Buffered(fns.whole_clamped_shifted)
                                       if fns.whole_clamped_shifted is not None else None)
        self._resolve = Buffered(fns.resolve) if fns.resolve is not None else None
        self._condense = Buffered(fns.condense) if fns.condense is not None else None
        self._rollout = Buffered(fns.rollout) if fns.rollout is not None else None
        # the same with the torque-rate rows (a rate limit, no other path constraints)
        self._condense_rate = Buffered(fns.condense_rate) if fns.condense_rate is not None else None
        self._rollout_rate = Buffered(fns.rollout_rate) if fns.rollout_rate is not None else None
        # the sparse QP condensed onto the inputs and slacks, all its path rows general rows (other path rows)
        self._condense_path = Buffered(fns.condense_path) if fns.condense_path is not None else None
        self._rollout_path = Buffered(fns.rollout_path) if fns.rollout_path is not None else None
        self._replan = Buffered(fns.replan)
        self._reference = Buffered(fns.horizon_reference)
        n = lay.N * lay.nu
        self._no_offset = np.zeros(problem.nu)
        self._dt, self._reuse, self._reuse_drift = problem.config.dt, self.values["reuse_jacobians"], \
            self.values["reuse_drift"]
        self._daqp_empty = (np.zeros((0, n)), np.zeros(n, dtype=np.int32))
        self._daqp: Any = None  # the DAQP workspace, set up on the first condensed QP (warm started after)
        self.reset()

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
        # The last linearisation's horizon reference (a copy) and its time (None: none kept), which the next
        # sample shifts; for a shifted step also the kept plan's Jacobians (a copy), its time, and the plan's
        # drift on each step since the oldest Jacobian in use was evaluated.
        self._carry_ref = np.zeros(self._prep.f.nnz_out(8))
        self._ref_t: float | None = None
        self._carry_A = np.zeros(self._A_sp.nnz())
        self._carry_t: float | None = None
        self._drifts: deque[float] = deque(maxlen=max(lay.N - 1, 1))  # (stage 0's Jacobian is N - 1 steps old)
        self._linearised: tuple | None = None  # (plan, A, reference, w_lin, shifted, t, drift) of the last solve

    def shifted_step(self, t: float, warm: bool) -> bool:
        """True when the step at ``t`` reuses the previous step's Jacobians and reference (option
        reuse_jacobians): an exact next sample of a kept solution whose plan drifted by at most reuse_drift."""
        return (warm and self._carry_t is not None and abs(t - self._carry_t - self._dt) <= 1e-9 * self._dt
                and sum(self._drifts) <= self._reuse_drift)

    def previous_reference(self, t: float) -> np.ndarray:
        """The horizon reference one sample before ``t``, which the preparation for ``t`` shifts: the kept one
        when ``t`` is its exact next sample, else evaluated at t - dt."""
        if self._ref_t is not None and abs(t - self._ref_t - self._dt) <= 1e-9 * self._dt:
            return self._carry_ref
        return self._reference(t - self._dt)[0]

    def prepare(self, t: float, warm: bool) -> None:
        """Shift and linearise for time ``t`` (and factorise, on the Riccati path); shifted when
        :meth:`shifted_step`."""
        if self.shifted_step(t, warm):
            assert self._prep_shifted is not None  # (a step is shifted only with reuse_jacobians)
            self._prepared = (t, self._prep_shifted(self._w_prev, t, 0.0, self._carry_A, self._carry_ref), True)
        else:
            self._prepared = (t, self._prep(self._w_prev, t, 0.0 if warm else 1.0, self.previous_reference(t)),
                              False)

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
        measurement, the fused sweep's outputs (None unless fused: (w, its kkt_violation (excess or changes),
        cost, next active set, path rows' excess of a clamped pass, clamped, drift)), the distance that made the
        plan be rebuilt from the measurement (None: it was not) and whether the step was shifted.

        With inputs on their bounds in the shifted plan (``act``), the fused step runs the clamped
        recursion of the active-set Riccati method with that set."""
        limit, replanned = self.values["reinit_distance"], None
        if self._prepared is None or self._prepared[0] != t:  # the fused step
            clamped = act is not None and self._whole_clamped is not None
            args = (act,) if clamped else ()
            shifted = self.shifted_step(t, warm)
            fresh = self._whole_clamped if clamped and self._whole_clamped is not None else self._whole
            cold = 0.0 if warm else 1.0  # (a shifted step or a replan is warm)
            ref_prev = self._carry_ref if shifted else self.previous_reference(t)
            if shifted:
                fused = self._whole_clamped_shifted if clamped else self._whole_shifted
                assert fused is not None and self._prep_shifted is not None  # (built with reuse_jacobians)
                outs = fused(self._w_prev, t, cold, x, off, *args, self._carry_A, ref_prev)
            else:
                outs = fresh(self._w_prev, t, cold, x, off, *args, ref_prev)
            far = outs[FUSED_OUTPUTS.index("plan_jump")]
            if warm and not far[0] <= limit:  # far from the plan (NaN too): rebuild it from the measurement
                replanned, shifted = float(far[0]), False
                self._w_prev = self._replan(self._w_prev, outs[FUSED_OUTPUTS.index("x_al")])[0].copy()
                outs = fresh(self._w_prev, t, cold, x, off, *args, ref_prev)
            w_lin, A, ref, shift, x_al, w, violation, cost, _, act_next, drift = outs[:len(FUSED_OUTPUTS)]
            self._prepared = None
            rows = None
            if clamped:
                rows, H, q, g, f_lin, angles, gains = outs[len(FUSED_OUTPUTS):]
                self._qp = (w_lin, H, q, A, g, f_lin, angles, gains)
            elif shifted and self._prep_shifted is not None:  # (always built when a step is shifted)
                self._qp, self._qp_source = None, (self._prep_shifted, (self._w_prev, t, cold, self._carry_A,
                                                                        self._carry_ref))
            else:
                self._qp, self._qp_source = None, (self._prep, (self._w_prev, t, cold, ref_prev))
            return ((w_lin, A, ref), shift, x_al, (w, violation, cost, act_next, rows, clamped, drift), replanned,
                    shifted)
        _, prepared, shifted = self._prepared  # prepared for this t by prepare()
        x_al, shift = self.problem.align_angles(x, prepared[6])
        plan_jump = max(float(np.abs(x_al - prepared[0][:self._nx]).max()),
                        float(np.abs(prepared[4][self._gap_index]).max()))
        if warm and not plan_jump <= limit:
            replanned = plan_jump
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
        w, violation, cost, act_next, rows, clamped = swept[:6]
        finite = math.isfinite(cost[0])  # (NaN: the QP solvers below say what is wrong)
        if finite and not clamped and violation[0] <= 0.0:
            return Outcome(Status.SOLVED, 1, "Riccati solution, inequalities inactive", float(cost[0]),
                           w, wbar, shift)
        if finite and clamped and violation[0] == 0.0:
            if rows[0] <= 0.0:
                return self._settled(w, act_next, 1, cost, wbar, shift)
            note = "active set settled, path constraints active; "
        if finite and not clamped and self._rate is not None:  # the sweep's first active set, rate bounds too
            act_next = self._violated_codes(w, off)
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
        condense, rollout = ((self._condense, self._rollout) if self._condense is not None else
                             (self._condense_rate, self._rollout_rate))
        if self._condense_path is not None and self._rollout_path is not None:
            out = self._solve_path_qp(gains[:self._gains_size], x_al, wbar, H, q, A, g, f_lin, off, shift)
        elif condense is not None and rollout is not None:
            out = self._solve_condensed(condense, rollout, gains[:self._gains_size], x_al, wbar, H, q, f_lin,
                                        shift, offset)
        else:
            out = self._solve_sparse(wbar, H, q, A, g, f_lin, x_al, off, shift)
        out.message = note + out.message
        if out.status.ok and self._resolve is not None:  # the next step's first active set
            self._pending = (out.plan, self._active_codes(out.plan, off))
        return out

    def _violated_codes(self, w: np.ndarray, off: np.ndarray) -> np.ndarray:
        """The first active set of the passes after a sweep under a rate limit: each input on the bound it
        exceeds most (+-1 torque, +-2 rate; the rule of :meth:`RiccatiAlgebra.next_codes`, evaluated here on
        the few steps that need it rather than in every sweep)."""
        ms, rate = self.transcription, self._rate
        assert rate is not None  # (with a rate limit only)
        s = w[ms.si]
        over_t = np.where(np.isfinite(self.problem.s_bound), np.abs(s - off) - self.problem.s_bound, -np.inf)
        over_r = np.abs(s - w[ms.xi[:-1][:, rate.last]]) - rate.bound
        code = np.where((over_r > 0) & (over_r > over_t), 2.0, np.where(over_t > 0, 1.0, 0.0))
        direction = np.where(code == 2.0, np.sign(s - w[ms.xi[:-1][:, rate.last]]), np.sign(s - off))
        return (code * direction).ravel()

    def _active_codes(self, plan: np.ndarray, off: np.ndarray) -> np.ndarray:
        """The active set of a QP solution (to 1e-9 of a bound): +-1 on a torque bound, else +-2 on a rate
        bound, 0 free."""
        ms = self.transcription
        s = plan[ms.si] - off
        bound = self.problem.s_bound * (1 - 1e-9)
        codes = (s >= bound).astype(float) - (s <= -bound)
        if self._rate is not None:
            change = plan[ms.si] - plan[ms.xi[:-1][:, self._rate.last]]
            rb = self._rate.bound * (1 - 1e-6)  # (the sparse QP solvers hold a row to about 1e-8)
            codes = np.where(codes != 0, codes, 2.0 * ((change >= rb).astype(float) - (change <= -rb)))
        return codes.ravel()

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

    def _solve_condensed(self, condense: Buffered, rollout: Buffered, gains: np.ndarray, x_al: np.ndarray,
                         wbar: np.ndarray, H: np.ndarray, q: np.ndarray, f_lin: np.ndarray, shift: np.ndarray,
                         offset: np.ndarray | None = None) -> Outcome:
        """The QP condensed onto the inputs (``condense``: its input bounds, and with a torque-rate limit its
        rate rows as general rows), solved by DAQP (warm: its last working set), rolled out by ``rollout``."""
        Hc, gc, lo, hi, *rate_rows = condense(gains, H, q, x_al, wbar)
        if offset is not None:  # bounds on the torque the plant feels (fresh arrays: the views stay intact)
            moved = np.tile(offset, self.transcription.layout.N)
            lo, hi = lo + moved, hi + moved
        n = gc.size
        C = None
        if rate_rows:  # rlo <= C du <= rhi after the bounds (C column-major in the buffer)
            C = np.ascontiguousarray(rate_rows[0].reshape(n, n).T)
            lo, hi = np.concatenate([lo, rate_rows[1]]), np.concatenate([hi, rate_rows[2]])
        du, status, iterations, message = self._dense_qp(Hc.reshape(n, n), gc, C, lo, hi)
        message = f"condensed QP{' with the rate rows' if rate_rows else ''} ({message})"
        if du is None:
            return Outcome(status, iterations, message, np.nan, wbar, wbar, shift)
        w, cost = rollout(gains, x_al, wbar, np.clip(du, lo[:n], hi[:n]), H, q, f_lin)
        return self._rolled_out(status, iterations, message, w, cost, wbar, shift)

    def _solve_path_qp(self, gains: np.ndarray, x_al: np.ndarray, wbar: np.ndarray, H: np.ndarray, q: np.ndarray,
                       A: np.ndarray, g: np.ndarray, f_lin: np.ndarray, off: np.ndarray, shift: np.ndarray) -> Outcome:
        """The sparse QP condensed onto the inputs and slacks z (:func:`.sparse_qp.sparse_qp_functions`, the
        exported C step's QP): its bounds and its path rows C z <= d, solved by DAQP (warm), rolled out."""
        assert self._condense_path is not None and self._rollout_path is not None  # (built for this step)
        Hz, gz, C, d, lo, hi = self._condense_path(gains, H, q, x_al, wbar, A, g, off)
        n, m = gz.size, d.size
        # (C row-major in the buffer; the general rows one-sided: d above, nothing below)
        lower, upper = np.concatenate([lo, np.full(m, -np.inf)]), np.concatenate([hi, d])
        z, status, iterations, message = self._dense_qp(Hz.reshape(n, n), gz, C.reshape(m, n), lower, upper)
        message = f"sparse QP condensed with its path rows ({message})"
        if z is None:  # (DAQP's infeasible is INFEASIBLE_FALLBACK, as the C step's dual method's)
            return Outcome(status, iterations, message, np.nan, wbar, wbar, shift)
        w, cost = self._rollout_path(gains, x_al, wbar, z, H, q, f_lin)
        return self._rolled_out(status, iterations, message, w, cost, wbar, shift)

    @staticmethod
    def _rolled_out(status: Status, iterations: int, message: str, w: np.ndarray, cost: np.ndarray,
                    wbar: np.ndarray, shift: np.ndarray) -> Outcome:
        """The outcome of a condensed QP's solution rolled out: a failure where the plan or its cost is not
        finite (numbers beyond double range; the C step's "non-finite solution")."""
        if not (math.isfinite(cost[0]) and np.isfinite(w).all()):
            return Outcome(Status.FAILED_FALLBACK, iterations, f"{message}; non-finite solution", np.nan, wbar,
                           wbar, shift)
        return Outcome(status, iterations, message, float(cost[0]), w, wbar, shift)

    def _dense_qp(self, Hm: np.ndarray, f: np.ndarray, C: np.ndarray | None, lo: np.ndarray,
                  hi: np.ndarray) -> tuple[np.ndarray | None, Status, int, str]:
        """min 1/2 z' Hm z + f' z with lo <= (z, C z) <= hi by DAQP, warm started from its last working set (one
        workspace: a controller condenses one kind of QP): (z or None on a failure, the status of DAQP's exit
        flag, its iterations, a message)."""
        n = f.size
        rows = C is not None
        if C is None:
            C, sense = self._daqp_empty
        else:
            sense = np.zeros(n + C.shape[0], dtype=np.int32)
        try:
            if self._daqp is None:
                import daqp

                self._daqp = daqp.Model()
                self._daqp.setup(Hm, f, C, hi, lo, sense)
                self._daqp.settings = {"iter_limit": self.values["max_qp_iter"]}
            else:
                self._daqp.update(H=Hm, f=f, A=C if rows else None, bupper=hi, blower=lo)
            z, _, flag, info = self._daqp.solve()
        except Exception as err:  # a singular or non-finite Hessian
            self._daqp = None
            return None, Status.FAILED_FALLBACK, 1, f"DAQP raised {type(err).__name__}: {err}"
        iterations = int(info.get("iterations", 1))
        message = f"DAQP exit flag {flag}: {DAQP_WORDS.get(int(flag), 'unknown')}, {iterations} iterations"
        status = DAQP_STATUS.get(int(flag), Status.FAILED_FALLBACK)
        if status is Status.INFEASIBLE_FALLBACK and _has_feasible_point(C, lo, hi, sense):
            # (DAQP's infeasible on data near double range, where the constraints do hold: the C step's QP
            # methods solve it; not proven infeasible, a numerical failure)
            status = Status.FAILED_FALLBACK
            message = f"{message}, but the constraints hold at a point (a numerical failure)"
        if not status.ok or not np.all(np.isfinite(z)):
            self._daqp = None  # forget a working set that failed
            return None, status if not status.ok else Status.FAILED_FALLBACK, iterations, message
        return z, status, iterations, message

    def keep(self, plan: Any) -> None:
        """Store (a copy of) the plan to shift on the next step; plans of :meth:`solve` are buffer views.
        The active set of the step's solution goes with it (none with a fallback guess), and so do its
        Jacobians and reference for a shifted next step, with the plan's drift from the linearisation point."""
        self._w_prev = plan.copy()
        pending, self._pending = self._pending, None
        self._act = pending[1] if pending is not None and pending[0] is plan and pending[1].any() else self._no_act
        lin, self._linearised = self._linearised, None
        if lin is not None:  # the reference does not depend on the plan: the next sample shifts it in any case
            np.copyto(self._carry_ref, lin[2])
            self._ref_t = lin[5]
        if not self._reuse or lin is None or lin[0] is not plan:  # a fallback guess: the next step evaluates all
            self._carry_t = None
            return
        _, A, _, w_lin, shifted, t, drift = lin
        if drift is None:
            idx = self._drift_index
            drift = float(np.abs(plan[idx] - w_lin[idx]).max()) if idx.size else 0.0
        if not shifted:  # every Jacobian was evaluated at this step's linearisation point
            self._drifts.clear()
        self._drifts.append(drift)
        np.copyto(self._carry_A, A)
        self._carry_t = t

    def unpack(self, plan: Any) -> tuple[np.ndarray, np.ndarray]:
        """Predicted states and inputs of a plan."""
        return self.transcription.unpack(plan)


def _has_feasible_point(C: np.ndarray, lo: np.ndarray, hi: np.ndarray, sense: np.ndarray) -> bool:
    """Whether lo <= (z, C z) <= hi holds at some z: DAQP on the projection of 0 onto that set, each bounded
    variable and each row of C scaled by its largest finite bound (at least 1): z = d y, row j of C d over
    r_j (min 1/2 |y|^2: well scaled whatever the QP's objective, and a bound of 1e8 beside one of 1 does not
    blur the small one as one common scale would; the scaled set is empty when the set is)."""
    import daqp

    m, n = C.shape
    bounded = len(lo) - m  # DAQP's simple bounds on the first variables, then the rows of C
    size = np.maximum(1.0, np.fmax(np.abs(np.where(np.isfinite(lo), lo, 0.0)),
                                   np.abs(np.where(np.isfinite(hi), hi, 0.0))))
    d = np.ones(n)
    d[:bounded] = size[:bounded]
    scaled = C * d[None, :] / size[bounded:, None]
    _, _, flag, _ = daqp.solve(np.eye(n), np.zeros(n), scaled, hi / size, lo / size, sense.copy())
    return int(flag) in DAQP_SOLVED
