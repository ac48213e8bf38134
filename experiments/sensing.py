"""What a scenario measures and how it estimates: its sensor spec and its estimator.

:class:`experiments.scenarios.Scenario` names a sensor (:data:`SENSORS`) and an estimator
(:data:`ESTIMATORS`); :func:`scenario_sensor` and :func:`scenario_estimator` build them. A sensor with a
``delay`` (the scenario's ``measurement_delay``) delivers its readings late; the estimator is told the
delay (``compensated``: its own sensor has it, so it fuses each reading at its instant) or not (it takes
what arrives as a reading of now).
"""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np

from models.robot import Robot
from models.sensors import FullStateSensor, PoseSensor, Sensor, WheelEncoders, combine
from mpc.estimation import ExtendedKalmanFilter, MovingHorizonEstimator

#: What a scenario's sensor can measure (``Scenario.sensor``).
SENSORS = ("full", "pose", "encoders", "pose+encoders")
#: Estimators between sensor and controller (``Scenario.estimator``).
ESTIMATORS = ("none", "ekf", "mhe")
#: Keys of ``Scenario.estimator_options``: the keyword arguments of the estimators (``horizon``:
#: the MHE's only) but those the scenario sets itself.
ESTIMATOR_OPTIONS = tuple(name for name in inspect.signature(MovingHorizonEstimator).parameters
                          if name not in ("model", "sensor", "dt", "x0", "integrator", "integrator_steps"))
#: The MHE's default window (its ``horizon``), in samples.
MHE_HORIZON = inspect.signature(MovingHorizonEstimator).parameters["horizon"].default
#: Noise an estimator assumes for an exact full-state sensor (position m, heading rad, relative speed):
#: a Kalman filter needs a positive measurement covariance.
ASSUMED_EXACT_NOISE = (1e-4, 1e-3, 1e-3)


def scenario_sensor(kind: str, noise: tuple[float, float, float], encoder_counts: int, dt: float,
                    delay: float = 0.0, assumed: bool = False) -> Sensor:
    """The sensor ``kind`` (one of :data:`SENSORS`) with ``noise`` (position m, heading rad, relative speed).

    ``delay``: seconds from the instant measured to the arrival (the encoders share it when combined with
    the pose). ``assumed``: the sensor as an estimator models it: a channel without noise (an exact
    measurement) gets :data:`ASSUMED_EXACT_NOISE` (a Kalman filter needs a positive covariance).
    """
    position, heading, speed = noise
    if assumed:
        position, heading, speed = (v if v > 0 else a for v, a in zip(noise, ASSUMED_EXACT_NOISE))
    if kind == "full":
        return FullStateSensor(position, heading, speed, delay=delay)
    pose = PoseSensor(position, heading, delay=delay)
    if kind == "pose":
        return pose
    encoders = WheelEncoders(encoder_counts, dt, delay=delay)
    return encoders if kind == "encoders" else combine(pose, encoders)


def scenario_estimator(kind: str, model: Robot, sensor: Sensor, dt: float, x0: np.ndarray, integrator: str,
                       integrator_steps: int, options: dict[str, Any]) -> Any:
    """A fresh estimator ``kind`` (one of :data:`ESTIMATORS`) on ``model`` and ``sensor``, or None for "none".

    ``options`` are its keyword arguments (:data:`ESTIMATOR_OPTIONS`; the MHE's own are left out of an EKF).
    """
    if kind not in ESTIMATORS:
        raise ValueError(f"estimator {kind!r}: expected one of {ESTIMATORS}")
    if kind == "none":
        return None
    cls = ExtendedKalmanFilter if kind == "ekf" else MovingHorizonEstimator
    options = dict(options)
    if kind == "ekf":  # the MHE's own settings
        for name in set(options) - set(inspect.signature(ExtendedKalmanFilter).parameters):
            options.pop(name)
    return cls(model, sensor, dt, x0=x0, integrator=integrator, integrator_steps=integrator_steps, **options)


__all__ = ["ASSUMED_EXACT_NOISE", "ESTIMATORS", "ESTIMATOR_OPTIONS", "MHE_HORIZON", "SENSORS", "scenario_estimator",
           "scenario_sensor"]
