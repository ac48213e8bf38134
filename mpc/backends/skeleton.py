"""One controller skeleton for every MPC; solver backends plug in behind it.

:class:`MPCController` owns the contract of a step, once for every backend:

1. the state check (size from the model, finite) and the time check;
2. the warm-start clock: a step counts as the next sample of the stored plan
   when t is one dt after the last step, to :data:`WARM_START_JITTER` of a
   sample (the reference is always evaluated at t itself);
3. the backend's solve (angle alignment to the reference's branch happens
   there, where the reference is evaluated, and the shift comes back);
4. bound honouring: inputs beyond their bound by no more than the backend's
   own tolerance are put on the bound and the message says so; larger
   excesses are failures;
5. the failure policy: a failed solve returns the next input of the shifted
   previous plan (the backend's guess, whose tail is the feedforward, inside
   the bounds), counts the failure and keeps that guess as the plan, so that
   consecutive failures walk along the last good plan; ``on_failure="raise"``
   raises :class:`mpc.base.SolverFailure`;
6. the :class:`mpc.base.StepResult`, with the plan reported in the angle
   branch of the measured state.

Offset-free tracking: ``step(x, t, disturbance=d)`` takes an estimate of an
input disturbance d (one per input, N m; the plant feels u + d, e.g. from
:mod:`mpc.estimation`). The prediction becomes x+ = F(x, u + d) and the
feedforward target u_ff - d. Written in the torque the plant feels, v = u + d,
that is the nominal problem with the input bounds moved to
-limit + d <= v <= limit + d: every backend solves for v with its bounds moved
by d (nothing else changes, so the warm start stays valid while d changes),
and the skeleton returns u = v - d (the plan's inputs too).

The drive (``MPCConfig.input_delay``, ``actuator_time_constant``,
``torque_rate_limit``; :mod:`mpc.actuation`), once for every backend: the
skeleton keeps the commands in flight, the applied torques of the lag and the
last command (:class:`mpc.actuation.DeadTime`), hands the backend the
prediction state at t + input_delay (the measured state predicted over the
delay with the commands in flight, then the lag's torques and the last
command) and solves for time t + input_delay, so the plan's first input is the
one that acts when it arrives. The first input is held to the rate limit
against the last command (a solver excess beyond round-off, e.g. of OSQP's
soft rows, is taken off and the message says so). The plan
reported has the robot's states only.

Thread safety: a controller serialises its calls (``step``, ``prepare``,
``reset`` take one lock), so one controller stepped from two threads gives
each call a whole step; two controllers run in parallel. Controllers cannot be
pickled (their compiled solvers live in this process): rebuild them from their
configuration in another process.

The backends (:mod:`mpc.backends`) build their solvers from a
:class:`mpc.problem.TrackingProblem` and implement ``solve`` (and, for the
real-time iteration, ``prepare``).
"""

from __future__ import annotations

import threading
import time
from typing import Any, Mapping

import numpy as np

from models.reference import Reference
from models.robot import Robot
from models.validation import check_vector

from ..actuation import DeadTime
from ..config import MPCConfig
from ..contract import Status, StepResult, check_state
from ..errors import SolverFailure
from ..problem import TrackingProblem
from .base import Backend

FAILURE_POLICIES = ("fallback", "raise")
#: Clock jitter, as a fraction of dt, up to which a step still counts as the next sample (warm start).
WARM_START_JITTER = 0.25


class MPCController:
    """The step skeleton shared by :class:`mpc.NonlinearMPC` and :class:`mpc.LinearMPC`.

    Parameters
    ----------
    backend_class : type of Backend
    model : Robot
    reference : Reference
    config : MPCConfig, optional
    options : mapping, optional
        Options of the backend (its ``options`` table).
    on_failure : {"fallback", "raise"}
    owner : str
        How option errors name the controller.
    problem : TrackingProblem-like, optional
        A ready problem with the tracking problem's interface (e.g. :class:`mpc.path_problem.PathFollowingProblem`)
        instead of the ``TrackingProblem(model, reference, config)`` built here.

    Attributes
    ----------
    name : str
    problem : TrackingProblem
    model : Robot
        The controller's model (``problem.model``).
    config : MPCConfig
        The configuration resolved against the model (sizes checked, defaults filled in).
    backend : Backend
    options : dict
        The validated options.
    on_failure : str
    failures : int
        Failed solves since construction or the last :meth:`reset`.
    """

    name = "mpc"

    def __init__(self, backend_class: type[Backend], model: Robot, reference: Reference | None,
                 config: MPCConfig | None = None, options: Mapping[str, Any] | None = None,
                 on_failure: str = "fallback", owner: str = "the controller", problem: Any = None) -> None:
        config = MPCConfig() if config is None else config
        values = backend_class.options.validate(options, owner)
        if on_failure not in FAILURE_POLICIES:
            raise ValueError(f"on_failure={on_failure!r}: expected one of {FAILURE_POLICIES}")
        if problem is None:
            if reference is None:
                raise TypeError("a reference is needed (or a ready problem)")
            problem = TrackingProblem(model, reference, config)
        self.problem = problem
        self.model = self.problem.model
        self.config, self.on_failure, self.options = self.problem.config, on_failure, values
        self.backend = backend_class(self.problem, values)
        angles = self.problem.angle_indices
        self._angles = int(angles[0]) if angles.size == 1 else angles  # an int indexes faster
        self._limit = self.problem.torque_limit
        self._bounded = bool(np.any(np.isfinite(self._limit)))
        # one bound for every input: compare with a scalar (the hot path of every step)
        self._uniform_limit = float(self._limit[0]) if np.all(self._limit == self._limit[0]) else None
        self.failures = 0
        self._t_prev: float | None = None
        # the drive the controller models (mpc.actuation): None without one (the step is as before)
        config = self.config
        self._drive = DeadTime(self.problem.actuator, config) if (
            config.input_delay > 0 or self.problem.actuator.augmented) else None
        self._delay = config.input_delay
        self._nx_robot = self.problem.nx_robot
        self._rate_step = None if config.torque_rate_limit is None else np.asarray(config.torque_rate_limit) * config.dt
        # One step at a time: the solvers and their buffers are not re-entrant (IPOPT crashed, OSQP
        # returned wrong inputs when one controller was stepped from two threads); concurrent calls wait.
        self._lock = threading.Lock()
        self.reset()

    def __getstate__(self) -> dict:
        raise TypeError(f"{type(self).__name__} holds compiled solvers and cannot be pickled; rebuild it in the "
                        "other process from its model, reference, config and options "
                        "(mpc.registry.make_controller)")

    def reset(self) -> None:
        """Forget the warm start (the next step starts from reference and feedforward) and the failure count."""
        with self._lock:
            self.backend.reset()
            self._t_prev = None
            self.failures = 0
            if self._drive is not None:
                self._drive.reset()

    def seed(self, plan: np.ndarray, t: float) -> None:
        """Take the decision vector ``plan`` (the backend's transcription's layout) as the plan of the sample
        before ``t``: the step at ``t`` starts from it shifted by one sample (a warm start of your own)."""
        self.backend.seed(np.asarray(plan, dtype=float).copy())
        self._t_prev = t - self.config.dt

    def _warm(self, t: float) -> bool:
        """True when ``t`` is one sample after the stored plan (to a quarter sample of clock jitter)."""
        return self._t_prev is not None and \
            abs((t - self._t_prev) - self.config.dt) < WARM_START_JITTER * self.config.dt

    def _excess(self, u_pred: np.ndarray) -> float:
        """Largest excess of |u_pred| over its bound (<= 0: inside)."""
        if self._uniform_limit is not None:
            return float(np.abs(u_pred).max()) - self._uniform_limit
        return float((np.abs(u_pred) - self._limit).max())

    def _wheel_speed_report(self, x_pred: np.ndarray) -> str:
        """What a fallback plan does to the wheel-speed limit (a soft row of the solved problems, not of a
        fallback): '' when it keeps it."""
        W, limit = self.problem.wheel_matrix, self.config.wheel_speed_limit
        if W is None or not np.isfinite(limit):
            return ""
        over = float(np.abs(x_pred @ W.T).max()) - limit  # the measured state (row 0) and the fallback's plan
        return "" if over <= 0 else (f"; the wheel speeds (measured, or of the fallback plan) exceed "
                                     f"wheel_speed_limit by {over:.3g} rad/s: the fallback cannot keep the limit")

    def _rate_held(self, u_pred: np.ndarray, last: np.ndarray | None, message: str) -> tuple[np.ndarray, str]:
        """The plan with its first input within the rate limit of the last command (and within the bounds)."""
        if last is None:
            return u_pred, message
        step = self._rate_step
        assert step is not None  # (called with a rate limit only)
        if (np.abs(u_pred[0] - last) <= step).all():  # (the common case, without the clips' cost)
            return u_pred, message
        u0 = np.clip(u_pred[0], last - step, last + step)
        if self._bounded:
            u0 = np.clip(u0, -self._limit, self._limit)
        excess = float(np.abs(u0 - u_pred[0]).max())
        if excess > 0:
            u_pred[0] = u0
            if excess > 1e-9 * float(step.max()):
                message = f"{message}; the first input moved by {excess:.2g} N m onto the torque-rate limit"
        return u_pred, message

    def prepare(self, t: float) -> None:
        """Preparation phase for time ``t`` before the measurement arrives (real-time iteration only)."""
        if not self.backend.supports_prepare:
            raise ValueError(f"prepare() is the preparation phase of solver='rti' (the real-time iteration); "
                             f"{self.name} has none")
        _, t = check_state(np.zeros(self._nx_robot), t, self._nx_robot)
        with self._lock:
            self.backend.prepare(t + self._delay, self._warm(t))

    def step(self, x: np.ndarray, t: float, disturbance: np.ndarray | None = None) -> StepResult:
        """Inputs to hold over [t, t + dt) for the measured (or estimated) state ``x``.

        ``x`` may carry its angles in any 2 pi branch; the plan is unwrapped
        against the reference and reported back in the branch of ``x``.
        ``disturbance``: an estimate of the input disturbance d (nu, N m; the
        plant feels u + d), used for offset-free tracking (module docstring).
        """
        with self._lock:
            return self._step(x, t, disturbance)

    def _step(self, x: np.ndarray, t: float, disturbance: np.ndarray | None = None) -> StepResult:
        t_start = time.perf_counter()
        x, t = check_state(x, t, self._nx_robot)
        d = offset = None
        if disturbance is not None:
            d = check_vector("disturbance", disturbance, self.problem.nu)
            offset = d / self.problem.u_scale
        backend = self.backend
        drive = self._drive
        if drive is None:
            out = backend.solve(x, t, self._warm(t), offset)
        else:  # the plan starts where its first input acts (module docstring)
            feedforward = applied = None
            if drive.cold:  # a drive that was following the reference (mpc.actuation.DeadTime)
                X_ref, U_ff = (np.asarray(a) for a in self.problem.horizon_reference(t))
                feedforward = U_ff[:, 0]
                lag = self.problem.actuator.lag_index
                applied = None if lag is None else X_ref[lag, 0]
            out = backend.solve(drive.start(x, feedforward, d, applied), t + self._delay, self._warm(t), offset)
        status, message = out.status, out.message
        excess = 0.0
        if status.ok:
            x_pred, u_pred = backend.unpack(out.plan)
            if d is not None:  # the plan holds the torque the plant feels, v = u + d
                u_pred -= d
            if self._bounded:
                excess = self._excess(u_pred)
                if excess > 0 and np.any(np.abs(u_pred).max(axis=0) - self._limit
                                         > backend.bound_tolerance(out.plan)):
                    status = Status.FAILED_FALLBACK
                    message = f"{message}; inputs exceed the bound by {excess:.3g} N m"
        if status.ok:
            backend.keep(out.plan)
            cost = out.cost
        else:
            self.failures += 1
            if self.on_failure == "raise":
                raise SolverFailure(f"{self.name} failed at t={t:.4f} s: {message}")
            # The guess (shifted previous plan, else the feedforward) becomes the stored plan, so
            # consecutive failures keep walking along the last good plan (its tail is the feedforward).
            backend.keep(out.guess)
            x_pred, u_pred = backend.unpack(out.guess)
            if d is not None:
                u_pred -= d
            cost = float("nan")
            excess = self._excess(u_pred) if self._bounded else 0.0
            message = f"{message}{self._wheel_speed_report(x_pred)}"
        self._t_prev = t
        if excess > 0:  # a solution: within the backend's tolerance (checked above), round-off put on the bound;
            u_pred = np.clip(u_pred, -self._limit, self._limit)  # a fallback: the guess clipped (the feedforward)
            message = (f"{message}; inputs within {excess:.1e} N m of the bound put on it" if status.ok else
                       f"{message}; the fallback's inputs clipped to the bound (by up to {excess:.2g} N m)")
        x_pred[:, self._angles] -= out.shift
        if drive is not None:
            x_pred = x_pred[:, :self._nx_robot]
            if self._rate_step is not None:
                u_pred, message = self._rate_held(u_pred, drive.last, message)
            drive.sent(u_pred[0])
        return StepResult(u=u_pred[0].copy(), status=status, solve_time=time.perf_counter() - t_start,
                          iterations=int(out.iterations), x_pred=x_pred, u_pred=u_pred, cost=float(cost), t=t,
                          message=str(message), failures=self.failures)
