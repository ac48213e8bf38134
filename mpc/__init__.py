"""Controllers built on the models: open loop, nonlinear MPC (CasADi), linearised MPC (OSQP).

Every controller follows :class:`mpc.base.Controller`: built once, ``step(x, t)``
returns a frozen :class:`StepResult`, ``reset()`` forgets the warm start.
"""

from .base import Controller, MPCConfig, SolverFailure, Status, StepResult
from .nonlinear import SOLVER_OPTIONS, SOLVERS, NonlinearMPC
from .open_loop import OpenLoop
from .problem import TrackingProblem

__all__ = [
    "SOLVERS",
    "SOLVER_OPTIONS",
    "Controller",
    "MPCConfig",
    "NonlinearMPC",
    "OpenLoop",
    "SolverFailure",
    "Status",
    "StepResult",
    "TrackingProblem",
]
