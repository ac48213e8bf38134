"""What a solver backend implements to plug in behind :class:`mpc.controller.MPCController`.

A :class:`Backend` builds its solver from a :class:`mpc.problem.TrackingProblem`
and implements ``solve`` (and, for the real-time iteration, ``prepare``); it
declares its options (:class:`mpc.options.OptionTable`), its status map and
its capabilities (class attributes read by the skeleton, the registry and the
experiments, so nothing outside the registry branches on a controller's name).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

from ..contract import Status
from ..options import OptionTable
from ..problem import TrackingProblem


@dataclass(slots=True)
class Outcome:
    """What a backend's solve returns to the skeleton.

    Attributes
    ----------
    status : Status
    iterations : int
    message : str
    cost : float
    plan : Any
        The solution in the backend's own form (kept as the warm start when accepted).
    guess : Any
        The fallback in the backend's own form: the previous plan shifted by one
        sample (the feedforward when cold), inside the input bounds.
    shift : ndarray or float
        What was added to the measured state's angles to align them with the reference.
    """

    status: Status
    iterations: int
    message: str
    cost: float
    plan: Any
    guess: Any
    shift: Any


class Backend(ABC):
    """A solver behind :class:`MPCController`.

    ``options`` and the ``supports_*`` flags are class attributes (the backend's declaration); every
    instance has the others.

    Attributes
    ----------
    options : OptionTable
        Declared options (shared entries declared once; unknown keys and wrong
        types rejected).
    supports_prepare : bool
        True when the backend has a preparation phase (:meth:`prepare`).
    supports_codegen : bool
        True when the backend can compile its Functions to C (option ``codegen``).
    supports_path_constraints : bool
        True when it imposes soft state bounds and general constraints (``MPCConfig.constraints``).
    supports_disturbance : bool
        True when ``solve`` takes an input-disturbance ``offset`` (offset-free tracking with an estimator).
    problem : TrackingProblem
    values : dict
        The validated options.
    solver : object
        The underlying solver (a CasADi ``nlpsol`` or ``conic`` Function, an ``osqp.OSQP``).
    solver_options : dict
        Exactly what was handed to the underlying solver (for inspection).
    """

    options: ClassVar[OptionTable]
    supports_prepare: ClassVar[bool] = False
    supports_codegen: ClassVar[bool] = False
    supports_path_constraints: ClassVar[bool] = True
    supports_disturbance: ClassVar[bool] = True

    def __init__(self, problem: TrackingProblem, values: Mapping[str, Any]) -> None:
        self.problem = problem
        self.values = dict(values)
        self.solver: Any = None
        self.solver_options: dict[str, Any] = {}

    @abstractmethod
    def reset(self) -> None:
        """Forget the warm start (plan, multipliers)."""

    @abstractmethod
    def solve(self, x: np.ndarray, t: float, warm: bool, offset: np.ndarray | None = None) -> Outcome:
        """Solve from measured state ``x`` at time ``t``; ``warm``: ``t`` follows the stored plan by one sample.

        ``offset`` (nu,): the input disturbance in scaled input units (d / u_scale), by which the
        bounds on the scaled inputs move (the module docstring); None: no disturbance.
        """

    @abstractmethod
    def keep(self, plan: Any) -> None:
        """Store ``plan`` (a solution or a guess of :meth:`solve`) as the plan to shift on the next step."""

    @abstractmethod
    def unpack(self, plan: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(x_pred (N + 1, nx), u_pred (N, nu))`` of a plan; fresh arrays."""

    def seed(self, w: np.ndarray) -> None:
        """Store the decision vector ``w`` as the plan to shift on the next step (no multipliers)."""
        self.keep(w)

    def bound_tolerance(self, plan: Any) -> np.ndarray:
        """Largest excess over the input bounds (per input, in input units) taken as solver round-off."""
        return 1e-8 * self.problem.torque_limit

    def prepare(self, t: float, warm: bool) -> None:
        """Preparation phase for time ``t`` (only backends with ``supports_prepare``)."""
        raise NotImplementedError
