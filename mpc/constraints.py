"""General constraints h(x, u, t) <= 0 for every MPC, and helpers for obstacles and corridor walls.

A constraint spec knows nothing about a model; ``spec.on(model)`` builds the
CasADi Function ``(x, u, t) -> h`` (m rows) for it. Every MPC imposes the rows
at each stage k = 0..N-1 on (x_k, u_k) at its time t + k dt (at k = 0 the state
is the measured one, so the rows bound the input that is applied), and on the
terminal state x_N (with u_{N-1}). With a disturbance estimate d the u in h is
the torque the plant feels, u + d (``MPCController.step``). They are soft with
an exact penalty: each row gets a slack e >= 0 costing
``MPCConfig.soft_penalty`` (e^2 + e), large enough that the rows hold whenever
they can, so the QP or NLP is always feasible (the torque bounds stay hard).

- :class:`PathConstraint`: any expression, a callable ``h(x, u, t)`` on CasADi
  symbols (the model's state, input and time);
- :class:`CircleObstacle`: a disc (static, or its centre a function of t) that
  the robot's output point, grown by the robot's radius, must not enter;
- :class:`HalfPlane`: a corridor wall, n . p <= b for the output point p;
- :class:`WheelSpeedLimit`: |wheel speeds| <= limit (``MPCConfig.wheel_speed_limit``).

Obstacles and walls also give the clearance of a run (``clearance``), for the
metrics and the figures.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import casadi as ca
import numpy as np

from models.robot import Robot, check_controlled

#: Smoothing of the distance to an obstacle's centre (m^2): sqrt(|d|^2 + eps) stays differentiable at d = 0.
DISTANCE_SMOOTHING = 1e-12


def _symbols(model: Robot) -> tuple[ca.SX, ca.SX, ca.SX]:
    return ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu), ca.SX.sym("t")


def _output_position(model: Robot, x: ca.SX) -> ca.SX:
    """The output point's (x, y) of state ``x`` (symbolic)."""
    return model.output_from_state(x)[list(model.position_indices)]


def _function(name: str, model: Robot, x: ca.SX, u: ca.SX, t: ca.SX, h: Any) -> ca.Function:
    try:
        h = ca.SX(h)
    except (NotImplementedError, TypeError, RuntimeError) as err:
        raise ValueError(f"constraint {name!r} must give a CasADi expression of (x, u, t); got {h!r}") from err
    h = ca.reshape(h, h.numel(), 1)
    if h.numel() < 1:
        raise ValueError(f"constraint {name!r} has no rows")
    try:
        return ca.Function(name, [x, u, t], [h], ["x", "u", "t"], ["h"])
    except RuntimeError as err:  # CasADi names the free symbols
        raise ValueError(f"constraint {name!r} depends on symbols other than (x, u, t): "
                         f"{str(err).splitlines()[-1].strip()}") from None


@dataclass(frozen=True, eq=False)
class PathConstraint:
    """``h(x, u, t) <= 0`` given as a callable on CasADi symbols (the model's state, input, time).

    Attributes
    ----------
    h : callable
        ``h(x, u, t) -> expression`` (any number of rows), e.g.
        ``lambda x, u, t: x[3] - 0.25`` (v <= 0.25 m/s).
    name : str
    """

    h: Callable[[ca.SX, ca.SX, ca.SX], Any]
    name: str = "constraint"

    def __post_init__(self) -> None:
        if not callable(self.h):
            raise TypeError(f"PathConstraint.h must be a callable h(x, u, t); got {self.h!r}")

    def on(self, model: Robot) -> ca.Function:
        """``(x, u, t) -> h`` for ``model``."""
        model = check_controlled(model)
        x, u, t = _symbols(model)
        return _function(self.name, model, x, u, t, self.h(x, u, t))


@dataclass(frozen=True, eq=False)
class CircleObstacle:
    """A disc the robot must stay out of: |p - c(t)| >= radius + robot_radius for the output point p.

    Attributes
    ----------
    center : (float, float) or callable
        The centre in m, or ``center(t) -> (cx, cy)`` (CasADi operations on t) for a moving disc.
    radius : float
        The obstacle's radius in m (> 0).
    robot_radius : float
        The robot's own radius in m around its output point (>= 0).
    name : str
    """

    center: Sequence[float] | Callable[[Any], Any]
    radius: float
    robot_radius: float = 0.0
    name: str = "obstacle"

    def __post_init__(self) -> None:
        if not callable(self.center):
            c = np.asarray(self.center, dtype=float)
            if c.shape != (2,) or not np.all(np.isfinite(c)):
                raise ValueError(f"CircleObstacle.center must be two finite numbers (m) or a callable of t; "
                                 f"got {self.center!r}")
            object.__setattr__(self, "center", (float(c[0]), float(c[1])))
        for name, positive in (("radius", True), ("robot_radius", False)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not np.isfinite(value) \
                    or value < 0 or (positive and value == 0):
                raise ValueError(f"CircleObstacle.{name} must be a {'positive' if positive else 'non-negative'} "
                                 f"finite number of m; got {value!r}")
            object.__setattr__(self, name, float(value))

    def _center(self, t: Any) -> Any:
        if callable(self.center):
            c = self.center(t)
            return ca.vertcat(c[0], c[1])
        return ca.DM(self.center)

    def on(self, model: Robot) -> ca.Function:
        """``(x, u, t) -> radius + robot_radius - |p - c(t)|`` for ``model``."""
        model = check_controlled(model)
        x, u, t = _symbols(model)
        d = _output_position(model, x) - self._center(t)
        return _function(self.name, model, x, u, t,
                         self.radius + self.robot_radius - ca.sqrt(ca.sumsqr(d) + DISTANCE_SMOOTHING))

    def center_at(self, times: np.ndarray) -> np.ndarray:
        """The centre (len(times), 2) at ``times``."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        if not callable(self.center):
            return np.tile(np.asarray(self.center), (times.size, 1))
        t = ca.SX.sym("t")
        f = ca.Function("center", [t], [self._center(t)])
        return np.asarray(f.map(times.size)(times.reshape(1, -1))).T

    def clearance(self, positions: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Distance in m of the robot's edge to the obstacle's edge at each sample (< 0: a collision)."""
        d = np.asarray(positions, dtype=float) - self.center_at(times)
        return np.hypot(d[:, 0], d[:, 1]) - self.radius - self.robot_radius


@dataclass(frozen=True, eq=False)
class HalfPlane:
    """A corridor wall: n . p <= offset - robot_radius |n| for the output point p (n need not be unit).

    Attributes
    ----------
    normal : (float, float)
        Outward normal of the allowed side's boundary (the wall is where n . p = offset).
    offset : float
    robot_radius : float
    name : str
    """

    normal: Sequence[float]
    offset: float
    robot_radius: float = 0.0
    name: str = "wall"

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=float)
        if n.shape != (2,) or not np.all(np.isfinite(n)) or not np.hypot(*n) > 0:
            raise ValueError(f"HalfPlane.normal must be two finite numbers, not both zero; got {self.normal!r}")
        for name in ("offset", "robot_radius"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not np.isfinite(value):
                raise ValueError(f"HalfPlane.{name} must be a finite number of m; got {value!r}")
        if self.robot_radius < 0:
            raise ValueError(f"HalfPlane.robot_radius must be non-negative; got {self.robot_radius!r}")
        length = float(np.hypot(*n))  # stored with a unit normal: the offset is then a distance
        object.__setattr__(self, "normal", (float(n[0] / length), float(n[1] / length)))
        object.__setattr__(self, "offset", float(self.offset) / length)
        object.__setattr__(self, "robot_radius", float(self.robot_radius))

    def on(self, model: Robot) -> ca.Function:
        """``(x, u, t) -> n . p - offset + robot_radius`` for ``model``."""
        model = check_controlled(model)
        x, u, t = _symbols(model)
        p = _output_position(model, x)
        return _function(self.name, model, x, u, t,
                         ca.dot(ca.DM(self.normal), p) - self.offset + self.robot_radius)

    def clearance(self, positions: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Distance in m of the robot's edge to the wall at each sample (< 0: a collision)."""
        return self.offset - self.robot_radius - np.asarray(positions, dtype=float) @ np.asarray(self.normal)


@dataclass(frozen=True, eq=False)
class WheelSpeedLimit:
    """|wheel speeds(x)| <= limit (rad/s), for a robot that declares ``wheel_speeds``.

    ``MPCConfig.wheel_speed_limit`` is this constraint (:class:`mpc.TrackingProblem` adds it): soft
    like every general constraint, so a measured wheel speed above the limit, or one the torque
    bounds cannot bring down in time, costs the exact penalty instead of making the problem infeasible.

    Attributes
    ----------
    limit : float
        rad/s (> 0).
    name : str
    """

    limit: float
    name: str = "wheel_speed_limit"

    def __post_init__(self) -> None:
        value = self.limit
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not np.isfinite(value) \
                or value <= 0:
            raise ValueError(f"WheelSpeedLimit.limit must be a positive finite number of rad/s; got {value!r}")
        object.__setattr__(self, "limit", float(value))

    def on(self, model: Robot) -> ca.Function:
        """``(x, u, t) -> [omega / limit - 1; -omega / limit - 1]`` for the wheel speeds omega of ``model``
        (relative to the limit: a slack of 0.1 is 10 % over it, whatever the limit's size)."""
        model = check_controlled(model)
        if model.wheel_speeds is None:
            raise ValueError(f"WheelSpeedLimit: model {model.name!r} declares no wheel_speeds")
        x, u, t = _symbols(model)
        omega = model.wheel_speeds(x)
        return _function(self.name, model, x, u, t, ca.vertcat(omega / self.limit - 1, -omega / self.limit - 1))


#: What ``MPCConfig.constraints`` holds.
Constraint = PathConstraint | CircleObstacle | HalfPlane | WheelSpeedLimit
CONSTRAINT_TYPES = (PathConstraint, CircleObstacle, HalfPlane, WheelSpeedLimit)


def soft_state_bounds(model: Robot, config: Any, nx: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Soft bounds of a prediction state of ``nx`` entries whose first ``model.nx`` are the robot's.

    The tighter of ``config.state_lower`` / ``state_upper`` (an :class:`mpc.MPCConfig`) and the robot's
    own; +-inf elsewhere (the extra states of the prediction model have none). Returns (lower, upper,
    the indices of the states with a bound).

    Raises
    ------
    ValueError
        The bounds leave no feasible state.
    """
    n = model.nx
    lower, upper = np.full(nx, -np.inf), np.full(nx, np.inf)
    for bound in (config.state_lower, model.state_lower):
        if bound is not None:
            lower[:n] = np.maximum(lower[:n], bound)
    for bound in (config.state_upper, model.state_upper):
        if bound is not None:
            upper[:n] = np.minimum(upper[:n], bound)
    if np.any(lower > upper):
        raise ValueError(f"the state bounds of MPCConfig and of model {model.name!r} leave no feasible state: "
                         f"lower {lower}, upper {upper}")
    return lower, upper, [i for i in range(nx) if np.isfinite(lower[i]) or np.isfinite(upper[i])]


def stacked(constraints: Sequence[Constraint], model: Robot) -> tuple[ca.Function | None, int]:
    """All rows ``(x, u, t) -> h`` of ``constraints`` for ``model`` in one Function, and their number."""
    if not constraints:
        return None, 0
    x, u, t = _symbols(model)
    rows = [c.on(model)(x, u, t) for c in constraints]
    h = ca.vertcat(*rows)
    return ca.Function("path_constraints", [x, u, t], [h], ["x", "u", "t"], ["h"]), int(h.numel())
