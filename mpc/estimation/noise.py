"""Default noise of the estimators, from the model's own scales (:func:`default_noise`).

Per sample:

- process noise on the coordinates: DEFAULT_POSITION_STD on the position rows, DEFAULT_ANGLE_STD on the other
  coordinates. The kinematics (the nonholonomic constraints integrated by RK4) are exact to far below that;
  what a model gets wrong enters through the forces, that is through the pseudo-velocities and the disturbance;
- process noise on the pseudo-velocities: what white torque noise of DEFAULT_TORQUE_NOISE_FRACTION of the
  default torque limit held over a sample does to them, dt |B sigma| with B = df/du at rest: the model is
  taken as right, its errors are left to the disturbance;
- the disturbance's random walk: DEFAULT_DISTURBANCE_FRACTION of the torque limit per sample;
- the initial covariance: the scenarios' start offset on the coordinates, on the pseudo-velocities what the
  torque limit does in DEFAULT_INITIAL_SPEED_TIME, and DEFAULT_INITIAL_DISTURBANCE_FRACTION of the torque
  limit on d.

How these defaults were chosen (the tracking errors they give) is in the README's estimation section.
A model without ``default_torque_limit`` has no torque scale: give ``process_std`` (or
``process_covariance``), ``disturbance_std`` and ``P0`` to the estimators.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from models.robot import Robot, check_controlled

#: Default process noise std per sample on the position rows (m) and on the other coordinates (rad).
DEFAULT_POSITION_STD = 1e-6


DEFAULT_ANGLE_STD = 1e-5


#: White torque noise, as a fraction of the default torque limit, that sets the pseudo-velocities' process noise.
DEFAULT_TORQUE_NOISE_FRACTION = 2e-4


#: The disturbance's random-walk std per sample as a fraction of the default torque limit.
DEFAULT_DISTURBANCE_FRACTION = 0.004


#: Initial std: positions (m), other coordinates (rad), the pseudo-velocities' horizon at full torque (s),
#: and the disturbance as a fraction of the torque limit.
DEFAULT_INITIAL_POSITION_STD = 0.05


DEFAULT_INITIAL_ANGLE_STD = 0.2


DEFAULT_INITIAL_SPEED_TIME = 0.1


DEFAULT_INITIAL_DISTURBANCE_FRACTION = 0.2


@dataclass(frozen=True, eq=False)
class NoiseSettings:
    """Covariances per sample of the estimators' stochastic model.

    Attributes
    ----------
    process_covariance : ndarray (nx, nx)
        Q_x of the state's process noise.
    disturbance_covariance : ndarray (nd, nd)
        Q_d of the disturbance's random walk (0 x 0 without a disturbance model).
    initial_covariance : ndarray (nz, nz)
        P0 of z = [x; d].
    """

    process_covariance: np.ndarray
    disturbance_covariance: np.ndarray
    initial_covariance: np.ndarray


def _input_gain(model: Robot) -> np.ndarray:
    """B = d xdot / du of the pseudo-velocity rows at rest (x = 0, u = 0), nv x nu."""
    x, u = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu)
    B = ca.Function("B", [x, u], [ca.jacobian(model.forward(x, u), u)])
    return np.asarray(B(np.zeros(model.nx), np.zeros(model.nu)))[model.nq:]


def _torque_scale(model: Robot, what: str) -> np.ndarray:
    limit = model.default_torque_limit
    if limit is None or not np.all(np.isfinite(limit)):
        raise ValueError(f"model {model.name!r} has no finite default_torque_limit to scale the default {what} "
                         "from: give it explicitly")
    return np.asarray(limit, dtype=float)


def default_noise(model: Robot, dt: float, disturbance: bool = True) -> NoiseSettings:
    """The default covariances for ``model`` sampled at ``dt`` (see the module's docstring for the rules).

    Raises
    ------
    ValueError
        When the model has no finite ``default_torque_limit`` (no torque scale).
    """
    model = check_controlled(model)
    if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds; got {dt!r}")
    nq = model.nq
    limit = _torque_scale(model, "noise")
    B = _input_gain(model)
    coordinate_std = np.full(nq, DEFAULT_ANGLE_STD)
    coordinate_std[list(model.position_indices)] = DEFAULT_POSITION_STD
    speed_std = dt * np.sqrt(np.square(B) @ np.square(DEFAULT_TORQUE_NOISE_FRACTION * limit))
    initial_coordinate = np.full(nq, DEFAULT_INITIAL_ANGLE_STD)
    initial_coordinate[list(model.position_indices)] = DEFAULT_INITIAL_POSITION_STD
    initial_speed = DEFAULT_INITIAL_SPEED_TIME * np.sqrt(np.square(B) @ np.square(limit))
    nd = model.nu if disturbance else 0
    d_std = (DEFAULT_DISTURBANCE_FRACTION * limit)[:nd]
    initial = np.concatenate([initial_coordinate, initial_speed, (DEFAULT_INITIAL_DISTURBANCE_FRACTION * limit)[:nd]])
    return NoiseSettings(process_covariance=np.diag(np.concatenate([coordinate_std, speed_std]) ** 2),
                         disturbance_covariance=np.diag(d_std**2), initial_covariance=np.diag(initial**2))
