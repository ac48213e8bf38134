"""A rear-wheel-drive car (bicycle model) built by the general builder.

Coordinates q = [x, y, phi, delta]: (x, y) the rear-axle midpoint, phi the
heading, delta the steering angle of the front wheel. The mass centre lies b
ahead of the rear axle on the body axis, pc = (x + b cos phi, y + b sin phi);
the steering assembly (inertia Js about its axis) turns at phi' + delta'.

    L = T = m/2 |pc'|^2 + J/2 phi'^2 + Js/2 (phi' + delta')^2

Neither wheel slips sideways (A(q) q' = 0): the rear wheel at (x, y) with
heading phi, the front wheel at (x + l cos phi, y + l sin phi) (l the
wheelbase) with heading phi + delta. The pseudo-velocities are the rear-axle
speed v and delta' (q' = S v, S = [[cos phi, 0], [sin phi, 0], [tan delta / l, 0],
[0, 1]]). Inputs u = [tau_drive, tau_steer]: the drive torque on the rear axle
(generalised force tau_drive / r along the heading at the rear axle) and the
steering torque (power tau_steer delta'); viscous steering damping
P = c/2 delta'^2. The equations of motion come from
:func:`models.lagrange.reduce_lagrangian`; none is written by hand here.

The rear-axle midpoint is the flat output (:func:`car_flatness`): phi is the
path's tangent, v its speed, delta = atan(l k) with k the curvature, and
delta', v', delta'' are exact time derivatives (:func:`time_derivative`), so
the flatness map needs p to its fourth derivative.

Defaults (a small car at the scale of the Example 2.11 robot): m = 0.75 kg,
J = 0.001 kg m^2, Js = 1e-5 kg m^2, wheelbase 0.05 m, b = 0.025 m,
r = 0.024 m, steering damping 1e-4 N m s, steering limit |delta| <= 0.6 rad.
On the book's figure-eight (``models.figure_eight()``, one lap of
30 s; torques held over samples of 0.033 s, midpoint rule, as for the diff drive):

- peak |delta| = 0.539 rad (the tightest radius is 8.35 cm, a little before
  the lobes' extremes where it is a/8 = 8.75 cm), within the 0.6 rad limit;
  peak |delta'| = 0.54 rad/s, peak v = 0.33 m/s;
- peak |tau_drive| = 1.61e-3 N m (almost all r m v'), peak |tau_steer| = 6.57e-5 N m;
- torque limits, 4 x the peaks rounded: 6.5e-3 N m (drive), 2.5e-4 N m (steer);
- Q = diag(1e4, 1e4, 10, 1, 1, 0.01) on [x, y, phi, delta, v, delta'] (m, rad, rad, m/s, rad/s);
- R = diag(2.5 / limit^2) = diag(5.9e4, 4.0e7) (the diff drive's 1e5 for its 5e-3 N m limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .lagrange import reduce_lagrangian
from .robot import Robot, check_parameters, make_robot

#: Steering limit |delta| <= DEFAULT_MAX_STEER in rad.
DEFAULT_MAX_STEER = 0.6
#: Default bounds |u_i| in N m on [tau_drive, tau_steer]: four times the figure-eight's peak feedforward.
DEFAULT_TORQUE_LIMIT = (6.5e-3, 2.5e-4)
#: Default weights on [x, y, phi, delta, v, delta'] errors (m, rad, rad, m/s, rad/s).
DEFAULT_Q = (1e4, 1e4, 1e1, 1e0, 1e0, 1e-2)
#: Default weights on u - u_ff: 2.5 / limit^2 per input, as the diff drive's 1e5 for its 5e-3 N m limit.
DEFAULT_R = tuple(2.5 / limit**2 for limit in DEFAULT_TORQUE_LIMIT)


@dataclass(frozen=True)
class CarParams:
    """Physical parameters of the rear-wheel-drive car (defaults: a small car that can follow the figure-eight).

    Attributes
    ----------
    m : float
        Mass in kg (> 0).
    J : float
        Yaw moment of inertia about the mass centre in kg m^2 (> 0).
    Js : float
        Inertia of the steering assembly about the steering axis in kg m^2 (> 0).
    wheelbase : float
        Distance from the rear to the front axle in m (> 0).
    b : float
        Distance of the mass centre ahead of the rear axle on the body axis in m (finite).
    r : float
        Rear wheel radius in m (> 0).
    steering_damping : float
        Viscous damping of the steering in N m s (>= 0): dissipation 1/2 c delta'^2.
    """

    m: float = 0.75
    J: float = 0.001
    Js: float = 1e-5
    wheelbase: float = 0.05
    b: float = 0.025
    r: float = 0.024
    steering_damping: float = 1e-4

    def __post_init__(self) -> None:
        check_parameters(self, {"m": "mass", "J": "yaw inertia", "Js": "steering inertia",
                                "wheelbase": "wheelbase", "b": "mass-centre offset", "r": "wheel radius",
                                "steering_damping": "steering damping"},
                         signed=("b",), non_negative=("steering_damping",))


@dataclass(frozen=True)
class CarLike(Robot):
    """Reduced model of the rear-wheel-drive car, with its parameters and steering limit.

    A :class:`models.Robot` whose output point is the rear-axle midpoint (the
    flat output, and the model's own (x, y), so the output maps are the
    identity). The heading (state 2) is the only free angle; the steering
    angle (state 3) is bounded by ``max_steer`` (rad), which the controllers
    impose. The dynamics are invariant under rotations of the floor.
    """

    params: CarParams = CarParams()
    max_steer: float = DEFAULT_MAX_STEER


@dataclass(frozen=True)
class CarMechanics:
    """The car's constrained Lagrangian system, as given to :func:`models.reduce_lagrangian`.

    Attributes
    ----------
    q, dq : casadi.SX
        Coordinates [x, y, phi, delta] and their velocities.
    lagrangian, dissipation : casadi.SX
        L = T and P = c/2 delta'^2.
    input_map : casadi.SX
        E(q), 4 x 2, generalised forces per unit [tau_drive, tau_steer].
    constraints, kinematics : casadi.SX
        A(q) (2 x 4, no lateral slip of either wheel) and S(q) (4 x 2, A S = 0).
    """

    q: ca.SX
    dq: ca.SX
    lagrangian: ca.SX
    dissipation: ca.SX
    input_map: ca.SX
    constraints: ca.SX
    kinematics: ca.SX


def car_mechanics(params: CarParams | None = None) -> CarMechanics:
    """Lagrangian, input map, dissipation, constraints and kinematics of the car (see the module docstring)."""
    params = CarParams() if params is None else params
    if not isinstance(params, CarParams):
        raise TypeError(f"params must be a CarParams; got {type(params).__name__}")
    m, J, Js, l, b, r, c = (params.m, params.J, params.Js, params.wheelbase, params.b, params.r,
                            params.steering_damping)
    q = ca.vertcat(*(ca.SX.sym(name) for name in ("x", "y", "phi", "delta")))
    dq = ca.vertcat(*(ca.SX.sym(name) for name in ("dx", "dy", "dphi", "ddelta")))
    phi, delta = q[2], q[3]
    cp, sp = ca.cos(phi), ca.sin(phi)
    mass_centre_velocity = dq[:2] + b * dq[2] * ca.vertcat(-sp, cp)  # d/dt (x + b cos phi, y + b sin phi)
    kinetic = 0.5 * m * ca.sumsqr(mass_centre_velocity) + 0.5 * J * dq[2] ** 2 + 0.5 * Js * (dq[2] + dq[3]) ** 2
    # No lateral slip: the rear contact (x, y) along (-sin phi, cos phi); the front contact
    # (x + l cos phi, y + l sin phi), velocity (x' - l sin phi phi', y' + l cos phi phi'), along
    # (-sin(phi + delta), cos(phi + delta)), whose phi' coefficient is l cos(delta).
    A = ca.vertcat(
        ca.horzcat(-sp, cp, 0, 0),
        ca.horzcat(-ca.sin(phi + delta), ca.cos(phi + delta), l * ca.cos(delta), 0),
    )
    S = ca.vertcat(ca.horzcat(cp, 0), ca.horzcat(sp, 0), ca.horzcat(ca.tan(delta) / l, 0), ca.horzcat(0, 1))
    # Drive force tau / r along the heading at the rear axle; steering torque on delta (power tau_steer delta').
    E = ca.vertcat(ca.horzcat(cp / r, 0), ca.horzcat(sp / r, 0), ca.horzcat(0, 0), ca.horzcat(0, 1))
    return CarMechanics(q=q, dq=dq, lagrangian=kinetic, dissipation=0.5 * c * dq[3] ** 2, input_map=E,
                        constraints=A, kinematics=S)


def time_derivative(expr: ca.SX, D: ca.SX) -> ca.SX:
    """Exact time derivative of ``expr(D)`` along a path, D = [p, p', ..., p^(order)].

    The chain rule through the path's derivatives: sum_j d expr / d D[:, j] D[:, j + 1]
    for j = 0..order - 1. ``expr`` must not depend on the last column of D.
    """
    order = D.shape[1] - 1
    if ca.depends_on(expr, D[:, order]):
        raise ValueError(f"expr depends on the highest derivative in D (column {order}): "
                         "its time derivative needs one more column")
    return sum((ca.mtimes(ca.jacobian(expr, D[:, j]), D[:, j + 1]) for j in range(order)),
               ca.SX.zeros(expr.shape))


def car_flatness(D: ca.SX, wheelbase: float) -> tuple[ca.SX, ca.SX]:
    """The car's flatness map: rear-axle state and [v', delta''] from D = [p, p', p'', p''', p''''].

    phi = atan2(y', x'), v = |p'|, k = (x' y'' - y' x'') / v^3, delta = atan(wheelbase k);
    delta', v' and delta'' are their exact time derivatives (:func:`time_derivative`).

    Returns
    -------
    state : casadi.SX
        [x, y, phi, delta, v, delta'] (6), phi in (-pi, pi].
    vdot : casadi.SX
        [v', delta''] (2).
    """
    if D.shape != (2, 5):
        raise ValueError(f"D must be 2 x 5 ([p, p', p'', p''', p'''']); got shape {D.shape}")
    dx, dy, ddx, ddy = D[0, 1], D[1, 1], D[0, 2], D[1, 2]
    speed = ca.sqrt(dx**2 + dy**2)
    curvature = (dx * ddy - dy * ddx) / speed**3
    delta = ca.atan(wheelbase * curvature)
    delta_rate = time_derivative(delta, D)
    state = ca.vertcat(D[:, 0], ca.atan2(dy, dx), delta, speed, delta_rate)
    vdot = ca.vertcat(time_derivative(speed, D), time_derivative(delta_rate, D))
    return state, vdot


def steering_limits(delta: float) -> tuple[float, ...]:
    """A state-limit vector that bounds only the steering angle (state 3) at ``delta``."""
    free = math.copysign(math.inf, delta)
    return (free, free, free, delta, free, free)


def car_like(params: CarParams | None = None, max_steer: float = DEFAULT_MAX_STEER) -> CarLike:
    """Rear-wheel-drive car (bicycle model) with state [x, y, phi, delta, v, delta'] and inputs [tau_drive, tau_steer].

    Parameters
    ----------
    params : CarParams, optional
        Car parameters (default: the small car of the module docstring).
    max_steer : float
        Steering limit |delta| <= max_steer in rad (a real number in (0, pi/2), numpy scalars
        included; booleans refused); every MPC
        enforces it (``state_lower`` / ``state_upper`` of the robot).

    Returns
    -------
    CarLike
    """
    params = CarParams() if params is None else params
    if not isinstance(params, CarParams):
        raise TypeError(f"params must be a CarParams; got {type(params).__name__}")
    # Any real number (numpy's float32 and int64 too, as CarParams takes them), not a truth value.
    real = isinstance(max_steer, (int, float, np.floating, np.integer)) and not isinstance(max_steer, bool)
    if not real or not 0 < max_steer < math.pi / 2:
        raise ValueError(f"max_steer must be an angle in (0, pi/2) rad; got {max_steer!r}")
    max_steer = float(max_steer)
    mech = car_mechanics(params)
    base = reduce_lagrangian(
        mech.q,
        mech.dq,
        mech.input_map,
        lagrangian=mech.lagrangian,
        kinematics=mech.kinematics,
        constraints=mech.constraints,
        dissipation=mech.dissipation,
        name="car_like",
        state_labels=("x", "y", "phi", "delta", "v", "delta_dot"),
        input_labels=("tau_drive", "tau_steer"),
    )
    wheelbase = params.wheelbase
    # The output point is the rear-axle midpoint, the model's own (x, y): both output maps are the identity.
    return make_robot(
        base, flatness=lambda D: car_flatness(D, wheelbase), flat_order=4, angle_indices=(2,),
        rotation_invariant=True, output_name="rear-axle midpoint", default_Q=DEFAULT_Q, default_R=DEFAULT_R,
        default_torque_limit=DEFAULT_TORQUE_LIMIT, cls=CarLike, params=params, max_steer=max_steer,
        state_lower=steering_limits(-max_steer), state_upper=steering_limits(max_steer),
    )  # type: ignore[return-value]


__all__ = ["DEFAULT_MAX_STEER", "DEFAULT_Q", "DEFAULT_R", "DEFAULT_TORQUE_LIMIT", "CarLike", "CarMechanics",
           "CarParams", "car_flatness", "car_like", "car_mechanics", "time_derivative"]
