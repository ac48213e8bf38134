"""Controllers built on the models: open loop, nonlinear MPC (CasADi), linearised MPC (OSQP).

Every controller follows :class:`mpc.base.Controller`: built once, ``step(x, t)``
returns a frozen :class:`StepResult`, ``reset()`` forgets the warm start. The
MPCs share one skeleton (:class:`mpc.controller.MPCController`) with solver
backends behind it; :mod:`mpc.registry` builds any of them by name.
"""

from .base import Controller, MPCConfig, SolverFailure, Status, StepResult
from .constraints import CircleObstacle, HalfPlane, PathConstraint
from .controller import Backend, MPCController, Outcome
from .estimation import Estimate, ExtendedKalmanFilter, MovingHorizonEstimator, NoiseSettings, default_noise
from .linear import OSQP_OPTIONS, LinearMPC
from .nonlinear import SOLVER_OPTIONS, SOLVERS, NonlinearMPC
from .open_loop import OpenLoop
from .options import Option, OptionTable
from .problem import TrackingProblem
from .registry import CONTROLLERS, VARIANTS, make_controller, make_variant

__all__ = [
    "CONTROLLERS",
    "OSQP_OPTIONS",
    "SOLVERS",
    "SOLVER_OPTIONS",
    "VARIANTS",
    "Backend",
    "CircleObstacle",
    "Controller",
    "Estimate",
    "ExtendedKalmanFilter",
    "HalfPlane",
    "LinearMPC",
    "MPCConfig",
    "MPCController",
    "MovingHorizonEstimator",
    "NoiseSettings",
    "NonlinearMPC",
    "OpenLoop",
    "Option",
    "OptionTable",
    "Outcome",
    "PathConstraint",
    "SolverFailure",
    "Status",
    "StepResult",
    "TrackingProblem",
    "default_noise",
    "make_controller",
    "make_variant",
]
