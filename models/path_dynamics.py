"""The robot along a geometric path: its state and torques as functions of the progress s and its derivatives.

With a = s'' and b = s'^2 the inverse-dynamics torques along a path are (for these robots) affine in (a, b)
plus a term in s' (viscous steering damping): :func:`torque_coefficients` reads the coefficients off the
robot's own flatness map and inverse model; :func:`check_drivable` refuses a path the robot cannot follow
(the car's steering limit); :class:`PathReference` is a path with a time law, a :class:`models.Reference`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .path import Path
from .robot import Robot, check_controlled
from .validation import check_positive

#: Grid spacing in s (m) of the speed profile and of the drivability check.
DEFAULT_GRID_STEP = 0.005


@dataclass(frozen=True)
class TorqueCoefficients:
    """tau = A a + B b + C sqrt(b) + D along a path (one row per arc length, one column per input).

    Attributes
    ----------
    s : ndarray (K,)
    A, B, C, D : ndarray (K, nu)
        Coefficients of s'', s'^2, s' and 1.
    """

    s: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    def torque(self, a: ArrayLike, b: ArrayLike) -> np.ndarray:
        """Torques (K, nu) at s'' = ``a`` and s'^2 = ``b`` (scalars or (K,))."""
        a_arr = np.asarray(a, dtype=float).reshape(-1, 1)
        b_arr = np.asarray(b, dtype=float).reshape(-1, 1)
        return self.A * a_arr + self.B * b_arr + self.C * np.sqrt(np.maximum(b_arr, 0.0)) + self.D


def floored_speed(speed: ca.SX, rest_speed: float) -> ca.SX:
    """``speed`` from 2 ``rest_speed`` up; below, 2 rest_speed g(speed / (2 rest_speed)), ``rest_speed`` at 0.

    g(u) = u + (1 - u)^4 (1/2 + u): g(0) = 1/2, g'(0) = 0, g(1) = 1, g'(1) = 1, and the second and
    third derivatives of g vanish at 1 (C^3 at the join); g > 0.
    """
    floor = 2 * rest_speed
    u = ca.fmax(speed / floor, 0.0)
    return ca.if_else(speed >= floor, speed, floor * (u + (1 - u) ** 4 * (0.5 + u)))


def time_jet(law: ca.Function, t: ca.SX, order: int) -> list[ca.SX]:
    """[s(t), s'(t), ..., s^(order)(t)] by AD."""
    jet = [law(t)]
    for _ in range(order):
        jet.append(ca.jacobian(jet[-1], t))
    return jet


def path_jet(path: Path, order: int) -> ca.Function:
    """``[s, s', ..., s^(order)] -> D = [p, p', ..., p^(order)]`` (2 x (order + 1)): the chain rule through p(s).

    p^(j) = d/dt p^(j-1), the total derivative with s^(i) -> s^(i+1), so D is exact for any
    jet; the path's derivatives in s come by AD.
    """
    q = ca.SX.sym("q", order + 1)
    columns = [path.position(q[0])]
    for j in range(order):
        columns.append(ca.jtimes(columns[-1], q[: j + 1], q[1: j + 2]))
    return ca.Function("path_jet", [q], [ca.horzcat(*columns)], ["jet"], ["D"])


def path_dynamics(path: Path, robot: Robot) -> ca.Function:
    """``(s, s', ..., s^(flat_order)) -> (state (nx), torque (nu))`` of ``robot`` following ``path``.

    The robot's flatness map on the path's derivatives (:func:`path_jet`), its
    ``state_from_output`` and inverse model: the reference state and the
    feedforward of :func:`models.feedforward_function` ("exact" mode).
    """
    robot = check_controlled(robot)
    if robot.inverse is None:
        raise TypeError(f"robot {robot.name!r} has no inverse model")
    q = ca.SX.sym("q", robot.flat_order + 1)
    x_out, vdot = robot.flat_output(path_jet(path, robot.flat_order)(q))
    state = robot.state_from_output(x_out)
    return ca.Function("path_dynamics", [q], [state, robot.inverse(state, vdot)], ["jet"], ["x", "u"])


def _evaluate(dynamics: ca.Function, s: np.ndarray, speed: float, accel: float, higher: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """States (K, nx) and torques (K, nu) along the path at arc lengths ``s`` with one (s', s'') for all."""
    n = dynamics.nnz_in(0)
    jet = np.zeros((n, s.size))
    jet[0], jet[1], jet[2] = s, speed, accel
    jet[3:] = higher
    state, torque = dynamics.map(s.size)(jet)
    return np.asarray(state).T, np.asarray(torque).T


def torque_coefficients(path: Path, robot: Robot, s: ArrayLike) -> TorqueCoefficients:
    """Coefficients of tau = A s'' + B s'^2 + C s' + D at arc lengths ``s``, from the robot's inverse dynamics.

    Evaluated at (s', s'') = (1, 0), (2, 0), (3, 0) and (1, 1) (never at rest, where the flatness
    map is singular), and checked at (0.6, -0.7) with the higher derivatives of s set to 1 (they
    must not matter): the misfit must stay below 1e-6 of each input's largest coefficients along ``s``.

    Raises
    ------
    ValueError
        When the robot's torques along the path are not of this form (naming s).
    """
    robot = check_controlled(robot)
    s_arr = np.atleast_1d(np.asarray(s, dtype=float))
    dynamics = path_dynamics(path, robot)
    f1, f2, f3 = (_evaluate(dynamics, s_arr, v, 0.0)[1] for v in (1.0, 2.0, 3.0))
    B = (f3 - 2 * f2 + f1) / 2
    C = f2 - f1 - 3 * B
    D = f1 - B - C
    A = _evaluate(dynamics, s_arr, 1.0, 1.0)[1] - f1
    coefficients = TorqueCoefficients(s=s_arr, A=A, B=B, C=C, D=D)
    probe = _evaluate(dynamics, s_arr, 0.6, -0.7, higher=1.0)[1]
    predicted = coefficients.torque(-0.7, 0.36)
    scale = (np.abs(A) + np.abs(B) + np.abs(C) + np.abs(D)).max(axis=0)  # each input's size along the path
    scale = np.maximum(scale, 1e-9 * scale.max() + 1e-300)
    error = np.abs(probe - predicted) / scale
    if not np.all(np.isfinite(error)) or error.max() > 1e-6:
        i = int(np.argmax(np.where(np.isfinite(error), error, np.inf).max(axis=1)))
        raise ValueError(f"robot {robot.name!r}: its torques along path {path.name!r} are not of the form "
                         f"A s'' + B s'^2 + C s' + D at s = {s_arr[i]:.6g} m (relative misfit {error[i].max():.3g}): "
                         "time_optimal needs that form")
    return coefficients


def speed_proportional_states(path: Path, robot: Robot, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States at s' = 1 and s' = 2 (s'' = 0): equal entries are geometric, doubled ones proportional to s'."""
    dynamics = path_dynamics(path, robot)
    return _evaluate(dynamics, s, 1.0, 0.0)[0], _evaluate(dynamics, s, 2.0, 0.0)[0]


def check_drivable(path: Path, robot: Robot, step: float = DEFAULT_GRID_STEP) -> None:
    """Raise a ValueError if ``path`` asks a state of ``robot`` beyond the robot's own limits at any speed.

    The states that do not depend on the speed along the path (e.g. the car's
    steering angle delta = atan(wheelbase k)) are compared with
    ``robot.state_lower`` / ``state_upper`` every ``step`` m; the message names
    the arc length, the point and the state. (Speed-proportional states are
    bounds on the speed, which :func:`time_optimal` imposes.)
    """
    robot = check_controlled(robot)
    if not isinstance(path, Path):
        raise TypeError(f"path must be a models.Path; got {type(path).__name__}")
    step = check_positive("step", step)
    if robot.state_lower is None and robot.state_upper is None:
        return
    s = np.linspace(0.0, path.length, max(int(math.ceil(path.length / step)), 1) + 1)
    one, two = speed_proportional_states(path, robot, s)
    geometric = np.isclose(one, two, rtol=1e-9, atol=1e-12)
    lower = np.full(robot.nx, -np.inf) if robot.state_lower is None else robot.state_lower
    upper = np.full(robot.nx, np.inf) if robot.state_upper is None else robot.state_upper
    bad = geometric & ((one < lower) | (one > upper))
    if bad.any():
        i, j = np.argwhere(bad)[0]
        xy = np.asarray(path.position(s[i])).ravel()
        k = float(np.asarray(path.curvature(s[i]))[0, 0])
        raise ValueError(f"path {path.name!r} is not drivable by {robot.name!r}: at s = {s[i]:.4g} m, point "
                         f"({xy[0]:.4g}, {xy[1]:.4g}), curvature {k:.4g} 1/m, it needs {robot.state_labels[j]} = "
                         f"{one[i, j]:.4g} outside the robot's limits [{lower[j]:.4g}, {upper[j]:.4g}]")


__all__ = ["DEFAULT_GRID_STEP", "TorqueCoefficients", "check_drivable", "floored_speed", "path_dynamics", "path_jet",
           "speed_proportional_states", "time_jet", "torque_coefficients"]
