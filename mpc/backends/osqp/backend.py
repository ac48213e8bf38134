"""The OSQP backend of the linearised MPC: :class:`OSQPBackend` and its options :data:`OSQP_OPTIONS`.

A step updates the numbers of the QP built by :class:`~mpc.backends.osqp.qp.LTVQP`
(the formulation: :mod:`mpc.backends.osqp`) for the measured state and time,
warm starts OSQP from the shifted previous solution and solves; far from the
reference it solves again along the rollout of the shifted plan
(``far_linearisation``); the result is classified into the shared
:class:`mpc.contract.Status`.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
import osqp
import scipy.sparse as sparse

from ...contract import Status
from ...options import Option, OptionTable
from ...problem import TrackingProblem
from ..base import Backend, Outcome
from .calls import OSQPCalls
from .qp import LTVQP, OSQP_INFTY

__all__ = ["MAX_BOUND_EXCESS", "OSQP_OPTIONS", "OSQPBackend"]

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
# scaling: OSQP's default is 10 passes; the QP's variables are scaled here already (state_scale, u_scale),
# and OSQP repeats every pass on every step's matrix update, so more passes cost time on every step without
# saving ADMM iterations.

#: OSQP's status names by value (osqp.SolverStatus's): the LMPC's messages name the status by them, in Python
#: and in the exported C (mpc.export.lmpc_c writes this table).
OSQP_STATUS_NAMES = {int(s): s.name for s in osqp.SolverStatus}
#: Largest torque excess over a bound, as a fraction of it, that is taken as OSQP's round-off (clipped and
#: reported); a larger one is a failure. (A tighter cap failed steps of a kidnapped robot whose excess lay
#: within OSQP's own tolerance.)
MAX_BOUND_EXCESS = 0.05
#: The plan of a step whose QP data are not finite: the last plan, shifted (see OSQPBackend.unpack).
_SHIFT_LAST_PLAN = ("shift-last-plan",)


class OSQPBackend(Backend, LTVQP):
    """The LTV QP of :mod:`mpc.backends.osqp`, set up once in OSQP and updated in place every step.

    Attributes
    ----------
    scale : ndarray (nx,)
        Units of the state error in the QP (:func:`mpc.backends.osqp.state_scale`).
    solver : osqp.OSQP
        The OSQP workspace (a new one after :meth:`reset`).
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
        Backend.__init__(self, problem, values)
        LTVQP.__init__(self, problem)  # the layout, data Functions and templates (:mod:`.qp`)
        self.solver_options = {"verbose": False, "adaptive_rho": True,
                               **self.options.solver_options(self.values, "osqp")}
        self._fresh = False
        self.reset()  # sets OSQP up

    def _setup_osqp(self) -> None:
        """(Re)create the OSQP workspace from the QP's templates (on reset, after OSQP was given bad numbers)."""
        P_csc, q, A_csc = self._templates
        self.solver = osqp.OSQP()
        self.solver.setup(P_csc, q, A_csc, np.zeros(self._nrows), np.zeros(self._nrows), **self.solver_options)
        self._qp = OSQPCalls(self.solver)
        self._fresh = True  # as set up: reset() need not set it up again (until a step hands it numbers)

    # ------------------------------------------------------------------ stepping
    def reset(self) -> None:
        """Forget the warm start and set OSQP up afresh: a reset backend solves as a freshly built one.

        The next step starts from reference and feedforward, linearised along the reference. OSQP's
        workspace is created again from the QP's templates (:meth:`_setup_osqp`, replacing ``solver``):
        OSQP adapts its step size rho during a run (``adaptive_rho``) and keeps more of a run in its
        workspace, and setting rho back to its initial value alone still left later inputs different
        from a fresh controller's.
        """
        if not self._fresh:  # (the controller's reset right after the backend's own: set up once)
            self._setup_osqp()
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
        self._fresh = False  # (OSQP's workspace is handed this step's numbers below)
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
            self._l[self._soft_rows0], self._u[self._soft_rows0] = -OSQP_INFTY, OSQP_INFTY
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
        if self._general_rows is not None and not self._linearise_constraints(t, w0, x_al, st):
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
        message = OSQP_STATUS_NAMES.get(int(info.status_val), str(info.status))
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
                # the shifted plan kept a kidnapped robot from returning)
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
        (solved for w itself, a robot metres off got torques well beyond their bound). ``reason``: why the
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
        if self._general_rows is not None and not self._linearise_constraints(t, w0, x_al, lin, rollout):
            return Outcome(Status.FAILED_FALLBACK, spent, "non-finite constraint linearisation at the plan's "
                           "rollout", math.nan, guess, guess, shift)
        P_tpl, q, A_tpl = self._templates
        A = sparse.csc_matrix((self._Ax, A_tpl.indices, A_tpl.indptr), shape=A_tpl.shape)
        P = sparse.csc_matrix((self._Px, P_tpl.indices, P_tpl.indptr), shape=P_tpl.shape)  # upper triangle
        w_bar = w0.copy()
        Aw, Pw = A @ w_bar, P @ w_bar + P.T @ w_bar - P.diagonal() * w_bar
        l_step = np.where(self._l <= -OSQP_INFTY, -OSQP_INFTY, self._l - Aw)  # (free rows stay free)
        u_step = np.where(self._u >= OSQP_INFTY, OSQP_INFTY, self._u - Aw)
        error = self._qp.update(l_step, u_step, self._Ax, None if self._fixed_P else self._Px) or \
            self._qp.update_q(q + Pw)
        if error:
            self._setup_osqp()
            return Outcome(Status.FAILED_FALLBACK, spent, f"OSQP update error {error} (solver set up afresh)",
                           math.nan, guess, guess, shift)
        if self.values["warm_start"]:
            self._qp.warm_start(np.zeros_like(w_bar), y0)
        dw, y, info = self._qp.solve()
        message = OSQP_STATUS_NAMES.get(int(info.status_val), str(info.status))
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
        N, nx, mc = self.config.horizon, self._nx, self._mc
        S = w0[self._si]                                       # (N, nu)
        U = self._u_ff + S * self.problem.u_scale
        if rollout is None:
            X_nl, Z_ltv = self._plan_rollouts(x_al, U.ravel(), w0[:nx], S.ravel(), stage.ravel())
            rollout = X_nl.reshape(N + 1, nx), Z_ltv.reshape(N + 1, nx)  # column-major (nx, N + 1) = (N + 1, nx)
        X, Z = rollout
        last = np.r_[0:N, N - 1]                               # points 0..N-1: the stages; N: the terminal state
        ts = t + self.config.dt * np.arange(N + 1)
        assert self._general_rows is not None  # built whenever there are general rows
        rhs, J = self._general_rows(X.ravel(), U[last].ravel(), ts, Z.ravel(), S[last].ravel())
        if not (np.isfinite(rhs).all() and np.isfinite(J).all()):
            return False
        rhs = rhs.reshape(N + 1, mc)                           # column-major (mc, N + 1)
        self._Ax[self._jx_pos] = J.ravel()[self._jx_src]
        self._u[self._g_rows] = np.minimum(rhs[:N], OSQP_INFTY)
        self._u[self._t_rows] = np.minimum(rhs[N], OSQP_INFTY)
        self._u[self._g_rows[0, self._state_rows0]] = OSQP_INFTY  # at z_0 (fixed) the rows without u are constants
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

        OSQP's own is eps_abs + eps_rel max(1, |w|): relative to the largest row, so with a large state
        error (a robot metres off the path) it called torque excesses of many times the bound round-off;
        the cap (in scaled torque units, 5 % of the bound) keeps it round-off.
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
