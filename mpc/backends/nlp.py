"""The NLP backend: full solves of the multiple-shooting NLP with IPOPT, fatrop or CasADi's sqpmethod.

One class (:class:`NLPBackend`) holds the logic; one small subclass per
solver declares its plugin, option table and status map:

- :class:`IpoptBackend`: interior point, exact Hessian; warm started from the
  previous solution and multipliers (``warm_start_init_point``);
- :class:`FatropBackend`: structure-exploiting interior point
  (``structure_detection="auto"``, the equality list);
- :class:`SqpBackend`: sqpmethod with the qrqp QP solver.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, ClassVar, Mapping

import casadi as ca
import numpy as np

from ..casadi_tools import Buffered, Deadline
from ..contract import Status
from ..errors import SolverTimeout
from ..options import Option, OptionTable, merge_options
from ..problem import TrackingProblem
from ..transcription import MultipleShooting
from .base import Backend, Outcome

#: Options every NLP solver takes (declared once; targets per plugin).
NLP_OPTIONS = OptionTable(
    max_iter=Option(int, 100, "iteration cap (0: evaluate the start only)",
                    target={"ipopt": "ipopt.max_iter", "fatrop": "fatrop.max_iter", "sqpmethod": "max_iter"}),
    tol=Option(float, 1e-6, "convergence tolerance",
               target={"ipopt": "ipopt.tol", "fatrop": "fatrop.tol", "sqpmethod": ("tol_pr", "tol_du")}),
)
#: Default wall-clock bound of one solve in s (a 30 Hz MPC step takes milliseconds).
MAX_WALL_TIME = 5.0
_INTERIOR_POINT = NLP_OPTIONS.extend(
    mu_init=Option(float, 1e-3, "initial barrier parameter (small: warm start)",
                   target={"ipopt": "ipopt.mu_init", "fatrop": "fatrop.mu_init"}),
    warm_start=Option(bool, True, "start from the previous solution's multipliers (ipopt: warm_start_init_point)"),
    jit=Option(bool, False, "compile the NLP functions with CasADi's JIT (needs a C compiler)", target="jit"),
)


class NLPBackend(Backend):
    """Full solve of the NLP of :class:`mpc.transcription.MultipleShooting` with a CasADi ``nlpsol`` plugin.

    Its class attributes (besides those of :class:`Backend`) follow.

    Attributes
    ----------
    plugin : str
        The ``nlpsol`` plugin.
    status_map : mapping
        The solver's return statuses -> :class:`Status`. SOLVED_INEXACT
        entries are used only when the iterate is feasible (else
        FAILED_FALLBACK); a status not in the map is SOLVED when the solver
        reports success, else FAILED_FALLBACK; a non-finite iterate always fails.
    """

    plugin: ClassVar[str]
    status_map: ClassVar[Mapping[str, Status]]
    #: Rebuild the solver after a failure with non-finite numbers (solvers that keep state between calls).
    rebuild_after_nan: ClassVar[bool] = False
    #: Readable words for return statuses that are bare codes (fatrop's "0", "1").
    status_words: ClassVar[Mapping[str, str]] = {}
    #: Run each solve under a :class:`mpc.casadi_tools.Deadline` of option ``max_wall_time`` (solvers
    #: that cannot bound their own time).
    needs_deadline: ClassVar[bool] = False

    def __init__(self, problem: TrackingProblem, values: Mapping[str, Any]) -> None:
        super().__init__(problem, values)
        ms = self.transcription = MultipleShooting(problem)
        nx, nw = problem.nx, ms.layout.nw
        w_prev, t, cold = ca.SX.sym("w_prev", nw), ca.SX.sym("t"), ca.SX.sym("cold")
        X_ref, U_ff = problem.horizon_reference(t)
        angles = [int(i) for i in problem.angle_indices]
        # Reference, parameters and initial guess of a step in one Function call.
        prep = ca.Function("nlp_prep", [w_prev, t, cold],
                           [ca.vertcat(ca.vec(X_ref), ca.vec(U_ff), t), ms.guess(w_prev, X_ref, U_ff, cold),
                            X_ref[angles, 0]], ["w_prev", "t", "cold"], ["p", "w0", "reference_angles"])
        self._prep = Buffered(prep)
        self._zero_x, self._zero_g = np.zeros(nw), np.zeros(ms.lbg.size)
        self._nx = nx
        nlp = {"x": ms.w, "p": ms.p, "f": ms.f, "g": ms.g}
        opts = merge_options({"expand": True, "print_time": False},
                             self.options.solver_options(self.values, self.plugin), self.plugin_options())
        if self.values.get("jit"):
            opts.update({"compiler": "shell", "jit_options": {"flags": ["-O2"], "verbose": False}})
        self.solver_options = opts
        self._nlp = nlp
        self._deadline = Deadline() if self.needs_deadline and self.values.get("deadline", True) else None
        self._make_solver()
        self._names_in = [self.solver.name_in(i) for i in range(self.solver.n_in())]
        self._names_out = [self.solver.name_out(i) for i in range(self.solver.n_out())]
        self.reset()

    def plugin_options(self) -> dict[str, Any]:
        """The plugin's fixed options (merged into the declared ones)."""
        return {}

    def _make_solver(self) -> None:
        """(Re)build the nlpsol and its buffered call."""
        self.solver = ca.nlpsol("nmpc", self.plugin, self._nlp, self.solver_options)
        self._call = Buffered(self.solver)
        self._poisoned = False

    def reset(self) -> None:
        """Forget the previous solution and multipliers (and a solver left poisoned by non-finite numbers)."""
        if self._poisoned:
            self._make_solver()
        self._w_prev = np.zeros(self.transcription.layout.nw)
        self._lam_x, self._lam_g = self._zero_x.copy(), self._zero_g.copy()

    def solve(self, x: np.ndarray, t: float, warm: bool, offset: np.ndarray | None = None) -> Outcome:
        """One full solve from the shifted previous solution (or the reference when cold)."""
        ms, nx = self.transcription, self._nx
        p, w0, ref_angles = self._prep(self._w_prev, t, 0.0 if warm else 1.0)
        if self._poisoned and np.all(np.isfinite(p)):
            self._make_solver()
        x, shift = self.problem.align_angles(x, ref_angles)
        w0 = w0.copy()
        w0[:nx] = x
        lbw, ubw = ms.lbw.copy(), ms.ubw.copy()
        lbw[:nx] = ubw[:nx] = x
        if offset is not None:  # bounds on the torque the plant feels, v = u + d
            si = ms.si
            lbw[si] += offset
            ubw[si] += offset
            w0[si] = np.clip(w0[si], lbw[si], ubw[si])
        use_duals = warm and self.values.get("warm_start", False)
        lam_x, lam_g = (self._lam_x, self._lam_g) if use_duals else (self._zero_x, self._zero_g)
        args = {"x0": w0, "p": p, "lbx": lbw, "ubx": ubw, "lbg": ms.lbg, "ubg": ms.ubg,
                "lam_x0": lam_x, "lam_g0": lam_g}
        guess = (w0, None, None)
        inputs = tuple(args[n] for n in self._names_in)
        try:
            if self._deadline is None:
                values = self._call(*inputs)
            else:
                values = self._deadline(self._call, inputs, self.values["max_wall_time"])
            out = dict(zip(self._names_out, values))
            stats = self._call.stats()
        except SolverTimeout as err:
            self._make_solver()  # the abandoned call still holds the old one
            self._lam_x, self._lam_g = self._zero_x.copy(), self._zero_g.copy()
            return Outcome(Status.FAILED_FALLBACK, 0,
                           f"{self.plugin}: {err} (max_wall_time); the solve was abandoned and the solver rebuilt "
                           f"({self.plugin} cannot be interrupted: the abandoned call keeps a core busy)",
                           np.nan, guess, guess, shift)
        except RuntimeError as err:  # a failing callback, NaN in a function
            return Outcome(Status.FAILED_FALLBACK, 0, f"exception: {err}", np.nan, guess, guess, shift)
        w = out["x"].copy()
        status = self.classify(stats, w, p, x, offset)
        if not status.ok and self.rebuild_after_nan and not (np.all(np.isfinite(w)) and np.all(np.isfinite(p))):
            # fatrop keeps state between calls: after non-finite numbers every later solve failed (also
            # after reset); the solver is rebuilt before the next solve with finite numbers
            self._poisoned = True
        iters, message = int(stats.get("iter_count", 0)), str(stats.get("return_status", ""))
        if message in self.status_words:
            message = f"{self.plugin} return code {message}: {self.status_words[message]}"
        if not status.ok:
            return Outcome(status, iters, message, np.nan, guess, guess, shift)
        plan = (w, out["lam_x"].copy(), out["lam_g"].copy())
        return Outcome(status, iters, message, float(out["f"][0]), plan, guess, shift)

    def classify(self, stats: Mapping[str, Any], w: np.ndarray, p: np.ndarray, x: np.ndarray,
                 offset: np.ndarray | None = None) -> Status:
        """The :class:`Status` of a solve from the solver's statistics (see ``status_map``)."""
        ret = str(stats.get("return_status", ""))
        status = self.status_map.get(ret)
        if status is None and "nfeasib" in ret:
            status = Status.INFEASIBLE_FALLBACK
        if status is Status.INFEASIBLE_FALLBACK:
            return status
        if not np.all(np.isfinite(w)):
            return Status.FAILED_FALLBACK
        if status is None:
            return Status.SOLVED if stats.get("success", False) else Status.FAILED_FALLBACK
        if status is Status.SOLVED_INEXACT and not self.transcription.feasible(w, p, x, offset=offset):
            return Status.FAILED_FALLBACK
        return status

    def seed(self, w: np.ndarray) -> None:
        """Store the decision vector ``w`` as the plan to shift (the multipliers of the last solution kept)."""
        self.keep((w, None, None))

    def keep(self, plan: Any) -> None:
        """Store the plan (and its multipliers, when it is a solution)."""
        w, lam_x, lam_g = plan
        self._w_prev = w
        if lam_x is not None:
            self._lam_x, self._lam_g = lam_x, lam_g

    def unpack(self, plan: Any) -> tuple[np.ndarray, np.ndarray]:
        """Predicted states and inputs of a plan."""
        return self.transcription.unpack(plan[0])


class IpoptBackend(NLPBackend):
    """IPOPT (interior point, exact Hessian)."""

    plugin = "ipopt"
    options = _INTERIOR_POINT.extend(
        acceptable_tol=Option(float, 1e-5, "tolerance for 'solved to acceptable level'",
                              target="ipopt.acceptable_tol"),
        max_wall_time=Option(float, MAX_WALL_TIME, "wall-clock bound of one solve in s (a failure when hit)",
                             target="ipopt.max_wall_time"),
    )
    status_map = {
        "Solve_Succeeded": Status.SOLVED,
        "Maximum_WallTime_Exceeded": Status.FAILED_FALLBACK,
        "Solved_To_Acceptable_Level": Status.SOLVED_INEXACT,
        "Maximum_Iterations_Exceeded": Status.SOLVED_INEXACT,
        "Search_Direction_Becomes_Too_Small": Status.SOLVED_INEXACT,
        "Infeasible_Problem_Detected": Status.INFEASIBLE_FALLBACK,
    }

    def plugin_options(self) -> dict[str, Any]:
        ipopt = {"print_level": 0, "sb": "yes", "bound_relax_factor": 0.0}  # bounds (torque, slack >= 0) hold exactly
        if self.values["warm_start"]:
            ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                          "warm_start_mult_bound_push": 1e-9, "warm_start_slack_bound_push": 1e-9})
        return {"ipopt": ipopt}


class FatropBackend(NLPBackend):
    """fatrop (structure-exploiting interior point)."""

    plugin = "fatrop"
    options = _INTERIOR_POINT.extend(
        max_wall_time=Option(float, MAX_WALL_TIME, "wall-clock bound of one solve in s (fatrop has none: the "
                             "solve runs in a worker thread and is abandoned when it is hit, a failure)"),
        deadline=Option(bool, True, "run each solve under max_wall_time in a worker thread; False: call fatrop "
                        "directly, unbounded (it can hang), about 10-20 % faster a step (the worker runs on "
                        "another core)"),
    )
    needs_deadline = True
    status_map = {"0": Status.SOLVED}
    status_words = {"0": "solved", "1": "stopped before convergence (iteration cap or a failed step)"}
    rebuild_after_nan = True

    def plugin_options(self) -> dict[str, Any]:
        return {"structure_detection": "auto", "equality": self.transcription.equality,
                "fatrop": {"print_level": 0}, "debug": False}


class SqpBackend(NLPBackend):
    """CasADi's sqpmethod with the qrqp QP solver."""

    plugin = "sqpmethod"
    options = NLP_OPTIONS.extend(max_iter=replace(NLP_OPTIONS["max_iter"], default=50),
                                 tol=replace(NLP_OPTIONS["tol"], default=1e-8, help="primal and dual tolerance"))
    status_map = {
        "Solve_Succeeded": Status.SOLVED,
        "Maximum_Iterations_Reached": Status.SOLVED_INEXACT,
        "Search_Direction_Becomes_Too_Small": Status.SOLVED_INEXACT,
    }

    def plugin_options(self) -> dict[str, Any]:
        return {"qpsol": "qrqp", "print_header": False, "print_iteration": False, "print_status": False,
                "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
                "error_on_fail": False}
