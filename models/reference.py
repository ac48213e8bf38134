"""References: smooth planar paths p(t) of a robot's output point, robot-agnostic.

A :class:`Reference` is a path in t given as a CasADi expression; its time
derivatives to any order come by AD (:meth:`Reference.derivatives`), never by
hand. What a robot makes of them (its state, pseudo-accelerations and torques)
is the robot's flatness map (``models.Robot.flat_output``).

The reference also gives the path's tangent kinematics, which are geometry of
the path, not of a robot (seed Listing 2.3, lines 10-14, where they are the
differential drive's flat quantities), with D1, D2, D3 the first three
derivatives of p:

    heading = atan2(D1_y, D1_x),   speed = |D1|,   turn rate = (D1 x D2) / speed^2,
    d speed/dt = (D1 . D2) / speed,
    d turn rate/dt = (D1 x D3) / speed^2 - 2 turn rate (d speed/dt) / speed.

:meth:`Reference.sample` returns them with the heading made continuous along t.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .validation import check_vector

#: Order of the entries of :attr:`Reference.flat` (the path's tangent kinematics).
FLAT_LABELS = ("x", "y", "phi", "v", "omega", "dv", "domega")


@dataclass(frozen=True)
class Reference:
    """A smooth planar path of a robot's output point as a function of time.

    Attributes
    ----------
    name : str
        Label.
    position : casadi.Function
        ``t -> p(t)`` (2).
    flat : casadi.Function
        ``t -> [x, y, heading, speed, turn rate, d speed/dt, d turn rate/dt]``
        (7): the path's tangent kinematics, heading in (-pi, pi] (see
        :data:`FLAT_LABELS`).
    period : float or None
        Period in s when the path is periodic (informational).
    """

    name: str
    position: ca.Function
    flat: ca.Function
    period: float | None = None

    def time_scaled(self, factor: float) -> Reference:
        """The same path traversed ``factor`` times faster: p_new(t) = p(factor t)."""
        factor = _positive("factor", factor)
        return reference_from_expression(
            lambda s: self.position(factor * s),
            name=f"{self.name}_x{factor:g}",
            period=None if self.period is None else self.period / factor,
        )

    def derivatives(self, order: int) -> ca.Function:
        """``t -> D = [p, p', ..., p^(order)]`` (2 x (order + 1)), by AD to any order."""
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
            raise ValueError(f"order must be a non-negative integer; got {order!r}")
        t = ca.SX.sym("t")
        columns = [self.position(t)]
        for _ in range(int(order)):
            columns.append(ca.jacobian(columns[-1], t))
        return ca.Function(f"{self.name}_derivatives_{order}", [t], [ca.horzcat(*columns)], ["t"], ["D"])

    def sample(self, times: ArrayLike) -> np.ndarray:
        """Flat quantities at ``times`` (shape (len, 7)) with the heading unwrapped.

        The heading is made continuous along time from t = 0 (where it lies in
        (-pi, pi]), whatever the order or spacing of ``times``: it is the wrapped
        heading plus the turns made since t = 0. The work does not grow with t:
        the turns are counted on a grid over one period (a periodic path whose
        period is at most :data:`HEADING_SPAN`) or between the requested
        instants (and t = 0) only, never over all of [0, t]. Two consecutive
        instants more than :data:`HEADING_SPAN` s apart (of a path without such a
        period) are not joined by a grid, whose size would grow with the gap:
        across such a gap the heading takes the branch nearest (within pi) to
        the heading before it, i.e. the turns made inside the gap are not
        counted (the heading is right modulo 2 pi, and continuous across the
        requested times on either side of the gap). Where the path's speed is
        exactly zero (a cusp or a stop) the tangent is undefined: the heading
        there is atan2(0, 0) = 0 plus the turns made so far, the turn rate and
        its rate are NaN (:func:`models.sample_reference` refuses such
        instants), and the heading on either side is unaffected.
        """
        times = check_times("times", times)
        flat = _eval_rows(self.flat, times)
        flat[:, 2] = self._continuous_heading(times, flat[:, 2])
        return flat

    def _continuous_heading(self, times: np.ndarray, wrapped: np.ndarray) -> np.ndarray:
        """Heading continuous from t = 0: unwrapped along grids fine enough that no step exceeds 0.5 rad.

        For a periodic path (period <= HEADING_SPAN) the grid covers one period only and the heading
        gains its winding (2 pi times the number of turns per period) every period. Otherwise the
        grids join the sorted requested instants and t = 0 in blocks of at most HEADING_SPAN s; two
        instants farther apart are joined by the nearest branch (see :meth:`sample`). Either way the
        cost does not grow with t.
        """
        if self.period is not None and self.period <= HEADING_SPAN:
            grid, unwrapped = self._unwrapped_grid(0.0, float(self.period))
            turns = np.round((unwrapped[-1] - unwrapped[0]) / (2 * np.pi))
            k = np.floor(times / self.period)
            guess = np.interp(times - k * self.period, grid, unwrapped) + 2 * np.pi * turns * k
            return _nearest_branch(wrapped, guess)
        anchors, where = np.unique(np.append(times, 0.0), return_inverse=True)
        zero = int(where[-1])
        at_anchors = np.empty(anchors.size)
        at_anchors[where[:-1]] = wrapped
        if not np.any(times == 0.0):
            at_anchors[zero] = _eval_rows(self.flat, np.zeros(1))[0, 2]
        # Change of heading from each anchor to the next: the nearest branch (across a gap longer than
        # HEADING_SPAN), or the turns counted on the grid of a block of anchors spanning HEADING_SPAN.
        change = np.angle(np.exp(1j * np.diff(at_anchors)))
        for first, last in _blocks(anchors, HEADING_SPAN):
            grid, unwrapped = self._unwrapped_grid(float(anchors[first]), float(anchors[last]))
            inside = slice(first, last + 1)
            change[first:last] = np.diff(_nearest_branch(at_anchors[inside], np.interp(anchors[inside], grid,
                                                                                      unwrapped)))
        heading = np.concatenate([[0.0], np.cumsum(change)])
        heading += at_anchors[zero] - heading[zero]  # in (-pi, pi] at t = 0
        return _nearest_branch(at_anchors, heading)[where[:-1]]

    def _unwrapped_grid(self, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
        """Grid on [lo, hi] and the heading unwrapped along it (equal to the wrapped one at lo).

        The grid has steps of _HEADING_STEP s; an interval across which the heading moves by
        _HEADING_JUMP rad or more is split in four, again and again, down to _HEADING_FINEST s. Only
        those intervals are split: a jump that no refinement removes (the tangent flipping at a cusp,
        where the speed is zero) costs a few dozen evaluations, not a grid of step _HEADING_FINEST
        over all of [lo, hi].
        """
        grid = np.append(np.arange(lo, hi, _HEADING_STEP), hi)
        heading = _eval_rows(self.flat, grid)[:, 2]
        while True:
            jumps = np.angle(np.exp(1j * np.diff(heading)))
            widths = np.diff(grid)
            split = np.flatnonzero((np.abs(jumps) >= _HEADING_JUMP) & (widths >= _HEADING_FINEST))
            if split.size == 0:
                break
            inner = (grid[split, None] + widths[split, None] * np.array([0.25, 0.5, 0.75])).ravel()
            at = np.repeat(split + 1, 3)
            grid = np.insert(grid, at, inner)
            heading = np.insert(heading, at, _eval_rows(self.flat, inner)[:, 2])
        return grid, np.concatenate([[0.0], np.cumsum(jumps)]) + heading[0]


#: Heading unwrapping (:meth:`Reference.sample`): step of the grid in s, the largest heading change
#: accepted across one of its intervals in rad, and the narrowest interval it splits in s.
_HEADING_STEP = 0.01
_HEADING_JUMP = 0.5
_HEADING_FINEST = 1e-5
#: Longest stretch of time in s that one unwrapping grid covers (100 000 steps of 0.01 s): the turns
#: of a path are counted between requested instants at most this far apart (:meth:`Reference.sample`).
HEADING_SPAN = 1000.0


def _nearest_branch(wrapped: np.ndarray, guess: np.ndarray) -> np.ndarray:
    """``wrapped`` plus the multiple of 2 pi that brings it nearest to ``guess``."""
    return wrapped + 2 * np.pi * np.round((guess - wrapped) / (2 * np.pi))


def _blocks(anchors: np.ndarray, span: float) -> list[tuple[int, int]]:
    """Index ranges [first, last] of sorted ``anchors`` covering at most ``span`` each, sharing their ends.

    Consecutive blocks share an anchor when the gap after a block is at most ``span``; a longer gap
    is in no block. The blocks overlap only at their ends, so their grids cover at most
    min(last - first anchor, (number of anchors - 1) x span) s together, however far from 0 they lie.
    """
    blocks, first = [], 0
    while first < anchors.size - 1:
        last = int(np.searchsorted(anchors, anchors[first] + span, side="right")) - 1
        if last > first:
            blocks.append((first, last))
            first = last
        else:
            first += 1
    return blocks


def reference_from_expression(
    position: Callable[[ca.SX], ca.SX], name: str = "custom", period: float | None = None
) -> Reference:
    """Reference from a smooth CasADi expression of time.

    Parameters
    ----------
    position : callable
        ``position(t)`` returns the 2-vector (x(t), y(t)) for a CasADi symbol t,
        built from CasADi operations (sin, cos, polynomials, ...). Its
        derivatives are taken by AD.
    name : str
        Label.
    period : float, optional
        Period in s, if periodic (checked: p(t + period) = p(t)); headings are
        then unwrapped over one period.

    Returns
    -------
    Reference
    """
    t = ca.SX.sym("t")
    p = position(t)
    if isinstance(p, (list, tuple)):
        p = ca.vertcat(*p)
    p = ca.SX(p)
    if p.shape not in ((2, 1), (1, 2)):
        raise ValueError(f"position(t) must return 2 components (x, y); got shape {p.shape}")
    p = ca.reshape(p, 2, 1)
    dp = ca.jacobian(p, t)
    ddp = ca.jacobian(dp, t)
    dddp = ca.jacobian(ddp, t)
    flat = ca.vertcat(p, tangent_kinematics(dp, ddp, dddp))
    position_f = ca.Function("position", [t], [p], ["t"], ["p"])
    if period is not None:
        period = _positive("period", period)
        probe = np.linspace(0.0, period, 7)
        gap = max(float(np.abs(np.asarray(position_f(s + period)) - np.asarray(position_f(s))).max()) for s in probe)
        if gap > 1e-9 * (1.0 + float(np.abs(np.asarray(position_f(0.0))).max())):
            raise ValueError(f"period={period!r} s is not a period of the path: p(t + period) - p(t) reaches {gap:.3g}")
    return Reference(
        name=name,
        position=position_f,
        flat=ca.Function("flat", [t], [flat], ["t"], ["flat"]),
        period=period,
    )


def tangent_kinematics(dp: ca.SX, ddp: ca.SX, dddp: ca.SX) -> ca.SX:
    """[heading, speed, turn rate and the rates of the last two] of a path from p', p'', p'''."""
    dx, dy = dp[0], dp[1]
    ddx, ddy = ddp[0], ddp[1]
    dddx, dddy = dddp[0], dddp[1]
    speed_sq = dx**2 + dy**2
    v = ca.sqrt(speed_sq)
    omega = (dx * ddy - dy * ddx) / speed_sq
    dv = (dx * ddx + dy * ddy) / v
    domega = (dx * dddy - dy * dddx) / speed_sq - 2 * omega * dv / v
    return ca.vertcat(ca.atan2(dy, dx), v, omega, dv, domega)


def figure_eight(
    center: Sequence[float] = (1.1, 0.9), amplitude: float = 0.7, period: float = 30.0
) -> Reference:
    """The seed's figure-eight (Example 2.11), a scaled lemniscate of Gerono.

    x_r = cx + a sin(2 pi t / T),  y_r = cy + a sin(4 pi t / T).
    """
    cx, cy = _point("center", center)
    a, T = _positive("amplitude", amplitude), _positive("period", period)
    w = 2 * math.pi / T
    return reference_from_expression(
        lambda t: ca.vertcat(cx + a * ca.sin(w * t), cy + a * ca.sin(2 * w * t)),
        name="figure_eight",
        period=T,
    )


def lemniscate_bernoulli(
    center: Sequence[float] = (1.1, 0.9), half_width: float = 0.7, period: float = 30.0
) -> Reference:
    """Lemniscate of Bernoulli, x = cx + a cos s / (1 + sin^2 s), y = cy + a sin s cos s / (1 + sin^2 s).

    With s = 2 pi t / T + pi/2 the robot starts at the crossing point heading
    diagonally; the speed never vanishes.
    """
    cx, cy = _point("center", center)
    a, T = _positive("half_width", half_width), _positive("period", period)
    w = 2 * math.pi / T

    def position(t: ca.SX) -> ca.SX:
        s = w * t + math.pi / 2
        den = 1 + ca.sin(s) ** 2
        return ca.vertcat(cx + a * ca.cos(s) / den, cy + a * ca.sin(s) * ca.cos(s) / den)

    return reference_from_expression(position, name="lemniscate_bernoulli", period=T)


def circle(center: Sequence[float] = (1.1, 0.9), radius: float = 0.5, period: float = 30.0) -> Reference:
    """Circle traversed counter-clockwise, starting at angle 0."""
    cx, cy = _point("center", center)
    R, T = _positive("radius", radius), _positive("period", period)
    w = 2 * math.pi / T
    return reference_from_expression(
        lambda t: ca.vertcat(cx + R * ca.cos(w * t), cy + R * ca.sin(w * t)), name="circle", period=T
    )


def straight_line(
    start: Sequence[float] = (0.0, 0.0), heading: float = 0.0, speed: float = 0.1
) -> Reference:
    """Straight line from ``start`` at constant ``speed`` (m/s) along ``heading`` (rad)."""
    x0, y0 = _point("start", start)
    heading = _finite("heading", heading)
    vs = _positive("speed", speed)
    c, s = math.cos(heading), math.sin(heading)
    return reference_from_expression(
        lambda t: ca.vertcat(x0 + vs * c * t, y0 + vs * s * t), name="straight_line"
    )


REFERENCES: dict[str, Callable[..., Reference]] = {
    "figure_eight": figure_eight,
    "lemniscate_bernoulli": lemniscate_bernoulli,
    "circle": circle,
    "straight_line": straight_line,
}


def _eval_rows(f: ca.Function, times: np.ndarray) -> np.ndarray:
    return np.asarray(f.map(times.size)(times.reshape(1, -1))).T


def check_times(name: str, times: ArrayLike) -> np.ndarray:
    """``times`` as a non-empty 1-D float array of finite times, or a ValueError naming ``name``."""
    arr = np.atleast_1d(np.asarray(times, dtype=float))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a scalar or a non-empty 1-D array of times; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite; got NaN or inf")
    return arr


def _is_number(value: object) -> bool:
    """True for a real number (int, float, numpy integer and floating scalars), False for booleans and the rest."""
    return isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)


def _finite(name: str, value: float) -> float:
    if not _is_number(value) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number; got {value!r}")
    return float(value)


def _positive(name: str, value: float) -> float:
    if not _is_number(value) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number; got {value!r}")
    return float(value)


def _point(name: str, value: Sequence[float]) -> tuple[float, float]:
    try:
        arr = check_vector(name, value, 2)  # real numbers only: no booleans, no numeric strings
    except ValueError as err:
        raise ValueError(f"{name} must be two finite numbers (x, y); got {value!r}") from err
    return float(arr[0]), float(arr[1])
