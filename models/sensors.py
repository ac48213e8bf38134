"""Sensors: what a robot's state looks like through a pose sensor, wheel encoders, or a full-state measurement.

A sensor spec (:class:`FullStateSensor`, :class:`PoseSensor`,
:class:`WheelEncoders`, :class:`CombinedSensor`) is a small frozen dataclass
that knows nothing about a model. ``sensor.on(model)`` binds it to one and
returns a :class:`Measurement`:

- ``h``: the measurement model ``x (nx) -> y (ny)``, a CasADi Function built
  from SX, so estimators can call it on symbols and differentiate it;
- ``covariance``: ``x -> R`` (ny x ny, diagonal), the noise covariance the
  estimators assume;
- ``measure(x, normals)``: the noisy (and quantised) measurement of a true
  state, given ny standard normal draws, so a run repeats exactly from the
  numbers drawn for it;
- ``delay``: how late the measurement arrives (s). The measurement of the
  state at t arrives at t + delay; a :class:`MeasurementQueue` holds the
  measurements in flight and hands over, as :class:`Reading` objects stamped
  with the time they describe, those that have arrived by a given time.

Physics only: no estimator lives here (they are in :mod:`mpc.estimation`).
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .robot import Robot, check_controlled, check_parameters
from .validation import check_vector

#: A reading whose arrival is at most this many seconds after the time asked about counts as arrived
#: (:meth:`MeasurementQueue.arrived`): float sums of sample times and delays differ from products by ~1e-16 s.
ARRIVAL_TOLERANCE = 1e-9

_DELAY_MEANING = "seconds from the instant measured to the arrival"

#: ``noise(y_true, normals) -> y_measured``: how a bound sensor corrupts the true measurement (ny,) given ny
#: standard normal draws.
NoiseModel = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True, eq=False)
class Measurement:
    """A sensor bound to a model (made by ``sensor.on(model)``).

    Attributes
    ----------
    name : str
        What is measured ("pose", "wheel encoders", ...).
    model_name : str
        The model it was bound to.
    nx, ny : int
        Sizes of the state and of the measurement.
    labels : tuple of str (ny,)
        What each row of y is.
    angle_rows : tuple of int
        Rows of y that are angles (estimators wrap their innovations to [-pi, pi)).
    h : casadi.Function
        ``x (nx) -> y (ny)``, the noise-free measurement model (SX: callable on symbols).
    covariance : casadi.Function
        ``x (nx) -> R (ny x ny)``, dense and diagonal: the measurement noise covariance the estimators use.
    noise : callable
        ``noise(y_true, normals) -> y``: the corruption :meth:`measure` applies.
    delay : float
        Seconds (>= 0) between the instant measured and the measurement's
        arrival (the sensor spec's ``delay``; 0: on time). :meth:`measure`
        ignores it; a :class:`MeasurementQueue` applies it.
    """

    name: str
    model_name: str
    nx: int
    ny: int
    labels: tuple[str, ...]
    angle_rows: tuple[int, ...]
    h: ca.Function
    covariance: ca.Function
    noise: NoiseModel
    delay: float = 0.0

    def __post_init__(self) -> None:
        delay = self.delay
        if isinstance(delay, (bool, np.bool_)) or not isinstance(delay, numbers.Real) or not math.isfinite(delay) \
                or delay < 0:
            raise ValueError(f"Measurement.delay ({_DELAY_MEANING}) must be a non-negative finite number; got "
                             f"{delay!r}")
        object.__setattr__(self, "delay", float(delay))

    def measure(self, x: ArrayLike, normals: ArrayLike) -> np.ndarray:
        """The measurement (ny,) of true state ``x`` (nx,) given ``normals``, ny standard normal draws.

        Raises
        ------
        ValueError
            When ``x`` or ``normals`` has the wrong size or is not finite.
        """
        x = check_vector("x", x, self.nx)
        normals = check_vector("normals", normals, self.ny)
        y_true = np.asarray(self.h(x)).ravel()
        return self.noise(y_true, normals)


@runtime_checkable
class Sensor(Protocol):
    """A sensor spec: ``on(model)`` binds it to a model."""

    def on(self, model: Robot) -> Measurement:
        """This sensor on ``model``."""
        ...


def _diagonal_function(name: str, x: ca.SX, variances: ca.SX) -> ca.Function:
    return ca.Function(name, [x], [ca.densify(ca.diag(variances))], ["x"], ["R"])


@dataclass(frozen=True)
class FullStateSensor:
    """The whole output state (``model.output_from_state(x)``, nx rows) with the runner's measurement noise.

    The noise is exactly that of ``experiments.runner.MeasurementNoise.apply``:
    the output point's position rows get ``position_std``, the other coordinate
    rows (index < nq: the heading, a car's steering angle) ``heading_std``, the
    pseudo-velocity rows (index >= nq) ``speed_relative_std`` times the
    absolute true value.

    Attributes
    ----------
    position_std : float
        Standard deviation in m on the output point's x and y (>= 0).
    heading_std : float
        Standard deviation in rad on the other coordinates (>= 0).
    speed_relative_std : float
        Standard deviation of the pseudo-velocity noise relative to the true value (>= 0).
    speed_floor : float
        The smallest |pseudo-velocity| the *covariance* uses (> 0), in each
        row's own units (m/s, rad/s): the covariance of row i is
        ``(speed_relative_std * max(|y_i|, speed_floor))**2``. The noise is
        relative, so near a standstill its true variance tends to 0; an
        estimator given a zero variance would trust that row without limit.
        The default 0.01 (1 cm/s, 0.01 rad/s) is a few percent of the
        figure-eight's speeds (v up to 0.33 m/s); it changes only what the
        estimators assume, never :meth:`Measurement.measure`.
    delay : float
        Seconds (>= 0) from the instant measured to the measurement's arrival.
    """

    position_std: float = 0.0
    heading_std: float = 0.0
    speed_relative_std: float = 0.0
    speed_floor: float = 0.01
    delay: float = 0.0

    def __post_init__(self) -> None:
        check_parameters(self, {"position_std": "position noise std", "heading_std": "heading noise std",
                                "speed_relative_std": "relative speed noise std",
                                "speed_floor": "covariance floor of |speed|", "delay": _DELAY_MEANING},
                         non_negative=("position_std", "heading_std", "speed_relative_std", "delay"))

    def on(self, model: Robot) -> Measurement:
        """This sensor on ``model``: y = ``model.output_from_state(x)``, angle rows ``model.angle_indices``."""
        model = check_controlled(model)
        nx, nq = model.nx, model.nq
        positions = list(model.position_indices)
        x = ca.SX.sym("x", nx)
        y = model.output_from_state(x)
        std = [self.heading_std] * nq + [0.0] * (nx - nq)
        for i in positions:
            std[i] = self.position_std
        variances = ca.vertcat(*[std[i] ** 2 for i in range(nq)],
                               *[(self.speed_relative_std * ca.fmax(ca.fabs(y[i]), self.speed_floor)) ** 2
                                 for i in range(nq, nx)])
        position_std, heading_std, relative_std = self.position_std, self.heading_std, self.speed_relative_std

        def noise(y_true: np.ndarray, normals: np.ndarray) -> np.ndarray:
            # the same operations as MeasurementNoise.apply, in the same order (bit-for-bit equal)
            scale = np.full(nx, heading_std)
            scale[positions] = position_std
            scale[nq:] = relative_std * np.abs(y_true[nq:])
            return y_true + scale * normals

        return Measurement(
            name="full state", model_name=model.name, nx=nx, ny=nx, labels=tuple(model.state_labels),
            angle_rows=tuple(model.angle_indices),
            h=ca.Function("h_full_state", [x], [y], ["x"], ["y"]),
            covariance=_diagonal_function("R_full_state", x, variances), noise=noise, delay=self.delay)


@dataclass(frozen=True)
class PoseSensor:
    """The output point's position and heading (x, y, phi), with white Gaussian noise.

    For the differential drive the output point is the axle midpoint. Rows:
    the ``position_indices`` and ``heading_index`` entries of
    ``model.output_from_state(x)``; the heading row is an angle.

    Attributes
    ----------
    position_std : float
        Standard deviation in m on x and y (>= 0).
    heading_std : float
        Standard deviation in rad on the heading (>= 0).
    delay : float
        Seconds (>= 0) from the instant measured to the measurement's arrival
        (a camera's or a motion-capture system's latency).
    """

    position_std: float
    heading_std: float
    delay: float = 0.0

    def __post_init__(self) -> None:
        check_parameters(self, {"position_std": "position noise std", "heading_std": "heading noise std",
                                "delay": _DELAY_MEANING},
                         non_negative=("position_std", "heading_std", "delay"))

    def on(self, model: Robot) -> Measurement:
        """This sensor on ``model``."""
        model = check_controlled(model)
        rows = [*model.position_indices, model.heading_index]
        x = ca.SX.sym("x", model.nx)
        y = model.output_from_state(x)[rows]
        std = np.array([self.position_std, self.position_std, self.heading_std])
        variances = ca.SX(ca.DM(std**2))

        def noise(y_true: np.ndarray, normals: np.ndarray) -> np.ndarray:
            return y_true + std * normals

        return Measurement(
            name="pose", model_name=model.name, nx=model.nx, ny=3,
            labels=tuple(model.state_labels[i] for i in rows), angle_rows=(2,),
            h=ca.Function("h_pose", [x], [y], ["x"], ["y"]),
            covariance=_diagonal_function("R_pose", x, variances), noise=noise, delay=self.delay)


@dataclass(frozen=True)
class WheelEncoders:
    """Wheel speeds from incremental encoders: quantised, no other noise.

    An encoder counts increments of its wheel's angle, q = 2 pi / cpr each.
    As a function of the state the measurement is modelled as the wheel speed
    w (``model.wheel_speeds(x)``) taken constant over one sample of ``dt``,
    so the count over the sample is round(w dt / q) and

        y = q round(w dt / q) / dt.

    This is an approximation: a real count difference depends on the speed's
    variation over the sample and on where within an increment the wheel
    started (the error of a count difference is up to one increment, not a
    half). The estimators treat the quantisation error as white uniform
    noise of width q / dt: covariance ``(q / dt)**2 / 12`` per wheel, with
    ``h`` the unquantised wheel speeds.

    Attributes
    ----------
    counts_per_revolution : float
        Encoder increments per wheel revolution (> 0).
    dt : float
        Counting window (sample time) in s (> 0).
    delay : float
        Seconds (>= 0) from the instant measured to the measurement's arrival.
    """

    counts_per_revolution: float
    dt: float
    delay: float = 0.0

    def __post_init__(self) -> None:
        check_parameters(self, {"counts_per_revolution": "encoder increments per revolution",
                                "dt": "counting window in s", "delay": _DELAY_MEANING}, non_negative=("delay",))

    @property
    def speed_resolution(self) -> float:
        """q / dt in rad/s: the step between measurable wheel speeds."""
        return 2 * math.pi / self.counts_per_revolution / self.dt

    def on(self, model: Robot) -> Measurement:
        """This sensor on ``model``, which must declare ``wheel_speeds``.

        Raises
        ------
        ValueError
            When the model declares no ``wheel_speeds``.
        """
        model = check_controlled(model)
        if model.wheel_speeds is None:
            raise ValueError(f"WheelEncoders need a model that declares wheel_speeds; model {model.name!r} "
                             "declares none")
        x = ca.SX.sym("x", model.nx)
        w = ca.SX(model.wheel_speeds(x))
        nw = w.numel()
        q, dt = 2 * math.pi / self.counts_per_revolution, self.dt
        variances = ca.SX(ca.DM.ones(nw) * (q / dt) ** 2 / 12)

        def noise(y_true: np.ndarray, normals: np.ndarray) -> np.ndarray:
            return q * np.round(y_true * dt / q) / dt

        return Measurement(
            name="wheel encoders", model_name=model.name, nx=model.nx, ny=nw,
            labels=tuple(f"wheel_speed_{i}" for i in range(nw)), angle_rows=(),
            h=ca.Function("h_wheel_speeds", [x], [w], ["x"], ["y"]),
            covariance=_diagonal_function("R_wheel_encoders", x, variances), noise=noise, delay=self.delay)


@dataclass(frozen=True)
class CombinedSensor:
    """Several sensors read at the same instant: measurements, labels and angle rows stacked in order.

    The covariance is block diagonal (the sensors' noises are independent);
    ``measure`` hands each sensor its own slice of the normal draws. The
    stacked measurement arrives at once, so its sensors must share one
    ``delay`` (a sensor spec without one counts as 0): sensors with different
    delays are separate sensors, each with its own :class:`MeasurementQueue`.

    Attributes
    ----------
    sensors : tuple of sensor specs
        At least one; each has ``on(model)``.
    """

    sensors: tuple[Sensor, ...]

    def __post_init__(self) -> None:
        sensors = tuple(self.sensors) if isinstance(self.sensors, (list, tuple)) else None
        if not sensors:
            raise ValueError(f"CombinedSensor.sensors must be a non-empty sequence of sensors; got {self.sensors!r}")
        for s in sensors:
            if not isinstance(s, Sensor):
                raise ValueError(f"CombinedSensor.sensors must be sensors (with on(model)); got {s!r}")
        delays = [getattr(s, "delay", 0.0) for s in sensors]
        if any(d != delays[0] for d in delays):
            raise ValueError(f"CombinedSensor.sensors must share one delay (their measurements are stacked and "
                             f"arrive together); got delays {delays} s")
        object.__setattr__(self, "sensors", sensors)

    @property
    def delay(self) -> float:
        """The delay its sensors share, in s."""
        return float(getattr(self.sensors[0], "delay", 0.0))

    def on(self, model: Robot) -> Measurement:
        """The stacked measurement of every sensor on ``model``."""
        model = check_controlled(model)
        parts = [s.on(model) for s in self.sensors]
        x = ca.SX.sym("x", model.nx)
        offsets = np.cumsum([0] + [p.ny for p in parts])
        ny = int(offsets[-1])
        y = ca.vertcat(*[p.h(x) for p in parts])
        R = ca.diagcat(*[p.covariance(x) for p in parts])
        angle_rows = tuple(int(o) + r for p, o in zip(parts, offsets) for r in p.angle_rows)

        def noise(y_true: np.ndarray, normals: np.ndarray) -> np.ndarray:
            return np.concatenate([p.noise(y_true[a:b], normals[a:b])
                                   for p, a, b in zip(parts, offsets[:-1], offsets[1:])])

        return Measurement(
            name=" + ".join(p.name for p in parts), model_name=model.name, nx=model.nx, ny=ny,
            labels=tuple(label for p in parts for label in p.labels), angle_rows=angle_rows,
            h=ca.Function("h_combined", [x], [y], ["x"], ["y"]),
            covariance=ca.Function("R_combined", [x], [ca.densify(R)], ["x"], ["R"]), noise=noise,
            delay=parts[0].delay)


def combine(*sensors: Sensor) -> CombinedSensor:
    """``CombinedSensor(sensors)``: e.g. ``combine(PoseSensor(2e-3, 0.01), WheelEncoders(1024, 0.033))``."""
    return CombinedSensor(tuple(sensors))


@dataclass(frozen=True)
class Reading:
    """One measurement as delivered: its value, the instant it describes, and when it arrived.

    Attributes
    ----------
    t : float
        The time the measurement describes (the true state measured is x(t)).
    arrival : float
        When it arrives: ``t + delay``.
    y : ndarray (ny,)
        The measurement (read-only).
    """

    t: float
    arrival: float
    y: np.ndarray


class MeasurementQueue:
    """Measurements of a bound sensor in flight: taken at t, delivered from t + delay on.

    ``queue.measure(t, x, normals)`` measures the true state x(t) now (the
    noise is that instant's) and keeps the :class:`Reading`;
    ``queue.arrived(now)`` hands over, oldest first, every reading that has
    arrived by ``now`` and was not handed over before. A reading whose arrival
    is within :data:`ARRIVAL_TOLERANCE` after ``now`` counts as arrived, so that
    t + delay computed in floating point (0.033 + 0.066) is on time at the
    sample time computed another way (3 * 0.033).

    Parameters
    ----------
    measurement : Measurement
        A bound sensor (``sensor.on(model)``); its ``delay`` is applied.
    """

    def __init__(self, measurement: Measurement) -> None:
        if not isinstance(measurement, Measurement):
            raise ValueError(f"measurement must be a models.Measurement (sensor.on(model)); got "
                             f"{type(measurement).__name__}")
        self.measurement = measurement
        self.delay = float(measurement.delay)
        self._in_flight: deque[Reading] = deque()
        self._last_t = -math.inf

    @property
    def pending(self) -> tuple[Reading, ...]:
        """Readings taken but not yet handed over, oldest first."""
        return tuple(self._in_flight)

    def reset(self) -> None:
        """Drop the readings in flight (a new run)."""
        self._in_flight.clear()
        self._last_t = -math.inf

    def measure(self, t: float, x: ArrayLike, normals: ArrayLike) -> Reading:
        """Measure the true state ``x`` at time ``t``; the reading (returned, and kept) arrives at t + delay.

        Raises
        ------
        ValueError
            When ``t`` is not a finite number or is before the previous
            reading's time, or ``x`` / ``normals`` is bad (:meth:`Measurement.measure`).
        """
        t = _time("t", t)
        if t < self._last_t:
            raise ValueError(f"t={t!r} is before the previous measurement's time {self._last_t!r}: measurements are "
                             "taken in time order")
        y = self.measurement.measure(x, normals)
        y.setflags(write=False)
        reading = Reading(t=t, arrival=t + self.delay, y=y)
        self._in_flight.append(reading)
        self._last_t = t
        return reading

    def arrived(self, now: float) -> tuple[Reading, ...]:
        """The readings arrived by ``now`` (arrival <= now + ARRIVAL_TOLERANCE) not handed over yet, oldest first.

        Raises
        ------
        ValueError
            When ``now`` is not a finite number.
        """
        now = _time("now", now)
        out = []
        while self._in_flight and self._in_flight[0].arrival <= now + ARRIVAL_TOLERANCE:
            out.append(self._in_flight.popleft())
        return tuple(out)


def _time(name: str, value: float) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number of seconds; got {value!r}")
    return float(value)


__all__ = ["ARRIVAL_TOLERANCE", "CombinedSensor", "FullStateSensor", "Measurement", "MeasurementQueue", "NoiseModel",
           "PoseSensor", "Reading", "Sensor", "WheelEncoders", "combine"]
