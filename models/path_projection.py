"""Projection of points on a :class:`models.Path`: the closest point, its arc length and the distance.

:func:`project_on_path` finds, for each point q, the arc length s* that
minimises |p(s) - q| over the path: the nearest sample of a dense grid
(spacing :data:`PROJECTION_GRID_STEP`, so that the global minimum is
bracketed), then Newton steps on g(s) = p'(s) . (p(s) - q) = 0 with
g' = |p'|^2 + p'' . (p - q), the derivatives by AD of the path's spline.
An open path's s* is clamped to [0, L] (a point beyond an end is at the
distance of that end); a closed path's is taken modulo L. The contouring
error of a closed-loop run is this distance (:mod:`experiments.metrics`);
the path-following MPC starts its progress at s* (:mod:`mpc.path_following`).
"""

from __future__ import annotations

from typing import NamedTuple

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .path import Path

#: Spacing in m of the grid that brackets the closest point.
PROJECTION_GRID_STEP = 0.005
#: Newton steps after the grid search.
NEWTON_STEPS = 4


class Projection(NamedTuple):
    """Closest points on a path.

    Attributes
    ----------
    s : ndarray (n,)
        Arc length of the closest point, in [0, L].
    distance : ndarray (n,)
        |p(s) - q| in m.
    signed : ndarray (n,)
        The distance with the sign of the normal's side: positive to the left of the tangent.
    """

    s: np.ndarray
    distance: np.ndarray
    signed: np.ndarray


def _jet(path: Path, n: int) -> ca.Function:
    s = ca.SX.sym("s")
    D = path.derivatives(2)(s)
    return ca.Function("jet", [s], [ca.vec(D)]).map(n)


def project_on_path(path: Path, points: ArrayLike) -> Projection:
    """Closest points of ``path`` to ``points`` (n, 2) (see the module docstring).

    Raises
    ------
    TypeError
        If ``path`` is not a models.Path.
    ValueError
        If ``points`` is not an (n, 2) array of finite numbers.
    """
    if not isinstance(path, Path):
        raise TypeError(f"path must be a models.Path; got {type(path).__name__}")
    q = np.asarray(points, dtype=float)
    if q.ndim == 1 and q.size == 2:
        q = q.reshape(1, 2)
    if q.ndim != 2 or q.shape[1] != 2 or q.shape[0] == 0 or not np.all(np.isfinite(q)):
        raise ValueError(f"points must be an (n, 2) array of finite x, y; got shape {np.shape(points)}")
    L = path.length
    grid = np.linspace(0.0, L, max(int(np.ceil(L / PROJECTION_GRID_STEP)), 2) + 1)
    positions = np.asarray(path.position.map(grid.size)(grid.reshape(1, -1))).T  # (m, 2)
    # nearest grid point, in chunks (n x m distances)
    s = np.empty(q.shape[0])
    for start in range(0, q.shape[0], 256):
        block = q[start:start + 256]
        d2 = ((block[:, None, :] - positions[None, :, :]) ** 2).sum(axis=2)
        s[start:start + 256] = grid[np.argmin(d2, axis=1)]
    jet = _jet(path, q.shape[0])
    h = grid[1] - grid[0]
    for _ in range(NEWTON_STEPS):
        D = np.asarray(jet(s.reshape(1, -1))).reshape(3, 2, -1)  # (order, xy, n): D[:, i] = column i of p's jet
        p, dp, ddp = D[0].T, D[1].T, D[2].T
        e = p - q
        g = (dp * e).sum(axis=1)
        gp = (dp * dp).sum(axis=1) + (ddp * e).sum(axis=1)
        step = np.where(gp > 0, -g / np.where(gp > 0, gp, 1.0), 0.0)
        s = s + np.clip(step, -h, h)  # stay in the grid cell's neighbourhood (the bracketed minimum)
        s = np.mod(s, L) if path.closed else np.clip(s, 0.0, L)
    D = np.asarray(jet(s.reshape(1, -1))).reshape(3, 2, -1)
    p, dp = D[0].T, D[1].T
    e = q - p
    distance = np.hypot(e[:, 0], e[:, 1])
    side = np.sign(dp[:, 0] * e[:, 1] - dp[:, 1] * e[:, 0])
    return Projection(s=s, distance=distance, signed=side * distance)


__all__ = ["NEWTON_STEPS", "PROJECTION_GRID_STEP", "Projection", "project_on_path"]
