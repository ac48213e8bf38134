"""B-splines fitted by least squares, wrapped as CasADi Functions (AD to any order): paths and time laws."""

from __future__ import annotations

import casadi as ca
import numpy as np

SPLINE_DEGREE = 7


def spline_knots(breaks: np.ndarray, degree: int, periodic: bool) -> np.ndarray:
    """Full knot vector on the breakpoints: clamped ends, or extended periodically (period breaks[-1] - breaks[0])."""
    if periodic:
        period = breaks[-1] - breaks[0]
        return np.concatenate([breaks[-degree - 1:-1] - period, breaks, breaks[1:degree + 1] + period])
    return np.concatenate([np.full(degree, breaks[0]), breaks, np.full(degree, breaks[-1])])


def bspline_basis(knots: np.ndarray, degree: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nonzero B-spline basis functions at ``x``: (first index (K,), values (K, degree + 1)) (Cox-de Boor)."""
    n = len(knots) - degree - 1
    span = np.clip(np.searchsorted(knots, x, side="right") - 1, degree, n - 1)
    values = np.zeros((x.size, degree + 1))
    values[:, 0] = 1.0
    left = np.zeros((x.size, degree + 1))
    right = np.zeros((x.size, degree + 1))
    for j in range(1, degree + 1):
        left[:, j] = x - knots[span + 1 - j]
        right[:, j] = knots[span + j] - x
        saved = np.zeros(x.size)
        for r in range(j):
            temp = values[:, r] / (right[:, r + 1] + left[:, j - r])
            values[:, r] = saved + right[:, r + 1] * temp
            saved = left[:, j - r] * temp
        values[:, j] = saved
    return span - degree, values


def fit_spline(breaks: np.ndarray, x: np.ndarray, values: np.ndarray, periodic: bool,
               fixed: dict[int, np.ndarray] | None = None, degree: int = SPLINE_DEGREE) -> np.ndarray:
    """Least-squares B-spline coefficients (n, m) for ``values`` (K, m) at ``x`` on the knots of ``breaks``.

    ``periodic``: the spline has period breaks[-1] - breaks[0] (``x`` in [breaks[0], breaks[-1]));
    the returned coefficients are then the n + degree of :func:`spline_knots`, wrapped. ``fixed``
    gives coefficients (by index, clamped case only) held at given values. The normal equations are
    sparse and solved with CasADi's sparse LDL.
    """
    knots = spline_knots(breaks, degree, periodic)
    n_full = len(knots) - degree - 1
    n = n_full - degree if periodic else n_full
    first, basis = bspline_basis(knots, degree, x)
    cols = first[:, None] + np.arange(degree + 1)
    if periodic:
        cols = cols % n
    rows = np.repeat(np.arange(x.size), degree + 1)
    values = np.asarray(values, dtype=float).reshape(x.size, -1)
    fixed = fixed or {}
    known = np.zeros((n, values.shape[1]))
    is_fixed = np.zeros(n, dtype=bool)
    for index, value in fixed.items():
        known[index] = value
        is_fixed[index] = True
    free = np.flatnonzero(~is_fixed)
    position = -np.ones(n, dtype=int)
    position[free] = np.arange(free.size)
    flat_cols, flat_vals = cols.ravel(), basis.ravel()
    rhs = values - np.asarray(
        ca.DM.triplet(rows.tolist(), flat_cols.tolist(), flat_vals.tolist(), x.size, n) @ ca.DM(known))
    keep = ~is_fixed[flat_cols]
    A = ca.DM.triplet(rows[keep].tolist(), position[flat_cols[keep]].tolist(), flat_vals[keep].tolist(), x.size,
                      free.size)
    coefficients = known.copy()
    coefficients[free] = np.asarray(ca.solve(ca.mtimes(A.T, A), ca.mtimes(A.T, ca.DM(rhs)), "ldl"))
    if periodic:
        coefficients = coefficients[np.arange(n_full) % n]
    return coefficients


def spline_function(name: str, breaks: np.ndarray, coefficients: np.ndarray, periodic: bool,
                    degree: int = SPLINE_DEGREE) -> ca.Function:
    """CasADi B-spline ``x -> value`` (m = coefficients.shape[1] outputs) callable in SX graphs (a call node).

    The argument is wrapped into [breaks[0], breaks[-1]) when ``periodic`` and clamped to that
    interval otherwise; the spline's derivatives come by AD.
    """
    knots = spline_knots(breaks, degree, periodic)
    m = coefficients.shape[1]
    raw = ca.Function.bspline(f"{name}_bspline", [knots.tolist()], np.asarray(coefficients, dtype=float).ravel()
                              .tolist(), [degree], m, {"never_inline": True})
    x = ca.SX.sym("x")
    lo, hi = float(breaks[0]), float(breaks[-1])
    if periodic:
        inside = x - (hi - lo) * ca.floor((x - lo) / (hi - lo))
    else:
        inside = ca.if_else(x < lo, lo, ca.if_else(x > hi, hi, x))  # derivative 1 at the ends (fmin/fmax: 1/2)
    return ca.Function(name, [x], [raw(inside)], ["x"], ["value"])


__all__ = ["SPLINE_DEGREE", "bspline_basis", "fit_spline", "spline_function", "spline_knots"]
