"""Checks shared by the estimators: sample times, standard deviations, covariances, the bound sensor."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from models.robot import Robot
from models.sensors import Measurement, Sensor

#: A prediction must span one sample: |t - t_prev - dt| <= TIME_TOLERANCE dt.
TIME_TOLERANCE = 1e-6


def positive_std(name: str, value: ArrayLike, n: int) -> np.ndarray:
    """One positive finite std or n of them, as an (n,) array, else a ValueError naming ``name``."""
    arr = np.array(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name} must be one number or {n}; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name} must be positive finite numbers (a covariance must be positive definite); "
                         f"got {value!r}")
    return arr


def bind_measurement(sensor: Sensor | Measurement, model: Robot) -> Measurement:
    """``sensor`` bound to ``model`` (a Measurement already bound is checked against it)."""
    if isinstance(sensor, Measurement):
        if sensor.nx != model.nx or sensor.model_name != model.name:
            raise ValueError(f"sensor is bound to model {sensor.model_name!r} (nx = {sensor.nx}), "
                             f"not {model.name!r} (nx = {model.nx})")
        return sensor
    if not isinstance(sensor, Sensor):
        raise TypeError(f"sensor must be a models.sensors sensor (with on(model)) or a Measurement; got {sensor!r}")
    return sensor.on(model)


def check_time(t: float) -> float:
    """``t`` as a float, or a ValueError when it is not a finite number."""
    if isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer)) or not math.isfinite(t):
        raise ValueError(f"t must be a finite number of seconds; got {t!r}")
    return float(t)


def inverse_cholesky(name: str, C: np.ndarray) -> np.ndarray:
    """L^-1 with C = L L' (so |L^-1 e|^2 = e' C^-1 e), or a ValueError when C is not positive definite."""
    try:
        L = np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name} is not positive definite") from None
    return np.linalg.inv(L)
