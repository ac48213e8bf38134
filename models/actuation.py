"""The drive between a commanded and an applied torque: transport delay, slew-rate limit, first-order lag.

A :class:`Drive` turns the command held over each sample into the torque the
wheels receive, in this order (each effect optional)::

    command u_k --delay--> c(t) --rate limit--> r(t) --lag--> a(t) (applied)

- **delay** (``input_delay`` = n dt + f dt, 0 <= f < 1): the torque commanded
  at t reaches the drive at t + input_delay. Over the sample [t_k, t_k + dt)
  the delayed command is u_{k-n-1} on [t_k, t_k + f dt) and u_{k-n} on
  [t_k + f dt, t_k + dt): a fractional delay splits one sample into two holds.
- **rate limit** (``torque_rate_limit`` in N m / s per input): the drive's own
  controller slews its set point r towards c at the limit, continuously:
  r' = torque_rate_limit sign(c - r) until r = c. Within a hold r is linear in time
  with one kink where it meets c, so it is computed exactly (no sub-sampling);
  between any two instants |r(t2) - r(t1)| <= torque_rate_limit |t2 - t1|.
- **lag** (``actuator_time_constant`` T in s per input): the current loop follows the
  set point as a first-order lag, a' = (r - a) / T. With r linear in time
  over a segment (r0 + s t) it has the closed form
  a(t) = a0 + s t + (a0 - r0 + s T) expm1(-t / T) (:func:`lag_response`).

Why this order: the delay is transport (bus, computation) before the drive
sees the command; a drive's controller rate-limits the set point it
receives; its current loop then lags behind that set point. The delay
commutes with both others (all three are time-invariant), the rate limit and
the lag do not (the rate limit is nonlinear): limiting the set point and
lagging it is what a current-controlled drive does.

:meth:`Drive.advance` steps the drive by one sample and returns the pieces
of that sample over which the set point is linear in time
(:class:`DriveSegment`), which :class:`models.Plant` integrates one after
another, and what was applied (:class:`AppliedTorque`). The queue of
commands in flight, the set point and the lag state are the drive's (the
plant's hidden state: a controller sees only the robot's state);
:meth:`Drive.reset` clears them.

Before the first command after a reset the drive holds ``initial_input``:
by default (None) the first command itself, as if the robot had been driven
at that torque forever (a closed loop starting at the feedforward torque
sees no kick); give zeros for a drive switched on at t = 0.
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike

from .validation import check_vector

#: A delay within this fraction of a sample of a whole number of samples is taken as that whole number
#: (``3 * 0.033`` divided by 0.033 is 3.0000000000000004), so that no sample is split into a hold of 1e-16 s.
DELAY_TOLERANCE = 1e-9


@dataclass(frozen=True)
class DriveSegment:
    """A piece of one sample over which the drive's set point is linear in time.

    Attributes
    ----------
    duration : float
        Length of the piece in s (> 0); the pieces of a sample add up to dt.
    applied : ndarray (nu,)
        Applied torque at the piece's start (the lag state; the set point when the drive has no lag).
    set_point : ndarray (nu,)
        Set point r0 at the piece's start (after the delay and the rate limit).
    slope : ndarray (nu,)
        Rate of the set point over the piece in N m / s (0, or +-torque_rate_limit while it slews).
    """

    duration: float
    applied: np.ndarray
    set_point: np.ndarray
    slope: np.ndarray


@dataclass(frozen=True)
class AppliedTorque:
    """The torque a drive applied over one sample [t_k, t_k + dt).

    Attributes
    ----------
    command : ndarray (nu,)
        The command u_k given for this sample.
    start : ndarray (nu,)
        Applied just after t_k.
    end : ndarray (nu,)
        Applied just before t_k + dt (with a rate limit or a lag the applied
        torque is continuous, and ``end`` of a sample is ``start`` of the next;
        successive ``end`` values differ by at most ``torque_rate_limit * dt``).
    mean : ndarray (nu,)
        Average over the sample (its integral divided by dt, in closed form).
    """

    command: np.ndarray
    start: np.ndarray
    end: np.ndarray
    mean: np.ndarray

    @classmethod
    def held(cls, u: np.ndarray) -> AppliedTorque:
        """A torque held unchanged over the sample (an ideal drive): every field is ``u``."""
        u = np.array(u, dtype=float)
        u.setflags(write=False)
        return cls(u, u, u, u)


def lag_response(a0: Any, r0: Any, slope: Any, t: Any, time_constant: Any, expm1: Callable = np.expm1) -> Any:
    """First-order lag a' = (r - a) / T at time t under the set point r = r0 + slope t, from a(0) = a0.

    a(t) = a0 + slope t + (a0 - r0 + slope T) expm1(-t / T), written with
    ``expm1`` (``numpy.expm1`` for numbers, ``casadi.expm1`` for symbols, with
    ``time_constant`` a casadi.DM) so that t << T loses no digits.
    """
    return a0 + slope * t + (a0 - r0 + slope * time_constant) * expm1(-t / time_constant)


def lag_integral(a0: np.ndarray, r0: np.ndarray, slope: np.ndarray, t: float, time_constant: np.ndarray) -> np.ndarray:
    """Integral over [0, t] of :func:`lag_response` (for the mean applied torque of a sample)."""
    return (a0 * t + 0.5 * slope * t * t
            + (a0 - r0 + slope * time_constant) * (-time_constant * np.expm1(-t / time_constant) - t))


class Drive:
    """The torque path command -> delay -> rate limit -> lag, stepped sample by sample.

    Parameters
    ----------
    nu : int
        Number of inputs.
    dt : float
        Sample time in s (> 0): each command is held over one sample.
    input_delay : float
        Transport delay in s (>= 0, finite; any multiple of dt, whole or not).
    actuator_time_constant : float or array (nu,), optional
        Time constant T of the first-order lag in s (> 0, finite), one for all
        inputs or one per input; None: no lag.
    torque_rate_limit : float or array (nu,), optional
        Slew-rate limit of the set point in N m / s (> 0, finite), one for all
        inputs or one per input; None: no limit.
    initial_input : array (nu,), optional
        Torque commanded before the first command after a reset (the delay's
        history, the set point's and the lag's initial value); None: the first
        command itself.

    Raises
    ------
    ValueError
        For a bad argument, naming it (negative, zero, NaN, inf, a boolean, a
        string, the wrong number of entries).
    """

    def __init__(
        self,
        nu: int,
        dt: float,
        input_delay: float = 0.0,
        actuator_time_constant: ArrayLike | None = None,
        torque_rate_limit: ArrayLike | None = None,
        initial_input: ArrayLike | None = None,
    ) -> None:
        if isinstance(nu, bool) or not isinstance(nu, (int, np.integer)) or nu < 1:
            raise ValueError(f"nu must be a positive integer; got {nu!r}")
        self.nu: int = int(nu)
        if (isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not math.isfinite(dt) or dt <= 0):
            raise ValueError(f"dt must be a positive finite number of seconds; got {dt!r}")
        self.dt: float = float(dt)
        if (isinstance(input_delay, (bool, np.bool_)) or not isinstance(input_delay, numbers.Real)
                or not math.isfinite(input_delay) or input_delay < 0):
            raise ValueError(f"input_delay must be a non-negative finite number of seconds; got {input_delay!r}")
        self.input_delay: float = float(input_delay)
        ratio = self.input_delay / self.dt
        whole = math.floor(ratio + DELAY_TOLERANCE)
        fraction = ratio - whole
        #: Whole samples n and fraction f of the delay (input_delay = (n + f) dt, 0 <= f < 1).
        self.delay_samples: int = int(whole)
        self.delay_fraction: float = 0.0 if abs(fraction) < DELAY_TOLERANCE else float(fraction)
        self.actuator_time_constant: np.ndarray | None = per_input_positive(
            "actuator_time_constant", actuator_time_constant, self.nu, "s")
        self.torque_rate_limit: np.ndarray | None = per_input_positive(
            "torque_rate_limit", torque_rate_limit, self.nu, "N m / s")
        self.initial_input: np.ndarray | None = (
            None if initial_input is None else _frozen(check_vector("initial_input", initial_input, self.nu)))
        self._queue: deque[np.ndarray] = deque(maxlen=self.delay_samples + 2)
        self._set_point: np.ndarray = np.zeros(self.nu)
        self._applied: np.ndarray = np.zeros(self.nu)

    @property
    def ideal(self) -> bool:
        """True when the drive has no effect: no delay, no rate limit, no lag (the command is applied as held)."""
        return self.input_delay == 0.0 and self.actuator_time_constant is None and self.torque_rate_limit is None

    @property
    def holds(self) -> bool:
        """True when every sample is one hold of a past command (a whole-sample delay only)."""
        return self.delay_fraction == 0.0 and self.actuator_time_constant is None and self.torque_rate_limit is None

    @property
    def in_flight(self) -> tuple[np.ndarray, ...]:
        """Commands sent but not yet (fully) applied, oldest first (empty before the first command)."""
        # after sample k the queue holds u_{k-n-1} .. u_k; sample k + 1 applies u_{k+1-n} (a whole delay) or
        # u_{k-n} and then u_{k+1-n} (a fractional one)
        first = 2 if self.delay_fraction == 0.0 else 1
        return tuple(self._queue)[first:]

    def reset(self) -> None:
        """Forget the commands in flight, the set point and the lag state (the next command starts afresh)."""
        self._queue.clear()

    def advance(self, u: ArrayLike) -> tuple[tuple[DriveSegment, ...], AppliedTorque]:
        """Send command ``u`` for the next sample: the sample's pieces and what was applied over it.

        Raises
        ------
        ValueError
            When ``u`` is not a finite real vector of nu entries.
        """
        command = _frozen(check_vector("u", u, self.nu))
        if not self._queue:
            first = command if self.initial_input is None else self.initial_input
            self._queue.extend([first] * (self.delay_samples + 1))
            self._set_point = np.array(first, dtype=float)
            self._applied = np.array(first, dtype=float)
        self._queue.append(command)
        older, newer = self._queue[0], self._queue[1]  # u_{k-n-1}, u_{k-n}
        holds: tuple[tuple[float, np.ndarray], ...]
        if self.delay_fraction > 0.0:
            first_hold = self.delay_fraction * self.dt
            holds = ((first_hold, older), (self.dt - first_hold, newer))
        else:
            holds = ((self.dt, newer),)
        segments = [seg for duration, target in holds for seg in self._hold(duration, target)]
        lag = self.actuator_time_constant
        mean = np.zeros(self.nu)
        for seg in segments:  # weighted by the share of the sample (1.0 for a single hold: its value exactly)
            if lag is not None:
                mean += lag_integral(seg.applied, seg.set_point, seg.slope, seg.duration, lag) / self.dt
            else:
                mean += (seg.set_point + 0.5 * seg.slope * seg.duration) * (seg.duration / self.dt)
        applied = AppliedTorque(command=command, start=segments[0].applied, end=_frozen(self._applied),
                                mean=_frozen(mean))
        return tuple(segments), applied

    def _hold(self, duration: float, target: np.ndarray) -> list[DriveSegment]:
        """The pieces of a hold of ``target`` over ``duration``, advancing the set point and the lag state."""
        zero = np.zeros(self.nu)
        if self.torque_rate_limit is None:
            pieces = [(duration, np.array(target, dtype=float), zero)]
            ends = [np.array(target, dtype=float)]
        else:
            gap = target - self._set_point
            reach = np.abs(gap) / self.torque_rate_limit  # when each input's set point meets the target
            kinks = sorted({float(v) for v in reach if 0.0 < v < duration})
            pieces, ends = [], []
            set_point, t0 = self._set_point, 0.0
            for t1 in [*kinks, duration]:
                slope = np.where(reach > t0, np.sign(gap) * self.torque_rate_limit, 0.0)
                pieces.append((t1 - t0, set_point, slope))
                set_point = np.where(reach <= t1, target, set_point + slope * (t1 - t0))  # arrived: exactly target
                ends.append(set_point)
                t0 = t1
        segments = []
        for (length, r0, slope), r1 in zip(pieces, ends):
            if self.actuator_time_constant is None:
                a0, a1 = r0, r1
            else:
                a0 = self._applied
                a1 = lag_response(a0, r0, slope, length, self.actuator_time_constant)
            segments.append(DriveSegment(length, _frozen(np.array(a0)), _frozen(np.array(r0)), _frozen(slope)))
            self._applied = np.array(a1, dtype=float)
        self._set_point = np.array(ends[-1], dtype=float)
        return segments


def per_input_positive(name: str, value: ArrayLike | None, nu: int, unit: str) -> np.ndarray | None:
    """None, or ``value`` (one number or nu numbers, each positive and finite) as a read-only (nu,) array.

    Raises
    ------
    ValueError
        Naming ``name``, for booleans, strings and other non-numbers, the wrong
        count, NaN, inf, zero and negative values.
    """
    if value is None:
        return None
    what = f"{name} must be None, one positive finite number ({unit}) or {nu} of them (one per input)"
    if isinstance(value, (numbers.Real, np.ndarray)) and not isinstance(value, (bool, np.bool_)):
        entries = np.ravel(value).tolist() if isinstance(value, np.ndarray) else [value]
    elif isinstance(value, (list, tuple)):
        entries = list(value)
    else:
        raise ValueError(f"{what}; got {value!r}")
    if any(isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real) for v in entries):
        raise ValueError(f"{what}; got {value!r}")
    arr = np.array(entries, dtype=float)
    if isinstance(value, np.ndarray) and value.ndim > 1:
        raise ValueError(f"{what}; got an array of shape {value.shape}")
    if isinstance(value, numbers.Real) or (isinstance(value, np.ndarray) and value.ndim == 0):
        arr = np.full(nu, float(arr[0]))  # one number for every input
    if arr.shape != (nu,):
        raise ValueError(f"{what}; got {arr.size} numbers: {value!r}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{what}; got {value!r}")
    return _frozen(arr)


def _frozen(arr: np.ndarray) -> np.ndarray:
    out = np.array(arr, dtype=float)
    out.setflags(write=False)
    return out


__all__ = ["DELAY_TOLERANCE", "AppliedTorque", "Drive", "DriveSegment", "lag_integral", "lag_response",
           "per_input_positive"]
