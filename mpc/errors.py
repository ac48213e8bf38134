"""The exceptions of :mod:`mpc` (a leaf module: it imports nothing of the package)."""

from __future__ import annotations


class SolverFailure(RuntimeError):
    """Raised by a controller built with ``on_failure="raise"`` when a solve fails."""


class SolverTimeout(RuntimeError):
    """A call did not return within its deadline (:class:`Deadline`)."""


class OptionTypeError(TypeError, ValueError):
    """An option value of the wrong type (a TypeError; also a ValueError for callers that catch those)."""


class UnsafeCacheError(RuntimeError):
    """The codegen cache folder, a parent of it or a file in it is not private to this user.

    Raised by :func:`compile_function` (and :func:`private_cache_dir`, :func:`check_private`)
    instead of loading or writing there: a library loaded from the cache runs its constructor in
    this process, so the cache, like ssh's keys, must be something only this user can have written.
    The message names the path and what is wrong. Remedies: remove the file (it is rebuilt), make
    the folder private (``chmod 700``), or set ``WMR_MPC_CACHE`` to a folder of one's own.
    """
