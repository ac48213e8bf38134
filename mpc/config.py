"""The tracking problem's settings shared by every MPC: :class:`MPCConfig`.

:class:`MPCConfig` holds no sizes: weights and bounds are checked against the
model they are used with by :meth:`MPCConfig.resolved` (Q is nx x nx, R is
nu x nu), and what is not given comes from the robot (its default weights and
torque limits are in its own units).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from models.feedforward import FEEDFORWARD_MODES, ZOH_RULES
from models.integrate import METHODS
from models.robot import Robot, check_controlled, square_weight, torque_limits

from .constraints import CONSTRAINT_TYPES


@dataclass(frozen=True, eq=False)
class MPCConfig:
    """Tracking problem shared by the NMPC and the linearised MPC.

    Sizes are not fixed here: :meth:`resolved` checks every weight and bound
    against the model (and fills in what is None from the robot's defaults).

    Attributes
    ----------
    horizon : int
        Number of intervals N (>= 1).
    dt : float
        Sample time in s; each torque is held over one sample.
    Q : array (nx, nx) or (nx,), optional
        Weight on the state error (symmetric PSD; angle errors are taken in the
        branch of the reference). None: the robot's ``default_Q`` (for the
        differential drive diag(1e4, 1e4, 10, 1, 0.01) on [x, y, phi, v, omega]).
    R : array (nu, nu) or (nu,), optional
        Weight on u - u_ff (symmetric positive definite). None: the robot's
        ``default_R`` (diag(1e5, 1e5) in (N m)^-2 for the differential drive).
    Q_terminal : array (nx, nx) or None
        Weight on the final state error. None: the solution of the discrete
        Riccati equation (``control.dare``) of the linearisation at the
        horizon's end (see :class:`mpc.problem.TrackingProblem`).
    torque_limit : float, sequence of nu floats, or None
        Bounds |u_i| <= limit_i (> 0, inf for none), one for all inputs or one
        per input. None: the robot's ``default_torque_limit`` (5e-3 N m per
        wheel for the differential drive).
    wheel_speed_limit : float
        Optional bound on |wheel angular speed| in rad/s (inf: none), for
        robots that declare ``wheel_speeds``; soft, one of the general
        constraints (:class:`mpc.constraints.WheelSpeedLimit`).
    state_lower, state_upper : array (nx,) or None
        Optional soft bounds on the predicted states (NaN-free; +-inf for none),
        enforced with slack variables penalised by ``soft_penalty``.
    soft_penalty : float
        Weight of the squared (and absolute) slack of soft state bounds.
    integrator : {"rk4", "euler"}
        Discretisation of the prediction model (models.discrete_map).
    integrator_steps : int
        Substeps per sample.
    feedforward : bool
        Use the inverse-dynamics feedforward in the cost (R acts on u - u_ff)
        and in the warm start. False: u_ff = 0 in both.
    feedforward_rule : {"midpoint", "average", "start"}
        Held-sample feedforward rule (models.zoh_feedforward); "start" is the
        book's torque sampled at t.
    reference_mode : {"exact", "book"}
        How the reference state is formed (models.feedforward).
    input_delay : float
        Dead time in s between a command and its action (>= 0, finite, at
        most ``horizon * dt``; any multiple of dt, whole or not). The
        controller keeps the commands still in flight, predicts the state over
        the delay with them and solves from there (:mod:`mpc.actuation`), so
        the first input of the plan is the one that acts when it arrives.
    actuator_time_constant : float, sequence of nu floats, or None
        Time constant in s (> 0) of a first-order lag of the applied torque
        behind the command, one for all inputs or one per input: the applied
        torques become states of the prediction model, the command its input,
        with the command feedforward u_ff + T du_ff/dt. None: no lag.
    torque_rate_limit : float, sequence of nu floats, or None
        Largest rate of the command in N m / s (> 0), one for all inputs or one
        per input: |u_k - u_{k-1}| <= limit dt on the plan, the first input
        against the last one sent (soft rows of the prediction, exact penalty;
        the applied input is held to it). None: no limit.
    constraints : tuple
        General constraints h(x, u, t) <= 0 (:mod:`mpc.constraints`: ``PathConstraint``,
        ``CircleObstacle``, ``HalfPlane``, ``WheelSpeedLimit``) on every predicted state, soft
        with the exact penalty ``soft_penalty`` (``wheel_speed_limit`` adds its
        ``WheelSpeedLimit``).
    """

    horizon: int = 20
    dt: float = 0.033
    Q: np.ndarray | None = None
    R: np.ndarray | None = None
    Q_terminal: np.ndarray | None = None
    torque_limit: Any = None
    wheel_speed_limit: float = math.inf
    state_lower: np.ndarray | None = None
    state_upper: np.ndarray | None = None
    soft_penalty: float = 1e6
    integrator: str = "rk4"
    integrator_steps: int = 1
    feedforward: bool = True
    feedforward_rule: str = "midpoint"
    reference_mode: str = "exact"
    constraints: tuple = ()
    input_delay: float = 0.0
    actuator_time_constant: Any = None
    torque_rate_limit: Any = None

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"MPCConfig.horizon must be a positive integer; got {self.horizon!r}")
        object.__setattr__(self, "horizon", int(self.horizon))
        _positive_number("dt", self.dt)
        for name, definite in (("Q", False), ("R", True), ("Q_terminal", False)):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _square(f"MPCConfig.{name}", value, definite))
        if self.torque_limit is not None:
            scalar = np.ndim(self.torque_limit) == 0
            limit = torque_limits("MPCConfig.torque_limit", self.torque_limit,
                                  1 if scalar else np.size(self.torque_limit))
            object.__setattr__(self, "torque_limit", float(limit[0]) if scalar else limit)
        _positive_number("wheel_speed_limit", self.wheel_speed_limit, allow_inf=True)
        _positive_number("soft_penalty", self.soft_penalty)
        for name in ("state_lower", "state_upper"):
            value = getattr(self, name)
            if value is None:
                continue
            arr = np.array(value, dtype=float)
            if arr.ndim != 1 or np.isnan(arr).any():
                raise ValueError(f"MPCConfig.{name} must be one number per state (+-inf for none, no NaN); "
                                 f"got {value!r}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.state_lower is not None and self.state_upper is not None:
            if self.state_lower.shape != self.state_upper.shape:
                raise ValueError("MPCConfig.state_lower and state_upper must have the same length")
            if np.any(self.state_lower > self.state_upper):
                raise ValueError("MPCConfig.state_lower must not exceed state_upper")
        if self.integrator not in METHODS:
            raise ValueError(f"MPCConfig.integrator={self.integrator!r}: expected one of {METHODS}")
        if isinstance(self.integrator_steps, bool) or not isinstance(self.integrator_steps, (int, np.integer)) \
                or self.integrator_steps < 1:
            raise ValueError(f"MPCConfig.integrator_steps must be a positive integer; got {self.integrator_steps!r}")
        if not isinstance(self.feedforward, bool):
            raise ValueError(f"MPCConfig.feedforward must be True or False; got {self.feedforward!r}")
        if self.feedforward_rule not in ZOH_RULES:
            raise ValueError(f"MPCConfig.feedforward_rule={self.feedforward_rule!r}: expected one of {ZOH_RULES}")
        if self.reference_mode not in FEEDFORWARD_MODES:
            raise ValueError(f"MPCConfig.reference_mode={self.reference_mode!r}: expected one of {FEEDFORWARD_MODES}")
        if isinstance(self.constraints, CONSTRAINT_TYPES):
            object.__setattr__(self, "constraints", (self.constraints,))
        try:
            constraints = tuple(self.constraints)
        except TypeError:
            raise ValueError(f"MPCConfig.constraints must be a sequence of constraints; got {self.constraints!r}") \
                from None
        for c in constraints:
            if not isinstance(c, CONSTRAINT_TYPES):
                raise ValueError(f"MPCConfig.constraints: {c!r} is not a PathConstraint, CircleObstacle, "
                                 "HalfPlane or WheelSpeedLimit (mpc.constraints)")
        object.__setattr__(self, "constraints", constraints)
        delay = self.input_delay
        if isinstance(delay, (bool, np.bool_)) or not isinstance(delay, (int, float, np.floating, np.integer)) \
                or not math.isfinite(delay) or delay < 0:
            raise ValueError(f"MPCConfig.input_delay must be a non-negative finite number of seconds; got {delay!r}")
        object.__setattr__(self, "input_delay", float(delay))
        if self.input_delay > self.horizon * self.dt * (1 + 1e-9):
            raise ValueError(f"MPCConfig.input_delay={delay!r} s is longer than the horizon "
                             f"({self.horizon} x {self.dt} s = {self.horizon * self.dt:.6g} s): the plan would end "
                             "before its first input acts")
        for name, unit in (("actuator_time_constant", "s"), ("torque_rate_limit", "N m / s")):
            object.__setattr__(self, name, _per_input(name, getattr(self, name), unit))

    def resolved(self, model: Robot) -> MPCConfig:
        """This configuration for ``model``: sizes checked, defaults taken from the robot.

        Q, R default to the robot's ``default_Q`` / ``default_R``, the torque
        limit to its ``default_torque_limit`` (unbounded when it has none); the
        torque limit becomes one value per input.

        Raises
        ------
        ValueError
            A weight or bound whose size does not fit the model (the message
            names the field and the model's sizes), or weights the robot has
            no defaults for.
        """
        model = check_controlled(model)
        nx, nu = model.nx, model.nu
        where = f"for model {model.name!r} (nx = {nx}, nu = {nu})"
        Q = self.Q if self.Q is not None else model.default_Q
        R = self.R if self.R is not None else model.default_R
        for name, value, n in (("Q", Q, nx), ("R", R, nu), ("Q_terminal", self.Q_terminal, nx)):
            if value is None and name != "Q_terminal":
                raise ValueError(f"MPCConfig.{name} is needed {where}: the model declares no default_{name}")
            if value is not None and np.shape(value) != (n, n):
                raise ValueError(f"MPCConfig.{name} must be {n} x {n} {where}; got shape {np.shape(value)}")
        limit = self.torque_limit if self.torque_limit is not None else model.default_torque_limit
        limit = np.asarray(math.inf if limit is None else limit, dtype=float)
        if limit.ndim == 0:
            limit = np.full(nu, float(limit))
        if limit.shape != (nu,):
            raise ValueError(f"MPCConfig.torque_limit must be one number or {nu} (one per input) {where}; "
                             f"got {limit.size}")
        limit = torque_limits("MPCConfig.torque_limit", limit, nu)
        for name in ("state_lower", "state_upper"):
            value = getattr(self, name)
            if value is not None and value.shape != (nx,):
                raise ValueError(f"MPCConfig.{name} must have {nx} entries {where}; got {value.shape[0]}")
        if math.isfinite(self.wheel_speed_limit) and getattr(model, "wheel_speeds", None) is None:
            raise ValueError(f"MPCConfig.wheel_speed_limit is finite but model {model.name!r} declares no "
                             "wheel_speeds")
        per_input: dict[str, Any] = {}
        for name in ("actuator_time_constant", "torque_rate_limit"):
            value = getattr(self, name)
            if value is None:
                continue
            arr = np.full(nu, value) if isinstance(value, float) else np.asarray(value, dtype=float)
            if arr.shape != (nu,):
                raise ValueError(f"MPCConfig.{name} must be one number or {nu} (one per input) {where}; "
                                 f"got {arr.size}")
            arr.setflags(write=False)
            per_input[name] = arr
        return replace(self, Q=Q, R=R, torque_limit=limit, **per_input)

    def _key(self) -> tuple:
        return tuple(v.tobytes() + str(v.shape).encode() if isinstance(v, np.ndarray) else v
                     for v in (getattr(self, f.name) for f in fields(self)))

    def __eq__(self, other: object) -> bool:
        """Field-wise equality (arrays compared by value)."""
        return isinstance(other, MPCConfig) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @property
    def has_soft_bounds(self) -> bool:
        """True when any soft state bound is finite."""
        return any(b is not None and np.isfinite(b).any() for b in (self.state_lower, self.state_upper))


def _positive_number(name: str, value: float, allow_inf: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise TypeError(f"MPCConfig.{name} must be a number; got {value!r}")
    if math.isnan(value) or value <= 0 or not (allow_inf or math.isfinite(value)):
        kind = "positive number (inf allowed)" if allow_inf else "positive finite number"
        raise ValueError(f"MPCConfig.{name} must be a {kind}; got {value!r}")


def _per_input(name: str, value: Any, unit: str) -> float | tuple[float, ...] | None:
    """None, one positive finite number (a float) or several (a tuple): the count is checked by ``resolved``."""
    if value is None:
        return None
    what = f"MPCConfig.{name} must be None, one positive finite number ({unit}) or one per input"
    if isinstance(value, (bool, np.bool_, str)):
        raise ValueError(f"{what}; got {value!r}")
    if isinstance(value, (int, float, np.floating, np.integer)) or (isinstance(value, np.ndarray) and value.ndim == 0):
        entries, scalar = [value.item() if isinstance(value, np.ndarray) else value], True
    else:
        try:
            entries, scalar = list(value), False
        except TypeError:
            raise ValueError(f"{what}; got {value!r}") from None
        if isinstance(value, np.ndarray) and value.ndim != 1:
            raise ValueError(f"{what}; got an array of shape {value.shape}")
    if not entries or any(isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.floating, np.integer))
                          for v in entries):
        raise ValueError(f"{what}; got {value!r}")
    arr = np.array(entries, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{what}; got {value!r}")
    return float(arr[0]) if scalar else tuple(float(v) for v in arr)


def _square(name: str, value: Any, definite: bool) -> np.ndarray:
    """A symmetric PSD (PD) weight of whatever size it has (a vector is its diagonal)."""
    shape = np.shape(value)
    n = shape[0] if len(shape) in (1, 2) and shape else 0
    if n == 0 or (len(shape) == 2 and shape[1] != n):
        raise ValueError(f"{name} must be a square matrix (or its diagonal); got shape {shape}")
    return square_weight(name, value, n, definite)


