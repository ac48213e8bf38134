"""Input validation shared by the models, the controllers and the runner: vectors of finite reals."""

from __future__ import annotations

import math
import numbers

import numpy as np
from numpy.typing import ArrayLike


def check_vector(name: str, value: ArrayLike, size: int) -> np.ndarray:
    """Return ``value`` as a float vector of length ``size`` or raise a ValueError naming it.

    Accepted: ``size`` (or ``size`` x 1) finite real numbers: int or float
    entries of any width, casadi.DM, or objects that are ``numbers.Real``
    (e.g. Fraction). Refused: complex numbers (even with a zero imaginary
    part: nothing is truncated), strings (even numeric ones), booleans (a
    state or input is never a truth value), None and other objects, NaN and inf.
    """
    if type(value) is np.ndarray and value.dtype is _FLOAT and value.shape == (size,) and np.isfinite(value).all():
        return value  # the hot path of every step: a finite float vector (everything else: the careful way below)
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        arr = _real_array(name, value, arr)
    elif isinstance(value, (list, tuple)) and any(isinstance(v, (bool, np.bool_)) for v in value):
        raise ValueError(f"{name} must be real numbers (int or float); got booleans in {_short(value)}")
    if arr.shape not in ((size,), (size, 1)):
        raise ValueError(f"{name} must have {size} entries; got shape {arr.shape}")
    arr = np.asarray(arr, dtype=float).reshape(size)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite; got {arr}")
    return arr


_FLOAT = np.dtype(float)


def _real_array(name: str, value: ArrayLike, arr: np.ndarray) -> np.ndarray:
    """``arr`` (not of an int or float dtype) as floats when all its entries are real numbers, else a ValueError."""
    kinds = {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes", "M": "dates", "m": "time spans"}
    what = kinds.get(arr.dtype.kind)
    if what is None and arr.dtype.kind == "O":
        odd = [v for v in arr.ravel().tolist() if isinstance(v, bool) or not isinstance(v, numbers.Real)]
        if not odd:
            try:
                return np.asarray(arr, dtype=float)
            except (OverflowError, TypeError, ValueError) as err:
                raise ValueError(f"{name} must be real numbers representable as floats; got {_short(value)}") from err
        what = f"{type(odd[0]).__name__} objects"
    raise ValueError(f"{name} must be real numbers (int or float); got {what or arr.dtype.name}: {_short(value)}")


def _short(value: object, limit: int = 120) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_positive(name: str, value: float) -> float:
    """``value`` as a float when it is a positive finite real number (numpy scalars too), else a ValueError."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number; got {value!r}")
    return float(value)
