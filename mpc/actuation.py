"""The drive as the controllers see it: dead time, actuator lag and torque-rate limits (issue 22).

:class:`ActuatorModel` turns the robot's model into the prediction model of
:class:`mpc.problem.TrackingProblem` when ``MPCConfig`` declares a drive:

- **actuator lag** (``actuator_time_constant`` T): the applied torques a are
  extra states, a' = (u - a) / T, the command u is the input and the robot is
  driven by a. The command feedforward is the one that makes the lagged torque
  equal the inverse-dynamics torque tau_ff: u_ff = tau_ff + T d tau_ff / dt
  (the derivative by AD of the reference's torque; held over a sample, the
  torque's zero-order-hold rule and its derivative at the sample's midpoint);
- **torque-rate limit** (``torque_rate_limit`` r): the last command p is an
  extra state (p+ = u), so that |u_k - u_{k-1}| <= r dt is a constraint
  h(x, u) <= 0 of stage k (the first input against the last one sent, held in
  the measured state), (u - p) / (r dt) - 1 <= 0 relative to the limit: hard
  rows of the multiple-shooting NLP (always feasible: the torque bounds hold
  the last command), soft rows of the general mechanism of
  :mod:`mpc.constraints` in OSQP's constraint matrix, and for the RTI a bound
  that its active-set Riccati passes clamp (an input on it follows its last
  command, :mod:`mpc.backends.rti.riccati`); p enters no cost, so the RTI's
  unclamped Riccati sweep is the one without the limit;
- **dead time** (``input_delay`` = (n + f) dt): :class:`DeadTime` keeps the
  commands in flight and predicts the state over the delay with them (a
  fractional delay first holds the oldest one over f dt), so the plan starts
  where its first input acts. The step skeleton (:class:`mpc.backends.MPCController`)
  does this once for every backend.

The extra states come after the robot's: z = [x; a (lag); p / u_scale (rate limit)].
The last command has no weight (it is tracked through the robot's states). With a
lag the cost's R weighs the applied torque a, the torque that drives the robot
as u does without a lag, against its reference (:meth:`ActuatorModel.applied_reference`),
and the command u only by ``COMMAND_WEIGHT`` R, which keeps the QP's input
Hessian definite: the command may lead the torque it asks for, so the lagged
loop recovers from an offset nearly as the unlagged one does (R on the command
instead slows the recovery by the lag; docs/guide/sim_to_real.md has the numbers).
"""

from __future__ import annotations

import math
from collections import deque

import casadi as ca
import numpy as np

from models.actuation import DELAY_TOLERANCE
from models.integrate import STEP_RULES, discrete_map
from models.robot import Robot

from .casadi_tools import Buffered
from .config import MPCConfig

#: With a lag: the weight of the command, as a fraction of R (which weighs the applied torque).
COMMAND_WEIGHT = 0.01


class ActuatorModel:
    """The robot's model with the declared drive: its state, discrete map and extra labels.

    Parameters
    ----------
    model : Robot
    config : MPCConfig
        Resolved against ``model`` (its per-input fields one value per input).
    u_scale : array (nu,)
        The inputs' units (:class:`mpc.problem.TrackingProblem`): the last command is a state in
        these units (p / u_scale, numbers of order one like the scaled inputs: the QPs stay well scaled).

    Attributes
    ----------
    nx_robot, nu, nx : int
        The robot's states, the inputs, and the prediction model's states (the robot's plus the extras).
    time_constant, rate_limit : ndarray (nu,) or None
    lag_index, last_index : slice or None
        Where the applied torques and the last command sit in the prediction state.
    augmented : bool
        True when the prediction state has extras.
    """

    def __init__(self, model: Robot, config: MPCConfig, u_scale: np.ndarray) -> None:
        self.model, self.config = model, config
        self.u_scale = np.asarray(u_scale, dtype=float)
        self.nx_robot, self.nu = model.nx, model.nu
        self.time_constant = None if config.actuator_time_constant is None else \
            np.asarray(config.actuator_time_constant, dtype=float)
        self.rate_limit = None if config.torque_rate_limit is None else np.asarray(config.torque_rate_limit, float)
        n = self.nx_robot
        self.lag_index = None if self.time_constant is None else slice(n, n + self.nu)
        n += 0 if self.time_constant is None else self.nu
        self.last_index = None if self.rate_limit is None else slice(n, n + self.nu)
        n += 0 if self.rate_limit is None else self.nu
        self.nx = n
        self.augmented = self.nx > self.nx_robot

    @property
    def state_labels(self) -> tuple[str, ...]:
        """The prediction state's labels: the robot's, then ``applied_<input>``, then ``last_<input>``."""
        extra: list[str] = []
        if self.lag_index is not None:
            extra += [f"applied_{u}" for u in self.model.input_labels]
        if self.last_index is not None:
            extra += [f"last_{u}" for u in self.model.input_labels]
        return (*self.model.state_labels, *extra)

    def driven(self, z: ca.SX, u: ca.SX) -> ca.SX:
        """The torque that drives the robot in prediction state ``z`` under command ``u`` (symbolic)."""
        return u if self.lag_index is None else z[self.nx_robot:self.nx_robot + self.nu]

    def continuous(self, z: ca.SX, u: ca.SX) -> ca.SX:
        """z' of the robot and the lag (the last-command states have no rate: they jump, see :meth:`discrete_map`)."""
        x = z[:self.nx_robot]
        rates = [self.model.forward(x, self.driven(z, u))]
        if self.time_constant is not None:
            rates.append((u - self.driven(z, u)) / ca.DM(self.time_constant))
        if self.last_index is not None:
            rates.append(ca.SX.zeros(self.nu))
        return ca.vertcat(*rates)

    def discrete_map(self, dt: float, method: str, steps: int) -> ca.Function:
        """``(z, u) -> z_next`` over one sample with u held: the robot's :func:`models.discrete_map` without
        extras; with them the same rule on the robot and the lag, and p_next = u."""
        if not self.augmented:
            return discrete_map(self.model, dt, method, steps)
        z, u = ca.SX.sym("z", self.nx), ca.SX.sym("u", self.nu)
        zn = z
        for _ in range(steps):
            zn = STEP_RULES[method](self.continuous, zn, u, dt / steps)
        if self.last_index is not None:
            zn = ca.vertcat(zn[:self.last_index.start], u / ca.DM(self.u_scale))
        return ca.Function(f"{method}_{steps}_drive", [z, u], [zn], ["x", "u"], ["x_next"])

    def extend_reference(self, state: ca.SX, torque: ca.SX, previous_command: ca.SX) -> ca.SX:
        """A reference column of the prediction state: the robot's ``state``, the applied ``torque``
        (lag), the ``previous_command`` (rate limit)."""
        parts = [state]
        if self.lag_index is not None:
            parts.append(torque)
        if self.last_index is not None:
            parts.append(previous_command / ca.DM(self.u_scale))
        return ca.vertcat(*parts)

    def command_feedforward(self, held: ca.Function, torque_rate: ca.Function, dt: float) -> ca.Function:
        """``t -> u_cmd``: the held feedforward ``held(t)`` plus T times the inverse-dynamics torque's rate
        ``torque_rate`` at the sample's midpoint (u = tau + T tau', the lag's inverse)."""
        t = ca.SX.sym("t")
        u = held(t)
        if self.time_constant is not None:
            u = u + ca.DM(self.time_constant) * torque_rate(t + 0.5 * dt)
        return ca.Function("command_feedforward", [t], [u], ["t"], ["u_ff"])

    def applied_reference(self, command: ca.Function, held: ca.Function, dt: float) -> ca.Function:
        """``t -> a_ref``: the applied torque at the start of the sample from ``t`` whose mean over the
        sample, under the held ``command(t)``, is the held torque ``held(t)`` (the lag's exact solution
        a(t + s) = u + (a - u) exp(-s / T) averaged over dt; None without a lag). The robot's reference
        is driven by the held torque, so this is the applied torque consistent with it: weighting a
        against the continuous torque at the sample instead biased the loop by ~1e-6 m."""
        t = ca.SX.sym("t")
        if self.time_constant is None:
            raise ValueError("applied_reference: the model declares no actuator lag")
        T = self.time_constant
        gain = ca.DM(dt / (T * -np.expm1(-dt / T)))  # dt / (T (1 - exp(-dt / T)))
        u = command(t)
        return ca.Function("applied_reference", [t], [u - gain * (u - held(t))], ["t"], ["a_ref"])

    def weights(self, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The stage weights of the prediction state and the input: ``Q`` (nx, already padded with zeros for
        the extra states) and ``R`` of the robot; with a lag R moves to the applied torque and the command
        keeps ``COMMAND_WEIGHT`` R (module docstring)."""
        if self.lag_index is None:
            return Q, R
        Q = np.array(Q, dtype=float)
        Q[self.lag_index, self.lag_index] = R
        return Q, COMMAND_WEIGHT * np.asarray(R, dtype=float)

    def rate_rows(self, dt: float) -> ca.Function | None:
        """``(z, u, t) -> [(u - p) / (r dt) - 1; (p - u) / (r dt) - 1]`` (<= 0: within the limit), None without one."""
        if self.last_index is None:
            return None
        assert self.rate_limit is not None  # (with last_index)
        z, u, t = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu), ca.SX.sym("t")
        step = ca.DM(self.rate_limit * dt)
        change = (u - ca.DM(self.u_scale) * z[self.last_index]) / step
        return ca.Function("torque_rate_limit", [z, u, t], [ca.vertcat(change - 1, -change - 1)],
                           ["x", "u", "t"], ["h"])


class DeadTime:
    """The commands in flight and the drive's state as the controller knows them; the start of each plan.

    Built by the step skeleton when the configuration declares a drive. Per
    step: :meth:`start` gives the prediction state at t + input_delay (the
    measured state predicted over the delay with the commands in flight, the
    applied torques of the lag, the last command), :meth:`sent` records the
    command returned. Before the first command after :meth:`reset`, the
    commands in flight and the last command are taken as the command feedforward
    at t and the lag's torque as the reference's inverse-dynamics torque (a
    drive that was following the reference).

    Parameters
    ----------
    actuator : ActuatorModel
    config : MPCConfig
        Resolved.
    """

    def __init__(self, actuator: ActuatorModel, config: MPCConfig) -> None:
        self.actuator, self.dt = actuator, config.dt
        ratio = config.input_delay / config.dt
        whole = math.floor(ratio + DELAY_TOLERANCE)
        fraction = ratio - whole
        self.delay = config.input_delay
        self.samples, self.fraction = int(whole), (0.0 if abs(fraction) < DELAY_TOLERANCE else float(fraction))
        #: Holds of one sample [t_k, t_k + dt): (duration, index into [in flight..., new command]).
        self.in_flight_count = self.samples + (1 if self.fraction > 0 else 0)
        holds = [(self.fraction * self.dt, 0), ((1 - self.fraction) * self.dt, 1)] if self.fraction > 0 else \
            [(self.dt, 0)]
        self._sample_holds = [h for h in holds if h[0] > 0]
        nu, nxr = actuator.nu, actuator.nx_robot
        T = actuator.time_constant
        self._decay = None if T is None else {h: np.exp(-h / T) for h, _ in self._sample_holds}
        # The prediction over the delay, in one Function: (x, a, U in flight, u_last, d) -> z0.
        x, a, d, u_last = (ca.SX.sym(n, m) for n, m in (("x", nxr), ("a", nu), ("d", nu), ("u_last", nu)))
        U = ca.SX.sym("U", nu, max(self.in_flight_count, 1))
        y = x if T is None else ca.vertcat(x, a + d)
        rates = _RobotLag(actuator)
        durations = ([self.fraction * self.dt] if self.fraction > 0 else []) + [self.dt] * self.samples
        steps, rule = config.integrator_steps, STEP_RULES[config.integrator]
        for j, h in enumerate(durations):
            for _ in range(steps):
                y = rule(rates, y, U[:, j] + d, h / steps)
        z0 = [y]
        if actuator.last_index is not None:
            z0.append((u_last + d) / ca.DM(actuator.u_scale))
        # one buffered call per step (a plain CasADi call from Python costs about 16 us, a buffered one 0.1 us)
        self._predict = Buffered(ca.Function("dead_time", [x, a, U, u_last, d], [ca.vertcat(*z0)]))
        # without a delay or a lag the prediction state is [x; (u_last + d) / u_scale]: no call needed
        self._trivial = not durations and T is None
        self._inv_scale = 1.0 / np.asarray(actuator.u_scale, dtype=float)
        self._zero = np.zeros(nu)
        self.reset()

    def reset(self) -> None:
        """Forget the commands sent (the next :meth:`start` is a cold start)."""
        self._queue: deque[np.ndarray] = deque(maxlen=max(self.in_flight_count, 1))
        # the commands in flight, oldest first, one per row: C order, so that the flat view is CasADi's
        # column-major nu x n matrix (no copy per step)
        self._flight = np.zeros((max(self.in_flight_count, 1), self.actuator.nu))
        self._applied: np.ndarray | None = None
        self._last: np.ndarray | None = None

    def start(self, x: np.ndarray, feedforward: np.ndarray | None, d: np.ndarray | None,
              applied: np.ndarray | None = None) -> np.ndarray:
        """The prediction state at t + input_delay from the measured robot state ``x`` at t.

        ``feedforward``: the command feedforward at t, used for what was not sent yet (cold start);
        ``applied``: the lag's torque then (the reference's inverse-dynamics torque; default the
        feedforward); ``d``: the input disturbance (the plan holds the torque the plant feels, u + d).
        """
        if self._last is None:
            assert feedforward is not None, "a cold start needs the feedforward"
            ff = np.asarray(feedforward, dtype=float).ravel()
            self._queue.extend([ff] * self.in_flight_count)
            self._flight[:self.in_flight_count] = ff
            self._applied = ff.copy() if applied is None else np.asarray(applied, dtype=float).ravel().copy()
            self._last = ff.copy()
        assert self._applied is not None and self._last is not None  # (set together on the cold start)
        if self._trivial:
            last = self._last if d is None else self._last + d
            return np.concatenate((x, last * self._inv_scale)) if self.actuator.last_index is not None else x.copy()
        # (a copy: the buffer is overwritten by the next call)
        return self._predict(x, self._applied, self._flight.ravel(), self._last,
                             self._zero if d is None else d)[0].copy()

    @property
    def cold(self) -> bool:
        """True before the first command after a reset."""
        return self._last is None

    @property
    def last(self) -> np.ndarray | None:
        """The last command sent (None before the first)."""
        return self._last

    def sent(self, u: np.ndarray) -> None:
        """Record command ``u`` (for [t, t + dt)): the queue moves, the lag's torque advances over the sample."""
        commands = [*self._queue, u]  # the sample applies the oldest in flight (and the next) or u itself
        if self._decay is not None:
            a = self._applied
            for h, j in self._sample_holds:
                c = commands[j]
                a = c + (a - c) * self._decay[h]
            self._applied = a
        if self.in_flight_count:
            self._queue.append(np.array(u, dtype=float))
            flight = self._flight
            flight[:-1] = flight[1:]
            flight[-1] = u
        self._last = np.array(u, dtype=float)


class _RobotLag:
    """Callable (y, u) -> y' of the robot with the lag (y = [x; a]) or without (y = x), for the step rules."""

    def __init__(self, actuator: ActuatorModel) -> None:
        self.actuator = actuator

    def __call__(self, y: ca.SX, u: ca.SX) -> ca.SX:
        act = self.actuator
        nxr = act.nx_robot
        if act.time_constant is None:
            return act.model.forward(y, u)
        a = y[nxr:nxr + act.nu]
        return ca.vertcat(act.model.forward(y[:nxr], a), (u - a) / ca.DM(act.time_constant))


__all__ = ["ActuatorModel", "DeadTime"]
