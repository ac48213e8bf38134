"""Reference states and inverse-dynamics feedforward torques (seed eq. 2.56, Example 2.11), for any robot.

The robot's flatness map (:attr:`models.Robot.flat_output`) turns the path of
its output point and the path's derivatives (to the order the robot needs,
by AD) into the output state and the pseudo-accelerations; the inverse model
u = E~^-1 (M~ v' + V~) then gives the torques. Two modes:

- ``"exact"``: the consistent reference. The reference state is the model
  state of a robot whose output point follows the path (for the
  differential drive in mass-centre coordinates: mass centre = axle midpoint
  + d (cos phi, sin phi)); driving the nominal model with these torques from
  the reference initial state reproduces the reference up to integration
  error.
- ``"book"``: what Listing 2.3 computes: the output-point reference is taken
  as the model's state as it stands (in mass-centre coordinates the robot is
  then asked to put its mass centre on the axle-midpoint path, which it
  cannot do exactly). For a robot whose coordinates describe the output
  point both modes agree.

For a controller that holds each torque over a sample of length dt,
:func:`zoh_feedforward` gives the torque at the interval's midpoint (default),
its average over the interval (Gauss-Legendre quadrature) or its value at the
start.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .reference import Reference, check_times
from .robot import Robot, check_controlled
from .validation import check_positive

FEEDFORWARD_MODES = ("book", "exact")
ZOH_RULES = ("midpoint", "average", "start")

# 4-point Gauss-Legendre nodes and weights on [0, 1].
_GL_NODES = 0.5 + 0.5 * np.array([-0.8611363115940526, -0.3399810435848563, 0.3399810435848563, 0.8611363115940526])
_GL_WEIGHTS = 0.5 * np.array([0.3478548451374538, 0.6521451548625461, 0.6521451548625461, 0.3478548451374538])


@dataclass(frozen=True)
class ReferenceSamples:
    """Reference sampled at times, in a model's coordinates.

    Attributes
    ----------
    t : ndarray (K,)
    state : ndarray (K, nx)
        Reference state in the model's coordinates (heading unwrapped, continuous).
    vdot : ndarray (K, nv)
        Reference pseudo-accelerations.
    torque : ndarray (K, nu)
        Feedforward inputs (held-sample variant when sampled with ``zoh_dt``).
    output : ndarray (K, nx)
        Output-point reference state (for the differential drive the axle
        midpoint's [x_r, y_r, phi_r, v_r, omega_r]); ``axle`` is the same array.
    """

    t: np.ndarray
    state: np.ndarray
    vdot: np.ndarray
    torque: np.ndarray
    output: np.ndarray

    @property
    def axle(self) -> np.ndarray:
        """The output-point reference (the differential drive's axle midpoint)."""
        return self.output


def _check(model: Robot, reference: Reference, mode: str) -> Robot:
    model = check_controlled(model)
    if not isinstance(reference, Reference):
        raise TypeError(f"reference must be a models.Reference; got {type(reference).__name__}")
    if mode not in FEEDFORWARD_MODES:
        raise ValueError(f"mode={mode!r}: expected one of {FEEDFORWARD_MODES}")
    return model


def _flat(model: Robot, reference: Reference, t: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Output state and pseudo-accelerations along the reference at symbolic time t."""
    output, vdot = model.flat_output(reference.derivatives(model.flat_order)(t))
    return output, vdot


def feedforward_function(model: Robot, reference: Reference, mode: str = "exact") -> ca.Function:
    """Symbolic reference and feedforward as one CasADi Function of time.

    Returns
    -------
    casadi.Function
        ``t -> (x_ref (nx), vdot_ref (nv), u_ff (nu))``; the heading of
        ``x_ref`` lies in (-pi, pi] (callers unwrap it along their own time grids).
    """
    model = _check(model, reference, mode)
    t = ca.SX.sym("t")
    output, vdot = _flat(model, reference, t)
    state = model.state_from_output(output) if mode == "exact" else output
    inverse = model.inverse
    if inverse is None:  # make_robot refuses such a model; a Robot built by hand may lack it
        raise TypeError(f"model {model.name!r} has no inverse model: a feedforward needs one input per "
                        "pseudo-velocity")
    torque = inverse(state, vdot)  # eq. 2.56
    return ca.Function(
        f"feedforward_{mode}", [t], [state, vdot, torque], ["t"], ["x_ref", "vdot_ref", "u_ff"]
    )


def zoh_feedforward(
    model: Robot, reference: Reference, dt: float, mode: str = "exact", rule: str = "midpoint"
) -> ca.Function:
    """Feedforward torque to hold over [t, t + dt): ``t -> u``.

    Parameters
    ----------
    rule : {"midpoint", "average", "start"}
        The continuous-time torque at t + dt/2 (default), its mean over the
        interval (4-point Gauss-Legendre), or its value at t (what Listing 2.3
        does; first-order accurate only). The midpoint rule is second-order
        accurate in dt and the most accurate of the three on the figure-eight
        (open loop on the accurate plant; the README's open-loop section).
    """
    _check(model, reference, mode)
    if rule not in ZOH_RULES:
        raise ValueError(f"rule={rule!r}: expected one of {ZOH_RULES}")
    dt = check_positive("dt (s)", dt)  # numpy scalars accepted, True refused
    ff = feedforward_function(model, reference, mode)
    t = ca.SX.sym("t")
    if rule == "midpoint":
        u = ff(t + 0.5 * dt)[2]
    elif rule == "start":
        u = ff(t)[2]
    else:
        u = sum((w * ff(t + s * dt)[2] for s, w in zip(_GL_NODES, _GL_WEIGHTS)), ca.SX.zeros(model.nu))
    return ca.Function(f"zoh_feedforward_{rule}", [t], [u], ["t"], ["u_ff"])


def sample_reference(
    model: Robot,
    reference: Reference,
    times: ArrayLike,
    mode: str = "exact",
    zoh_dt: float | None = None,
    zoh_rule: str = "midpoint",
) -> ReferenceSamples:
    """Reference states and feedforward torques at ``times`` (vectorised).

    Parameters
    ----------
    model : Robot
        Gives the coordinates of the reference state, the flatness map and the inverse model.
    reference : Reference
        Path of the robot's output point.
    times : array_like (K,)
    mode : {"book", "exact"}
    zoh_dt : float, optional
        When given, ``torque`` is the held-sample feedforward of
        :func:`zoh_feedforward` over [t_k, t_k + zoh_dt).
    zoh_rule : {"midpoint", "average", "start"}

    Returns
    -------
    ReferenceSamples
    """
    model = _check(model, reference, mode)
    times = check_times("times", times)
    heading = reference.sample(times)[:, 2]  # the path's tangent, continuous in t
    t = ca.SX.sym("t")
    output, vdot = _flat(model, reference, t)
    ff = feedforward_function(model, reference, mode)
    both = ca.Function("sampled", [t], [output, vdot, *ff(t)]).map(times.size)
    output, vdot, state, _, torque = (np.asarray(a).T for a in both(times.reshape(1, -1)))
    output[:, model.heading_index] = heading
    state[:, model.heading_index] = heading  # the model's heading is the output point's
    if zoh_dt is not None:
        torque = np.asarray(zoh_feedforward(model, reference, zoh_dt, mode, zoh_rule).map(times.size)(
            times.reshape(1, -1))).T
    bad = ~np.all(np.isfinite(torque), axis=1) | ~np.all(np.isfinite(state), axis=1)
    if bad.any():
        raise ValueError(f"reference {reference.name!r} has no finite heading or torque at t={float(times[bad][0])!r}: "
                         "its speed must not vanish (the flatness map divides by it)")
    return ReferenceSamples(t=times, state=state, vdot=vdot, torque=torque, output=output)
