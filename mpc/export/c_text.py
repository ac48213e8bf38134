"""C literals of the exports' generated headers (:mod:`.rti_c`, :mod:`.drive_c`, :mod:`.lmpc_c`, :mod:`.path_c`)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["c_array", "c_double"]


def c_array(values: Any, kind: str = "double") -> str:
    """A C initialiser ``{...}`` of ``values`` (doubles written to round-trip, or ints)."""
    items = [repr(float(v)) if kind == "double" else str(int(v)) for v in np.ravel(values)]
    return "{" + ", ".join(items or ["0"]) + "}"


def c_double(v: float) -> str:
    """A C double literal of ``v`` (infinities as INFINITY)."""
    if np.isinf(v):
        return "INFINITY" if v > 0 else "(-INFINITY)"
    return repr(float(v))
