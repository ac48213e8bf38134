"""The differential-drive robot (seed sec. 2.4.2, Examples 2.9 and 2.10).

Coordinates q = [x, y, phi], inputs u = [tau_r, tau_l], pseudo-velocities
v = [v, omega] (forward speed of the axle midpoint and yaw rate). The mass
centre lies d ahead of the axle midpoint. Two coordinate choices:

- ``"mass"``: (x, y) is the mass centre (xc, yc) (Example 2.9, eq. 2.70);
- ``"geometric"``: (x, y) is the axle midpoint (Example 2.10).

With d = 0 both give eq. 2.68. All three forms are built by the general
builder :func:`models.lagrange.reduce_lagrangian` from the Lagrangian
L = m/2 |pc'|^2 + J/2 phi'^2 (eq. 2.63), the wheel-force map E and the
kinematic matrix S; no equation of motion is written by hand here.

On eq. 2.71 (the geometric-centre model as printed): it is garbled in the seed.
The builder gives the same pseudo-acceleration equations as eq. 2.70,

    v' = d omega^2 + (tau_r + tau_l) / (m r)
    omega' = (-m d omega v + L (tau_r - tau_l) / (2 r)) / (m d^2 + J),

which is what physics demands: v and omega are the same physical quantities
(speed of the axle midpoint, yaw rate) whichever point the coordinates
describe, so their dynamics cannot depend on that choice. The printed 2.71
instead has terms in cos(2 phi) and sin(2 phi) (and drops the forward-force
term), which would make the robot's acceleration depend on its absolute
heading on a flat floor. ``tests/test_diffdrive.py`` evaluates the printed
form and shows it violates this invariance while the derived one satisfies it.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from .lagrange import ReducedModel, reduce_lagrangian
from .reference import tangent_kinematics
from .robot import ParametricRobot, Robot, check_parameters, make_robot

COORDINATES = ("mass", "geometric")


@dataclass(frozen=True)
class DiffDriveParams:
    """Physical parameters of a differential-drive robot (defaults: Example 2.11).

    Attributes
    ----------
    m : float
        Mass in kg (> 0).
    J : float
        Yaw moment of inertia about the mass centre in kg m^2 (> 0).
    L : float
        Track width, the distance between the wheels, in m (> 0).
    r : float
        Wheel radius in m (> 0).
    d : float
        Distance of the mass centre ahead of the axle midpoint in m (finite).
    """

    m: float = 0.75
    J: float = 0.001
    L: float = 0.075
    r: float = 0.024
    d: float = 0.01

    def __post_init__(self) -> None:
        check_parameters(self, {"m": "mass", "J": "inertia", "L": "track width", "r": "wheel radius",
                                "d": "offset"}, signed=("d",))


@dataclass(frozen=True, kw_only=True)
class DiffDrive(Robot):
    """Reduced model of the differential drive, with its parameters and coordinates.

    A :class:`models.Robot` whose output point is the axle midpoint (the flat
    output): ``output_from_state`` ``(x) -> x_axle`` and ``state_from_output``
    ``(x_axle) -> x`` map between the model's state and the axle midpoint's
    [x, y, phi, v, omega]; ``axle_from_state`` and ``state_from_axle`` are the
    same Functions under the robot's own names. ``wheel_speeds``
    ``(x) -> [w_r, w_l]`` in rad/s. The heading (state 2) is the only angle;
    the dynamics are invariant under rotations of the floor.
    """

    params: DiffDriveParams = DiffDriveParams()
    coordinates: str = "mass"
    state_from_axle: ca.Function
    axle_from_state: ca.Function


#: Default weights on [x, y, phi, v, omega] errors (m, rad, m/s, rad/s) and on u - u_ff (N m),
#: and the default torque bound in N m (four times the figure-eight's peak feedforward).
DEFAULT_Q = (1e4, 1e4, 1e1, 1e0, 1e-2)
DEFAULT_R = (1e5, 1e5)
DEFAULT_TORQUE_LIMIT = 5e-3


def diff_drive_flatness(D: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The differential drive's flatness map: axle-midpoint state and [v', omega'] from D = [p, p', p'', p'''].

    The axle midpoint is the flat output: its heading is the path's tangent,
    v the path speed, omega the tangent's turn rate (Listing 2.3, lines
    10-14). Usable by any robot with the differential drive's kinematics (on
    an incline, with friction, ...): ``make_robot(..., flatness=diff_drive_flatness, flat_order=3)``.
    """
    tangent = tangent_kinematics(D[:, 1], D[:, 2], D[:, 3])  # phi, v, omega, v', omega'
    return ca.vertcat(D[:, 0], tangent[:3]), tangent[3:5]


def diff_drive(params: DiffDriveParams | None = None, coordinates: str = "mass") -> DiffDrive:
    """Differential-drive model in mass-centre or geometric-centre coordinates.

    Parameters
    ----------
    params : DiffDriveParams, optional
        Robot parameters (default: Example 2.11).
    coordinates : {"mass", "geometric"}
        Which point (x, y) describes: the mass centre (eq. 2.70) or the axle
        midpoint (Example 2.10). With ``params.d == 0`` both give eq. 2.68.

    Returns
    -------
    DiffDrive
    """
    params = _checked("params", params, coordinates)
    base, to_state, to_axle, wheel_speeds = _equations(
        (params.m, params.J, params.L, params.r, params.d), coordinates)
    return make_robot(
        base, flatness=diff_drive_flatness, flat_order=3, angle_indices=(2,), output_from_state=to_axle,
        state_from_output=to_state, rotation_invariant=True, output_name="axle midpoint",
        default_Q=DEFAULT_Q, default_R=DEFAULT_R, default_torque_limit=DEFAULT_TORQUE_LIMIT,
        wheel_speeds=wheel_speeds,
        cls=DiffDrive, params=params, coordinates=coordinates, state_from_axle=to_state, axle_from_state=to_axle,
    )  # type: ignore[return-value]

def diff_drive_parametric(coordinates: str = "mass", nominal: DiffDriveParams | None = None) -> ParametricRobot:
    """The differential drive of :func:`diff_drive` with its parameters (m, J, L, r, d) an input ``p``.

    The same equations, built by the same code on CasADi symbols: at ``p = values(params)`` its
    Functions equal those of ``diff_drive(params, coordinates)`` to round-off.

    Parameters
    ----------
    coordinates : {"mass", "geometric"}
    nominal : DiffDriveParams, optional
        Where the builder's numeric steps are made (default: Example 2.11); the Functions hold for any
        parameters whose reduced model has the same structure (positive m, J, L, r).

    Returns
    -------
    ParametricRobot
    """
    nominal = _checked("nominal", nominal, coordinates)
    labels = ("m", "J", "L", "r", "d")
    p = ca.SX.sym("p", len(labels))
    base, to_state, to_axle, _ = _equations(tuple(p[i] for i in range(len(labels))), coordinates, p,
                                            tuple(float(getattr(nominal, k)) for k in labels))
    return ParametricRobot(name=base.name, nq=base.nq, nx=base.nx, nu=base.nu, parameter_labels=labels,
                           forward=base.forward, output_from_state=to_axle, state_from_output=to_state)


def _checked(name: str, params: DiffDriveParams | None, coordinates: str) -> DiffDriveParams:
    """``params`` (default: Example 2.11), checked with ``coordinates``; a ValueError naming ``name`` otherwise."""
    params = DiffDriveParams() if params is None else params
    if not isinstance(params, DiffDriveParams):
        raise ValueError(f"{name} must be a DiffDriveParams; got {type(params).__name__}")
    if coordinates not in COORDINATES:
        raise ValueError(f"coordinates={coordinates!r}: expected one of {COORDINATES}")
    return params


def _equations(values: tuple, coordinates: str, parameters: ca.SX | None = None,
               nominal: tuple[float, ...] | None = None) -> tuple[ReducedModel, ca.Function, ca.Function, ca.Function]:
    """The reduced model, ``state_from_axle``, ``axle_from_state`` and ``wheel_speeds`` at ``values`` =
    (m, J, L, r, d): numbers, or the symbols ``parameters`` (numeric steps at ``nominal``; every Function
    then takes them as its last input)."""
    m, J, L, r, d = values

    q = ca.SX.sym("q", 3)
    dq = ca.SX.sym("dq", 3)
    phi = q[2]
    c, s = ca.cos(phi), ca.sin(phi)
    if coordinates == "mass":
        mass_centre_velocity = dq[:2]
        S = ca.vertcat(ca.horzcat(c, -d * s), ca.horzcat(s, d * c), ca.horzcat(0, 1))  # Example 2.9
        A = ca.horzcat(-s, c, -d)  # Example 2.9
    else:
        mass_centre_velocity = dq[:2] + d * dq[2] * ca.vertcat(-s, c)
        S = ca.vertcat(ca.horzcat(c, 0), ca.horzcat(s, 0), ca.horzcat(0, 1))  # eq. 2.59
        A = ca.horzcat(-s, c, 0)  # eq. 2.60
    lagrangian = 0.5 * m * ca.sumsqr(mass_centre_velocity) + 0.5 * J * dq[2] ** 2  # eq. 2.63
    # Wheel forces tau/r along the heading act at the wheel contacts; their virtual
    # work gives E (Example 2.9): the offset d drops out of the yaw row.
    E = ca.vertcat(ca.horzcat(c, c), ca.horzcat(s, s), ca.horzcat(L / 2, -L / 2)) / r
    base = reduce_lagrangian(
        q,
        dq,
        E,
        lagrangian=lagrangian,
        kinematics=S,
        constraints=A,
        name=f"diff_drive_{coordinates}",
        state_labels=("x", "y", "phi", "v", "omega"),
        input_labels=("tau_r", "tau_l"),
        parameters=parameters,
        parameter_values=nominal,
    )

    xa = ca.SX.sym("x_axle", 5)
    e = ca.vertcat(ca.cos(xa[2]), ca.sin(xa[2]))
    shift = d if coordinates == "mass" else 0.0  # model point = axle point + shift * e
    state_from_axle = ca.vertcat(xa[:2] + shift * e, xa[2:])
    xs = ca.SX.sym("x", 5)
    es = ca.vertcat(ca.cos(xs[2]), ca.sin(xs[2]))
    axle_from_state = ca.vertcat(xs[:2] - shift * es, xs[2:])
    wheel = ca.vertcat(xs[3] + xs[4] * L / 2, xs[3] - xs[4] * L / 2) / r

    extra, names = ([], []) if parameters is None else ([parameters], ["p"])
    return (base, ca.Function("state_from_axle", [xa, *extra], [state_from_axle], ["x_axle", *names], ["x"]),
            ca.Function("axle_from_state", [xs, *extra], [axle_from_state], ["x", *names], ["x_axle"]),
            ca.Function("wheel_speeds", [xs, *extra], [wheel], ["x", *names], ["wheel_speeds"]))
