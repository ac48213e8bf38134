"""The contracts every controller and every estimator keeps, and what their steps return.

A controller is built once and stepped many times: ``ctrl.step(x, t)`` takes
the measured state and the current time (no hidden clock) and returns a frozen
:class:`StepResult`; ``ctrl.reset()`` forgets the warm start. An estimator is
updated once a sample with the measurement and the input held since the last
update (``est.update(y, u_prev, t)``) and returns a frozen :class:`Estimate`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from models.validation import check_vector


class Status(enum.Enum):
    """What the controller did on a step."""

    SOLVED = "solved"
    """The solver converged to its tolerances (for RTI: the QP was solved)."""
    SOLVED_INEXACT = "solved-inexact"
    """The solver stopped early (iteration cap, acceptable level) with a finite,
    bound-respecting solution, which is used."""
    FAILED_FALLBACK = "failed-fallback"
    """The solve failed or returned non-finite numbers; the input is the next one
    of the shifted previous plan, else the feedforward."""
    INFEASIBLE_FALLBACK = "infeasible-fallback"
    """The solver reported the problem infeasible; fallback as above."""
    OPEN_LOOP = "open-loop"
    """No optimisation: the feedforward torque (open-loop controller)."""

    @property
    def ok(self) -> bool:
        """True when the returned input comes from a usable solution."""
        return self in (Status.SOLVED, Status.SOLVED_INEXACT, Status.OPEN_LOOP)


@dataclass(frozen=True)
class StepResult:
    """Outcome of one controller step.

    Attributes
    ----------
    u : ndarray (nu,)
        Inputs (torques, N m) to hold over [t, t + dt).
    status : Status
    solve_time : float
        Wall-clock seconds spent inside ``step``.
    iterations : int
        Solver iterations (1 for RTI: one QP per step; ADMM iterations for the
        LMPC; 0 for open loop).
    x_pred : ndarray (N + 1, nx)
        Predicted states, in the model's coordinates, with the angles in the
        branch of the measured state.
    u_pred : ndarray (N, nu)
        Predicted inputs; ``u_pred[0]`` is ``u`` unless a fallback was taken.
    cost : float
        Optimal cost (NaN when not available).
    t : float
        The time the step was asked for.
    message : str
        The solver's own return status.
    failures : int
        Failed solves since construction (or the last ``reset``).
    """

    u: np.ndarray
    status: Status
    solve_time: float
    iterations: int
    x_pred: np.ndarray
    u_pred: np.ndarray
    cost: float
    t: float
    message: str = ""
    failures: int = 0


@dataclass(frozen=True, eq=False)
class Estimate:
    """One estimator update.

    Attributes
    ----------
    x : ndarray (nx,)
        State estimate (the heading continuous, not wrapped).
    d : ndarray (nu,)
        Input-disturbance estimate in the inputs' units (zeros without a disturbance model).
    P : ndarray (nz, nz)
        Covariance of z = [x; d] (nz = nx + nd).
    t : float
        Time of the estimate (of the measurement).
    updated : bool
        False when the measurement was skipped (non-finite entries).
    message : str
        What was done (and any failure, with the fallback taken).
    innovation : ndarray (ny,)
        y - h(x_prior), angle rows wrapped to [-pi, pi); NaN when skipped.
    solve_time : float
        Wall-clock seconds of the update.
    """

    x: np.ndarray
    d: np.ndarray
    P: np.ndarray
    t: float
    updated: bool
    message: str
    innovation: np.ndarray
    solve_time: float


@runtime_checkable
class Controller(Protocol):
    """What every controller offers."""

    name: str

    def step(self, x: np.ndarray, t: float, disturbance: np.ndarray | None = None) -> StepResult:
        """Input to hold over [t, t + dt) for measured state ``x`` (and an input-disturbance estimate)."""
        ...

    def reset(self) -> None:
        """Forget warm starts and failure counts."""
        ...


@runtime_checkable
class Estimator(Protocol):
    """What every state estimator offers (:class:`mpc.ExtendedKalmanFilter`, :class:`mpc.MovingHorizonEstimator`)."""

    @property
    def t(self) -> float | None:
        """Time of the last accepted update (None before the first)."""
        ...

    def update(self, y: ArrayLike, u_prev: ArrayLike | None, t: float,
               measured_at: float | None = None) -> Estimate:
        """Fuse the measurement ``y`` that arrived by time ``t``; ``u_prev`` is the input held since the previous
        update. A late reading gives the instant it describes as ``measured_at`` (a sample before ``t``); None:
        it describes ``t``."""
        ...

    def reset(self, x0: ArrayLike, P0: ArrayLike | None = None, d0: ArrayLike | None = None) -> None:
        """Start again from the state ``x0`` (covariance ``P0``, disturbance ``d0``)."""
        ...


def check_state(x: np.ndarray, t: float, nx: int) -> tuple[np.ndarray, float]:
    """Validate a measured state and time before any solver is called."""
    arr = check_vector("x", x, nx)
    if isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer)) or not math.isfinite(t):
        raise ValueError(f"t must be a finite number of seconds; got {t!r}")
    return arr, float(t)
