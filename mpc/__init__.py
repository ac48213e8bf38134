"""Controllers built on the models: open loop, nonlinear MPC (CasADi), linearised MPC (OSQP).

Every controller follows :class:`mpc.base.Controller`: built once, ``step(x, t)``
returns a frozen :class:`StepResult`, ``reset()`` forgets the warm start.
"""

from .base import Controller, MPCConfig, SolverFailure, Status, StepResult
from .linear import OSQP_OPTIONS, LinearMPC
from .nonlinear import SOLVER_OPTIONS, SOLVERS, NonlinearMPC
from .open_loop import OpenLoop
from .problem import TrackingProblem

__all__ = [
    "OSQP_OPTIONS",
    "SOLVERS",
    "SOLVER_OPTIONS",
    "Controller",
    "LinearMPC",
    "MPCConfig",
    "NonlinearMPC",
    "OpenLoop",
    "SolverFailure",
    "Status",
    "StepResult",
    "TrackingProblem",
]
