"""Reference states and inverse-dynamics feedforward torques (seed eq. 2.56, Example 2.11).

Two modes:

- ``"book"``: what Listing 2.3 computes. The axle-midpoint reference
  [x_r, y_r, phi_r, v_r, omega_r] is taken as the model's state as it stands
  (in mass-centre coordinates the robot is then asked to put its mass centre
  on the axle-midpoint path, which it cannot do exactly).
- ``"exact"``: the consistent reference. The reference state is the model
  state of a robot whose axle midpoint follows the path
  (mass centre = axle midpoint + d (cos phi, sin phi)); driving the nominal
  model with these torques from the reference initial state reproduces the
  reference up to integration error.

In both modes the torques are the inverse model u = E~^-1 (M~ v' + V~) along the
reference state. For a controller that holds each torque over a sample of
length dt, :func:`zoh_feedforward` gives the torque at the interval's midpoint
(default) or its average over the interval (Gauss-Legendre quadrature).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .diffdrive import DiffDrive
from .reference import Reference, _times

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
    state : ndarray (K, 5)
        Reference state [x, y, phi, v, omega] in the model's coordinates
        (heading unwrapped, continuous).
    vdot : ndarray (K, 2)
        Reference pseudo-accelerations [v', omega'].
    torque : ndarray (K, 2)
        Feedforward torques [tau_r, tau_l] in N m (held-sample variant when
        sampled with ``zoh_dt``).
    axle : ndarray (K, 5)
        Axle-midpoint reference [x_r, y_r, phi_r, v_r, omega_r].
    """

    t: np.ndarray
    state: np.ndarray
    vdot: np.ndarray
    torque: np.ndarray
    axle: np.ndarray


def _check(model: DiffDrive, reference: Reference, mode: str) -> None:
    if not isinstance(model, DiffDrive):
        raise ValueError(f"model must be a DiffDrive (from models.diff_drive); got {type(model).__name__}")
    if not isinstance(reference, Reference):
        raise ValueError(f"reference must be a models.Reference; got {type(reference).__name__}")
    if mode not in FEEDFORWARD_MODES:
        raise ValueError(f"mode={mode!r}: expected one of {FEEDFORWARD_MODES}")


def feedforward_function(model: DiffDrive, reference: Reference, mode: str = "exact") -> ca.Function:
    """Symbolic reference and feedforward as one CasADi Function of time.

    Returns
    -------
    casadi.Function
        ``t -> (x_ref (5), vdot_ref (2), u_ff (2))``; the heading of ``x_ref``
        lies in (-pi, pi] (callers unwrap it along their own time grids).
    """
    _check(model, reference, mode)
    t = ca.SX.sym("t")
    flat = reference.flat(t)
    axle = flat[:5]
    vdot = flat[5:7]
    state = model.state_from_axle(axle) if mode == "exact" else axle
    torque = model.inverse(state, vdot)  # eq. 2.56
    return ca.Function(
        f"feedforward_{mode}", [t], [state, vdot, torque], ["t"], ["x_ref", "vdot_ref", "u_ff"]
    )


def zoh_feedforward(
    model: DiffDrive, reference: Reference, dt: float, mode: str = "exact", rule: str = "midpoint"
) -> ca.Function:
    """Feedforward torque to hold over [t, t + dt): ``t -> u``.

    Parameters
    ----------
    rule : {"midpoint", "average", "start"}
        The continuous-time torque at t + dt/2 (default), its mean over the
        interval (4-point Gauss-Legendre), or its value at t (what Listing 2.3
        does; first-order accurate only). Measured on the figure-eight with
        dt = 0.033 s, open loop on the CVODES plant over 30 s, the maximum
        position error is 7.5e-5 m with the midpoint rule, 2.7e-4 m with the
        average and 1.0e-2 m with the torque sampled at t.
    """
    _check(model, reference, mode)
    if rule not in ZOH_RULES:
        raise ValueError(f"rule={rule!r}: expected one of {ZOH_RULES}")
    if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds; got {dt!r}")
    ff = feedforward_function(model, reference, mode)
    t = ca.SX.sym("t")
    if rule == "midpoint":
        u = ff(t + 0.5 * dt)[2]
    elif rule == "start":
        u = ff(t)[2]
    else:
        u = sum(w * ff(t + s * dt)[2] for s, w in zip(_GL_NODES, _GL_WEIGHTS))
    return ca.Function(f"zoh_feedforward_{rule}", [t], [u], ["t"], ["u_ff"])


def sample_reference(
    model: DiffDrive,
    reference: Reference,
    times: np.ndarray,
    mode: str = "exact",
    zoh_dt: float | None = None,
    zoh_rule: str = "midpoint",
) -> ReferenceSamples:
    """Reference states and feedforward torques at ``times`` (vectorised).

    Parameters
    ----------
    model : DiffDrive
        Gives the coordinates of the reference state and the inverse model.
    reference : Reference
        Axle-midpoint path.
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
    _check(model, reference, mode)
    times = _times("times", times)
    flat = reference.sample(times)
    axle, vdot = flat[:, :5], flat[:, 5:7]
    ff = feedforward_function(model, reference, mode).map(times.size)
    state, _, torque = (np.asarray(a).T for a in ff(times.reshape(1, -1)))
    state[:, 2] = axle[:, 2]  # continuous heading
    if zoh_dt is not None:
        torque = np.asarray(zoh_feedforward(model, reference, zoh_dt, mode, zoh_rule).map(times.size)(
            times.reshape(1, -1))).T
    bad = ~np.all(np.isfinite(torque), axis=1) | ~np.all(np.isfinite(state), axis=1)
    if bad.any():
        raise ValueError(f"reference {reference.name!r} has no finite heading or torque at t={float(times[bad][0])!r}: "
                         "its speed must not vanish (the flat-output map divides by it)")
    return ReferenceSamples(t=times, state=state, vdot=vdot, torque=torque, axle=axle)
