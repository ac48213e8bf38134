"""Checks shared by the estimators: sample times, late readings, standard deviations, covariances, the gate, the
bound sensor."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from models.robot import Robot
from models.sensors import Measurement, Sensor

#: A prediction must span one sample: |t - t_prev - dt| <= TIME_TOLERANCE dt + TIME_ULPS ulp(t).
TIME_TOLERANCE = 1e-6


#: Float spacings of t added to the sample tolerance: a clock far from zero (unix time, t ~ 1.7e9 s, where
#: the spacing is 2.4e-7 s) rounds each t by up to half a spacing, beyond TIME_TOLERANCE dt.
TIME_ULPS = 4


#: The range of every variance the estimators are given (a std squared, an eigenvalue of a covariance).
#: They multiply two covariances (A P A', K S K') and invert them (S^-1, the MHE's weights), so v^2 and
#: 1 / v^2 must be finite with room for sums: outside this range the first updates overflow to inf or NaN.
MIN_VARIANCE = 1e-150


MAX_VARIANCE = 1e150


#: The most samples a reading may be late (a sensor's delay in samples): the history an estimator keeps.
MAX_DELAY_SAMPLES = 10_000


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
    if np.any(arr < math.sqrt(MIN_VARIANCE)) or np.any(arr > math.sqrt(MAX_VARIANCE)):  # squared: may overflow
        raise ValueError(f"{name}={value!r}: its squares (the variances) must lie in [{MIN_VARIANCE:g}, "
                         f"{MAX_VARIANCE:g}], so that their products and inverses stay finite")
    return arr


def covariance_in_range(name: str, C: np.ndarray) -> np.ndarray:
    """``C`` (symmetric, checked by ``models.robot.square_weight``), or a ValueError naming ``name`` when an
    eigenvalue lies outside [MIN_VARIANCE, MAX_VARIANCE] (its square or its inverse would overflow)."""
    eig = np.linalg.eigvalsh(C)
    if eig.min() < MIN_VARIANCE or eig.max() > MAX_VARIANCE:
        raise ValueError(f"{name} has eigenvalues in [{eig.min():.3g}, {eig.max():.3g}]: they must lie in "
                         f"[{MIN_VARIANCE:g}, {MAX_VARIANCE:g}], so that products and inverses of the "
                         "covariances stay finite")
    return C


def chi_square_tail(x: float, dof: int) -> float:
    """P(X > x) for X chi-square with ``dof`` (a positive integer) degrees of freedom, in closed form.

    With h = x / 2: e^-h sum_{i < dof/2} h^i / i! for an even ``dof``, and
    erfc(sqrt h) + e^-h sum_{i < (dof-1)/2} h^(i+1/2) / Gamma(i + 3/2) for an odd one.
    """
    h = 0.5 * x
    if dof % 2 == 0:
        term = total = 1.0
        for i in range(1, dof // 2):
            term *= h / i
            total += term
        return math.exp(-h) * total
    term, total = 2.0 * math.sqrt(h / math.pi), 0.0  # h^(1/2) / Gamma(3/2)
    for i in range((dof - 1) // 2):
        total += term
        term *= h / (i + 1.5)
    return math.erfc(math.sqrt(h)) + math.exp(-h) * total


def chi_square_quantile(probability: float, dof: int) -> float:
    """x with P(X <= x) = ``probability`` for X chi-square with ``dof`` degrees of freedom (bisection on the
    upper tail, so that probabilities near 1 keep their precision)."""
    tail = 1.0 - probability
    lo, hi = 0.0, float(dof) + 10.0
    while chi_square_tail(hi, dof) > tail:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi_square_tail(mid, dof) > tail:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-14 * hi:
            break
    return 0.5 * (lo + hi)


def gate_threshold(probability: object, ny: int) -> float | None:
    """The chi-square quantile of ``probability`` with ``ny`` degrees of freedom (None: no gate).

    A reading whose normalised innovation squared e' S^-1 e exceeds it is rejected by the gate: with the
    filter's own noise model, a fraction 1 - probability of the normal readings are.
    """
    if probability is None:
        return None
    if isinstance(probability, bool) or not isinstance(probability, (int, float, np.floating)) \
            or not 0.0 < probability < 1.0:
        raise ValueError(f"gate_probability must be a probability in (0, 1) (e.g. 0.9999), or None to switch "
                         f"the innovation gate off; got {probability!r}")
    return chi_square_quantile(float(probability), ny)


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


def delay_samples(delay: float, dt: float) -> int:
    """How many samples late a reading of a sensor with ``delay`` (s) is fused: delay / dt rounded up (to
    TIME_TOLERANCE), the history an estimator keeps; a ValueError when ``delay`` is not a non-negative
    finite number or exceeds MAX_DELAY_SAMPLES samples."""
    if isinstance(delay, bool) or not isinstance(delay, (int, float, np.floating, np.integer)) \
            or not math.isfinite(delay) or delay < 0:
        raise ValueError(f"the sensor's delay must be a non-negative finite number of seconds (from the instant "
                         f"measured to the arrival); got {delay!r}")
    samples = max(0, math.ceil(delay / dt - TIME_TOLERANCE))
    if samples > MAX_DELAY_SAMPLES:
        raise ValueError(f"the sensor's delay {delay!r} s is {samples} samples of dt = {dt}: an estimator keeps at "
                         f"most MAX_DELAY_SAMPLES = {MAX_DELAY_SAMPLES} samples of history")
    return samples


def reading_lag(measured_at: float, t: float, dt: float, tolerance: float, history: int, available: int,
                last_reading: float | None) -> int:
    """The samples between a reading's instant ``measured_at`` and now ``t`` (0: on time), or a ValueError.

    Refused: ``measured_at`` not finite, after t, not on a sample (to ``tolerance`` per sample), older
    than ``history`` samples (the estimator's, from its sensor's delay) or than the ``available``
    estimates (the updates since the start), or not after ``last_reading`` (the previous finite
    reading's instant, None: not checked).
    """
    if isinstance(measured_at, bool) or not isinstance(measured_at, (int, float, np.floating, np.integer)) \
            or not math.isfinite(measured_at):
        raise ValueError(f"measured_at must be a finite number of seconds (the instant the reading describes); "
                         f"got {measured_at!r}")
    measured_at = float(measured_at)
    age = t - measured_at
    if age < -tolerance:
        raise ValueError(f"measured_at={measured_at!r} is after t={t!r}: a reading describes an instant that has "
                         "passed (a delay is never negative)")
    lag = max(0, round(age / dt))
    if abs(age - lag * dt) > tolerance * max(1, lag):
        raise ValueError(f"measured_at={measured_at!r} is not a sample of t={t!r}: t - measured_at = {age!r} s "
                         f"is not a whole number of samples (dt = {dt})")
    if lag > history:
        raise ValueError(f"the reading of measured_at={measured_at!r} is {lag} sample(s) old at t={t!r}; the "
                         f"estimator keeps {history} sample(s) of history (its sensor's delay in samples): give "
                         "the sensor the delay its readings have (models.sensors, delay=)")
    if lag > available:
        raise ValueError(f"the reading of measured_at={measured_at!r} is {lag} sample(s) old, before the "
                         f"estimator's first update ({available} earlier estimate(s)): nothing to correct there")
    if last_reading is not None and measured_at <= last_reading + tolerance:
        raise ValueError(f"measured_at={measured_at!r} is not after the previous reading's instant "
                         f"{last_reading!r}: readings are fused in time order, each once")
    return lag
