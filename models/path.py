"""Geometric paths: smooth planar curves parametrised by arc length, robot-agnostic.

A :class:`Path` says where to go, not when (:func:`models.time_optimal` adds
the timing). Its position is a CasADi B-spline of the arc length s (degree
7, so C^6 where the geometry is: enough for any flatness map here, the
differential drive's needs C^3 and the car's C^4), called as a node of
SX graphs, so the tangent angle, the curvature k(s) and its derivatives
k', k'' come by AD (:attr:`Path.curvature`).

Two constructors:

- :func:`path_from_waypoints`: a polyline (a planner's or a warehouse
  route's waypoints) whose corners are rounded. The path runs along the
  straight segments and replaces each corner by a transition of length
  l = BUMP_PEAK |dtheta| R over which the curvature rises from 0 to 1/R and
  falls back to 0 as k = (dtheta / l) w(sigma / l), w(u) = 630 u^4 (1 - u)^4
  (so the heading turns by the corner's angle dtheta, k is C^3 along the
  path and |k| <= 1/R; R is ``smoothing``). The transition is symmetric,
  starts and ends on the segments at the same distance from the waypoint
  (the tangent length), and must fit into the segments.
- :func:`path_from_curve`: a smooth parametric curve c(u) (e.g. a circle),
  re-parametrised by arc length: the arc length is computed along a dense
  grid of u by quadrature, u(s) by Newton steps, and the spline fitted
  against s.

Both compute exact positions at arc lengths s on a dense grid and fit the
spline against s by least squares, so |dp/ds| = 1 up to the fit error
(:attr:`Path.arc_length_error`, which the tests bound). A closed path is a
periodic spline (every derivative continuous across s = L); an open one is
defined on [0, L] and continues along its end tangents outside (so that a
time law that overshoots an end by a rounding error still sees the path's
tangent).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from importlib import resources
from typing import IO, Callable, Sequence

import casadi as ca
import numpy as np
from numpy.polynomial import Polynomial
from numpy.typing import ArrayLike

from .splines import SPLINE_DEGREE, fit_spline, spline_function

#: Degree of the B-spline of the position in s (C^6 between the geometry's own joints).
#: Curvature profile of a rounded corner: w(u) = 630 u^4 (1 - u)^4 on [0, 1] (integral 1, C^3 at the ends).
_BUMP = Polynomial([0, 0, 0, 0, 630]) * Polynomial([1, -1]) ** 4
_BUMP_INTEGRAL = _BUMP.integ()
#: Peak of w: a corner's transition of length l turning by dtheta has peak curvature BUMP_PEAK |dtheta| / l.
BUMP_PEAK = 630 / 256
#: Order of the columns of :meth:`Path.sample`.
PATH_LABELS = ("x", "y", "theta", "k", "dk", "ddk")
#: Built-in waypoint files (models/paths/<name>.csv): whether each is closed and its default smoothing in m.
BUILTIN_PATHS: dict[str, tuple[bool, float]] = {"warehouse_route": (False, 0.15), "race_loop": (True, 0.2)}
#: Default corner smoothing (smallest radius of curvature of a rounded corner) in m.
DEFAULT_SMOOTHING = 0.1

# Gauss-Legendre nodes and weights on [0, 1] for the positions along a transition.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)
_GL_X, _GL_W = 0.5 * (_GL_X + 1), 0.5 * _GL_W
# Largest knot spacing of the spline in m, knot intervals per transition, and samples per knot interval for the fit.
_KNOT_SPACING = 0.02
_TRANSITION_INTERVALS = 32
_SAMPLE_FRACTIONS = np.array([0.0, 0.15, 0.38, 0.62, 0.85])


@dataclass(frozen=True, eq=False)
class Path:
    """A smooth planar path parametrised by its arc length s in [0, length].

    Attributes
    ----------
    name : str
        Label.
    length : float
        Arc length L in m.
    closed : bool
        True for a loop: the path is periodic in s with period L (every
        derivative continuous across s = 0 = L). An open path continues
        along its end tangents for s outside [0, L].
    waypoints : ndarray (n, 2)
        The points it was made from (read-only): the polyline's waypoints
        (for a closed path without the repeated last point), or the curve at
        the spline's knots for :func:`path_from_curve`.
    smoothing : float or None
        Corner smoothing in m (the smallest radius of curvature of a rounded
        corner), None for a path from a curve.
    position : casadi.Function
        ``s -> p(s)`` (2).
    tangent_angle : casadi.Function
        ``s -> theta(s)``, the tangent's angle in (-pi, pi].
    curvature : casadi.Function
        ``s -> [k, dk/ds, d2k/ds2]`` (3), by AD of the position:
        k = (p' x p'') / |p'|^3.
    arc_length_error : float
        Largest | |dp/ds| - 1 | on a grid of ten points per knot interval
        (the spline's departure from an arc-length parametrisation).
    """

    name: str
    length: float
    closed: bool
    waypoints: np.ndarray
    smoothing: float | None
    position: ca.Function
    tangent_angle: ca.Function
    curvature: ca.Function
    arc_length_error: float

    @classmethod
    def from_csv(cls, file: str | os.PathLike[str] | IO[str], closed: bool = False,
                 smoothing: float = DEFAULT_SMOOTHING, name: str | None = None) -> Path:
        """Path through the waypoints of a CSV file with a header line ``x,y`` and one point a line.

        Parameters
        ----------
        file : path-like or text file
        closed, smoothing
            As for :func:`path_from_waypoints`.
        name : str, optional
            Label (default: the file's stem).

        Raises
        ------
        ValueError
            On a missing or different header, a line without two numbers, or bad waypoints.
        """
        if hasattr(file, "read"):
            text = file.read()
            label = name or getattr(file, "name", "csv")
        else:
            with open(file, encoding="utf-8") as handle:
                text = handle.read()
            label = name or os.path.splitext(os.path.basename(os.fspath(file)))[0]
        return path_from_waypoints(read_waypoints(text, source=str(label)), closed=closed, smoothing=smoothing,
                                   name=str(label))

    def derivatives(self, order: int) -> ca.Function:
        """``s -> [p, p', ..., p^(order)]`` (2 x (order + 1)), derivatives in s by AD."""
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
            raise ValueError(f"order must be a non-negative integer; got {order!r}")
        s = ca.SX.sym("s")
        columns = [self.position(s)]
        for _ in range(int(order)):
            columns.append(ca.jacobian(columns[-1], s))
        return ca.Function(f"{self.name}_derivatives_{order}", [s], [ca.horzcat(*columns)], ["s"], ["D"])

    def sample(self, s: ArrayLike) -> np.ndarray:
        """[x, y, theta, k, dk/ds, d2k/ds2] at arc lengths ``s`` (shape (len, 6); see :data:`PATH_LABELS`)."""
        arr = np.atleast_1d(np.asarray(s, dtype=float))
        if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
            raise ValueError(f"s must be a non-empty 1-D array of finite arc lengths; got {s!r}")
        sym = ca.SX.sym("s")
        both = ca.Function("both", [sym], [ca.vertcat(self.position(sym), self.tangent_angle(sym),
                                                      self.curvature(sym))])
        return np.asarray(both.map(arr.size)(arr.reshape(1, -1))).T


def read_waypoints(text: str, source: str = "text") -> np.ndarray:
    """Waypoints (n, 2) from CSV text with a header line ``x,y`` (blank lines and ``#`` comments skipped)."""
    rows: list[tuple[float, float]] = []
    header_seen = False
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        cells = [c.strip() for c in line.split(",")]
        if not header_seen:
            if [c.lower() for c in cells] != ["x", "y"]:
                raise ValueError(f"{source}, line {number}: expected the header 'x,y'; got {raw.strip()!r}")
            header_seen = True
            continue
        if len(cells) != 2:
            raise ValueError(f"{source}, line {number}: expected two numbers x,y; got {raw.strip()!r}")
        try:
            rows.append((float(cells[0]), float(cells[1])))
        except ValueError:
            raise ValueError(f"{source}, line {number}: expected two numbers x,y; got {raw.strip()!r}") from None
    if not header_seen:
        raise ValueError(f"{source}: empty, expected a header line 'x,y' and one waypoint a line")
    return np.array(rows, dtype=float).reshape(-1, 2)


def builtin_path(name: str, smoothing: float | None = None) -> Path:
    """One of the paths shipped in ``models/paths`` (see :data:`BUILTIN_PATHS`).

    Parameters
    ----------
    name : str
        ``"warehouse_route"`` (open: straight aisles joined by 90-degree
        corners) or ``"race_loop"`` (closed).
    smoothing : float, optional
        Corner smoothing in m (default: the path's own, in :data:`BUILTIN_PATHS`).
    """
    if name not in BUILTIN_PATHS:
        raise ValueError(f"name={name!r}: expected one of {sorted(BUILTIN_PATHS)}")
    closed, default = BUILTIN_PATHS[name]
    text = resources.files("models").joinpath(f"paths/{name}.csv").read_text(encoding="utf-8")
    return path_from_waypoints(read_waypoints(text, source=f"{name}.csv"), closed=closed,
                               smoothing=default if smoothing is None else smoothing, name=name)


# ---------------------------------------------------------------------------------------------------------------
# Waypoints -> straight segments and rounded corners


@dataclass(frozen=True)
class _Piece:
    """A straight segment (dtheta = 0) or a corner's transition, starting at arc length ``start``."""

    start: float
    length: float
    point: np.ndarray
    theta: float
    dtheta: float


def _transition_end(dtheta: float, length: float) -> np.ndarray:
    """End of a transition from the origin heading along x, of ``length`` turning by ``dtheta``."""
    theta = dtheta * _BUMP_INTEGRAL(_GL_X)
    return length * np.array([np.dot(_GL_W, np.cos(theta)), np.dot(_GL_W, np.sin(theta))])


def _tangent_length(dtheta: float, radius: float) -> tuple[float, float]:
    """(transition length, tangent length) of a corner turning by ``dtheta`` with smoothing ``radius``."""
    length = BUMP_PEAK * abs(dtheta) * radius
    end = _transition_end(dtheta, length)
    return length, float(end[1] / math.sin(dtheta))


def _check_points(points: ArrayLike, closed: bool, tol: float) -> np.ndarray:
    """The waypoints as an (n, 2) float array (a closed path's repeated last point dropped), or a ValueError."""
    try:
        pts = np.array(points, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"points must be an (n, 2) array of numbers; got {points!r}") from None
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be an (n, 2) array of (x, y) waypoints; got shape {pts.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))
    if bad.size:
        raise ValueError(f"points[{bad[0]}] = {_fmt(pts[bad[0]])} is not finite: every waypoint must be two "
                         "finite numbers")
    need = 4 if closed else 2
    if len(pts) < need:
        what = ("a closed path needs at least 3 distinct waypoints and the first repeated at the end"
                if closed else "an open path needs at least 2 waypoints")
        raise ValueError(f"points has {len(pts)} waypoint(s): {what}")
    gaps = np.hypot(*np.diff(pts, axis=0).T)
    same = np.flatnonzero(gaps <= tol)
    if same.size:
        i = int(same[0]) + 1
        raise ValueError(f"points[{i}] = {_fmt(pts[i])} repeats points[{i - 1}] (within tol={tol:g} m): "
                         "consecutive waypoints must differ")
    if closed:
        gap = float(np.hypot(*(pts[-1] - pts[0])))
        if gap > tol:
            raise ValueError(f"closed=True needs the last waypoint to repeat the first within tol={tol:g} m; "
                             f"points[{len(pts) - 1}] = {_fmt(pts[-1])} is {gap:.6g} m from points[0] = "
                             f"{_fmt(pts[0])}")
        pts = pts[:-1]
    return pts


def _pieces(pts: np.ndarray, closed: bool, radius: float, tol: float) -> list[_Piece]:
    """Straight segments and corner transitions of the rounded polyline, in order along the path."""
    m = len(pts)
    edges = (np.roll(pts, -1, axis=0) - pts) if closed else np.diff(pts, axis=0)
    lengths = np.hypot(*edges.T)
    headings = np.arctan2(edges[:, 1], edges[:, 0])
    corners = range(m) if closed else range(1, m - 1)
    turn = np.zeros(m)
    transition = np.zeros(m)
    tangent = np.zeros(m)
    for j in corners:
        incoming = headings[j - 1]  # edge j - 1 ends at vertex j (edge -1 is the closing edge)
        dtheta = float(np.angle(np.exp(1j * (headings[j % len(headings)] - incoming))))
        if abs(dtheta) > math.pi - 1e-6:
            raise ValueError(f"points[{j}] = {_fmt(pts[j])}: the path reverses direction there (a cusp, which no "
                             "rounding makes drivable)")
        if abs(dtheta) < 1e-12:
            continue
        turn[j] = dtheta
        transition[j], tangent[j] = _tangent_length(dtheta, radius)
    n_edges = len(lengths)
    straight = np.zeros(n_edges)
    for j in range(n_edges):
        k = (j + 1) % m
        need = tangent[j] + tangent[k]
        if need > lengths[j] + tol:
            if tangent[j] > 0 and tangent[k] > 0:
                what = (f"the rounded corners at points[{j}] = {_fmt(pts[j])} and points[{k}] = {_fmt(pts[k])} "
                        f"need {need:.4g} m of the {lengths[j]:.4g} m between them")
            else:
                c, other = (j, k) if tangent[j] > 0 else (k, j)
                what = (f"the rounded corner at points[{c}] = {_fmt(pts[c])} needs {need:.4g} m of the "
                        f"{lengths[j]:.4g} m to points[{other}] = {_fmt(pts[other])}")
            raise ValueError(f"{what} (smoothing={radius:g} m): use a smaller smoothing or waypoints further apart")
        straight[j] = max(lengths[j] - need, 0.0)
    pieces: list[_Piece] = []
    s = 0.0
    theta = float(headings[0])

    def add(length: float, point: np.ndarray, dtheta: float) -> None:
        nonlocal s
        pieces.append(_Piece(start=s, length=length, point=np.asarray(point, dtype=float), theta=theta,
                             dtheta=dtheta))
        s += length

    for j in range(n_edges):
        direction = edges[j] / lengths[j]
        start = pts[j] + tangent[j] * direction
        if straight[j] > 0:
            add(straight[j], start, 0.0)
        k = (j + 1) % m
        if turn[k] != 0.0 and (closed or k < m - 1):
            add(transition[k], pts[k] - tangent[k] * direction, float(turn[k]))
            theta += float(turn[k])
    return pieces


def _sample_pieces(pieces: list[_Piece], s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact positions (K, 2) and tangent angles (K,) at arc lengths ``s`` along the pieces."""
    starts = np.array([p.start for p in pieces])
    idx = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(pieces) - 1)
    pos = np.empty((s.size, 2))
    theta = np.empty(s.size)
    for i in np.unique(idx):
        piece = pieces[i]
        sel = idx == i
        sigma = np.clip(s[sel] - piece.start, 0.0, piece.length)
        if piece.dtheta == 0.0:
            c, d = math.cos(piece.theta), math.sin(piece.theta)
            pos[sel] = piece.point + sigma[:, None] * np.array([c, d])
            theta[sel] = piece.theta
            continue
        u = sigma[:, None] * _GL_X / piece.length  # quadrature nodes on [0, sigma], as fractions of the transition
        angles = piece.theta + piece.dtheta * _BUMP_INTEGRAL(u)
        pos[sel, 0] = piece.point[0] + sigma * (np.cos(angles) @ _GL_W)
        pos[sel, 1] = piece.point[1] + sigma * (np.sin(angles) @ _GL_W)
        theta[sel] = piece.theta + piece.dtheta * _BUMP_INTEGRAL(sigma / piece.length)
    return pos, theta


def path_from_waypoints(points: ArrayLike, closed: bool = False, smoothing: float = DEFAULT_SMOOTHING,
                        name: str = "waypoints", tol: float = 1e-6) -> Path:
    """Path along a polyline with rounded corners (see the module docstring).

    Parameters
    ----------
    points : array_like (n, 2)
        Waypoints in m. An open path starts at the first and ends at the
        last. A closed path (``closed=True``) repeats the first waypoint at
        the end (within ``tol``); every waypoint is then a corner, and s = 0
        is where the path leaves the first corner along the first segment.
    closed : bool
    smoothing : float
        Corner radius R in m: every rounded corner's curvature peaks at
        exactly 1/R (|k| <= 1/R along the path); its transition is
        BUMP_PEAK |dtheta| R long (3.87 R for a 90-degree corner), starts
        and ends 2.20 R from the waypoint for 90 degrees (the tangent
        length), and must fit in the adjacent segments.
    name : str
    tol : float
        Distance in m under which two waypoints count as the same point.

    Raises
    ------
    ValueError
        Naming the waypoint: fewer than 2 points (4 rows for a closed path),
        a point that is NaN or inf, a point that repeats the previous one, a
        closed path whose last point is not its first, a reversal of
        direction (a cusp), or corners too close together for ``smoothing``.
    """
    radius = _positive("smoothing", smoothing)
    tol = _positive("tol", tol)
    if not isinstance(closed, (bool, np.bool_)):
        raise ValueError(f"closed must be True or False; got {closed!r}")
    pts = _check_points(points, bool(closed), tol)
    pieces = _pieces(pts, bool(closed), radius, tol)
    breaks = _breakpoints(pieces, bool(closed))

    def exact(s: np.ndarray) -> np.ndarray:
        return _sample_pieces(pieces, s)[0]

    return _fitted_path(name, breaks, exact, bool(closed), pts, radius)


def path_from_curve(curve: Callable[[ca.SX], ca.SX], start: float, stop: float, closed: bool = False,
                    name: str = "curve", spacing: float | None = None, tol: float = 1e-9) -> Path:
    """Path along a smooth parametric curve c(u), u in [start, stop], re-parametrised by arc length.

    Parameters
    ----------
    curve : callable
        ``curve(u)`` returns (x, y) for a CasADi symbol u, built from CasADi
        operations (its derivative is taken by AD). It must be regular
        (c'(u) != 0) and smooth.
    start, stop : float
        The parameter interval (start < stop).
    closed : bool
        The curve is a loop: c(stop) = c(start) with the same tangent (checked within ``tol``).
    name : str
    spacing : float, optional
        Knot spacing of the spline in m (default: min(0.02 m, L / 100)).
    tol : float
        Relative tolerance of the closure checks.

    Raises
    ------
    ValueError
        On a bad interval, a curve that is not two components, a curve
        whose speed vanishes (naming u), or a closed curve that does not close.
    """
    for label, value in (("start", start), ("stop", stop)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                or not math.isfinite(value):
            raise ValueError(f"{label} must be a finite number; got {value!r}")
    if not start < stop:
        raise ValueError(f"start must be below stop; got start={start!r}, stop={stop!r}")
    u = ca.SX.sym("u")
    c = curve(u)
    if isinstance(c, (list, tuple)):
        c = ca.vertcat(*c)
    c = ca.SX(c)
    if c.numel() != 2:
        raise ValueError(f"curve(u) must return 2 components (x, y); got shape {c.shape}")
    c = ca.reshape(c, 2, 1)
    both = ca.Function("curve", [u], [c, ca.jacobian(c, u)])
    n_grid = 4000
    grid = np.linspace(float(start), float(stop), n_grid + 1)
    nodes = (grid[:-1, None] + np.diff(grid)[:, None] * _GL_X[None, :]).ravel()

    def speed(us: np.ndarray) -> np.ndarray:
        return np.hypot(*np.asarray(both.map(us.size)(us.reshape(1, -1))[1]))

    node_speed = speed(nodes).reshape(n_grid, -1)
    grid_speed = speed(grid)
    scale = max(float(grid_speed.max()), 1e-300)
    if not np.all(np.isfinite(grid_speed)) or grid_speed.min() <= 1e-9 * scale or node_speed.min() <= 1e-9 * scale:
        where = grid[int(np.argmin(np.where(np.isfinite(grid_speed), grid_speed, -1.0)))]
        raise ValueError(f"the curve's speed |c'(u)| vanishes (or is not finite) near u = {where:.6g}: a path needs "
                         "a regular curve")
    cumulative = np.concatenate([[0.0], np.cumsum(np.diff(grid) * (node_speed @ _GL_W))])
    length = float(cumulative[-1])
    pos_start, pos_stop = (np.asarray(both(v)[0]).ravel() for v in (start, stop))
    if closed:
        gap = float(np.hypot(*(pos_stop - pos_start)))
        if gap > tol * max(length, 1.0):
            raise ValueError(f"closed=True but c(stop) = {_fmt(pos_stop)} is {gap:.3g} m from c(start) = "
                             f"{_fmt(pos_start)}")
        d0, d1 = (np.asarray(both(v)[1]).ravel() for v in (start, stop))
        bend = abs(float(np.angle(complex(*d1) / complex(*d0))))
        if bend > 1e-6:
            raise ValueError(f"closed=True but the tangent turns by {bend:.3g} rad from c(stop) to c(start) "
                             "(a corner where the loop closes)")
    h = min(_KNOT_SPACING, length / 100) if spacing is None else _positive("spacing", spacing)
    breaks = np.linspace(0.0, length, max(int(math.ceil(length / h)), 8) + 1)

    def exact(s: np.ndarray) -> np.ndarray:
        j = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, n_grid - 1)
        uu = grid[j] + (s - cumulative[j]) / np.maximum(grid_speed[j], 1e-300)
        for _ in range(6):  # Newton on S(u) = s, S by quadrature from the grid point below
            width = uu - grid[j]
            arc = cumulative[j] + width * (speed((grid[j, None] + width[:, None] * _GL_X).ravel())
                                           .reshape(s.size, -1) @ _GL_W)
            uu = uu - (arc - s) / speed(uu)
        return np.asarray(both.map(s.size)(uu.reshape(1, -1))[0]).T

    waypoints = exact(breaks[:-1] if closed else breaks)
    return _fitted_path(name, breaks, exact, bool(closed), waypoints, None)


# ---------------------------------------------------------------------------------------------------------------
# Spline fitting against arc length


def _breakpoints(pieces: Sequence[_Piece], closed: bool) -> np.ndarray:
    """Knots on [0, L] (with multiplicity) for the pieces: each piece split evenly, joints doubled.

    A straight piece gets intervals of at most _KNOT_SPACING, a transition _TRANSITION_INTERVALS
    of them at least. The geometry is C^5 at the joints (its curvature C^3), so a double knot there
    (the degree-7 spline is then C^5 there too) leaves only the smooth parts to approximate. A
    closed path's joint at s = 0 = L is doubled as a knot at 0 (the periodic knots repeat it at L).
    """
    out = [np.zeros(2 if closed else 1)]
    for i, piece in enumerate(pieces):
        n = max(int(math.ceil(piece.length / _KNOT_SPACING - 1e-9)), 1)
        if piece.dtheta != 0.0:
            n = max(n, _TRANSITION_INTERVALS)
        out.append(piece.start + piece.length * np.linspace(0, 1, n + 1)[1:])
        if i < len(pieces) - 1:
            out.append(out[-1][-1:])  # the joint to the next piece, doubled
    breaks = np.concatenate(out)
    breaks[-1] = pieces[-1].start + pieces[-1].length
    return breaks


def _fitted_path(name: str, breaks: np.ndarray, exact: Callable[[np.ndarray], np.ndarray], closed: bool,
                 waypoints: np.ndarray, smoothing: float | None) -> Path:
    """Fit the periodic or clamped spline to exact positions at arc lengths and wrap it as a Path."""
    widths = np.diff(breaks)
    x = (breaks[:-1, None] + widths[:, None] * _SAMPLE_FRACTIONS).ravel()
    if not closed:
        x = np.append(x, breaks[-1])
    values = exact(x)
    fixed = None
    if not closed:
        ends = exact(np.array([breaks[0], breaks[-1]]))
        n = len(breaks) + SPLINE_DEGREE - 1
        fixed = {0: ends[0], n - 1: ends[1]}
    coefficients = fit_spline(breaks, x, values, closed, fixed)
    position = spline_function(f"{name}_position", breaks, coefficients, closed)
    s = ca.SX.sym("s")
    p = position(s)
    if not closed:  # beyond its ends an open path continues along its end tangents
        lo, hi = float(breaks[0]), float(breaks[-1])
        tangent = ca.Function("tangent", [s], [ca.jacobian(p, s)])
        t0, t1 = ca.DM(tangent(lo)), ca.DM(tangent(hi))
        p = p + ca.if_else(s < lo, (s - lo) * t0, ca.if_else(s > hi, (s - hi) * t1, ca.DM.zeros(2)))
    dp = ca.jacobian(p, s)
    ddp = ca.jacobian(dp, s)
    speed = ca.norm_2(dp)
    k = (dp[0] * ddp[1] - dp[1] * ddp[0]) / speed**3
    dk = ca.jacobian(k, s)
    ddk = ca.jacobian(dk, s)
    check = (breaks[:-1, None] + widths[:, None] * np.linspace(0, 1, 10, endpoint=False)).ravel()
    speeds = np.asarray(ca.Function("speed", [s], [speed]).map(check.size)(check.reshape(1, -1))).ravel()
    pts = np.array(waypoints, dtype=float)
    pts.setflags(write=False)
    return Path(
        name=name,
        length=float(breaks[-1]),
        closed=closed,
        waypoints=pts,
        smoothing=smoothing,
        position=ca.Function("position", [s], [p], ["s"], ["p"]),
        tangent_angle=ca.Function("tangent_angle", [s], [ca.atan2(dp[1], dp[0])], ["s"], ["theta"]),
        curvature=ca.Function("curvature", [s], [ca.vertcat(k, dk, ddk)], ["s"], ["k"]),
        arc_length_error=float(np.abs(speeds - 1.0).max()),
    )


def _fmt(point: np.ndarray) -> str:
    return f"({float(point[0]):.6g}, {float(point[1]):.6g})"


def _positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number; got {value!r}")
    return float(value)


__all__ = ["BUILTIN_PATHS", "BUMP_PEAK", "DEFAULT_SMOOTHING", "PATH_LABELS", "Path", "builtin_path",
           "path_from_curve", "path_from_waypoints", "read_waypoints"]
