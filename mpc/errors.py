"""The exceptions of :mod:`mpc` (a leaf module: it imports nothing of the package)."""

from __future__ import annotations


class SolverFailure(RuntimeError):
    """Raised by a controller built with ``on_failure="raise"`` when a solve fails."""


class SolverTimeout(RuntimeError):
    """A call did not return within its deadline (:class:`Deadline`)."""


class OptionTypeError(TypeError, ValueError):
    """An option value of the wrong type (a TypeError; also a ValueError for callers that catch those)."""
