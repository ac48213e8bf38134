"""Angles: wrapping to one branch, for numbers and for CasADi symbols."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np


def wrap_angle(a):
    """Angle wrapped to [-pi, pi) for numbers (the metrics' convention), smoothly by atan2 for symbols.

    The symbolic form, atan2(sin a, cos a), lies in (-pi, pi]; the two differ only at a = pi + 2 k pi.
    """
    if isinstance(a, (ca.SX, ca.MX, ca.DM)):
        return ca.atan2(ca.sin(a), ca.cos(a))
    return (np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi


def wrap_rows(e: ca.SX, rows: tuple[int, ...]) -> ca.SX:
    """Angle rows of e wrapped to [-pi, pi) (the numbers' convention of :func:`wrap_angle`), symbolically."""
    if not rows:
        return e
    parts = [e[i] - 2 * math.pi * ca.floor((e[i] + math.pi) / (2 * math.pi)) if i in rows else e[i]
             for i in range(e.numel())]
    return ca.vertcat(*parts)
