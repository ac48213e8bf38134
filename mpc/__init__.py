"""Controllers built on the models: open loop, nonlinear MPC (CasADi), linearised MPC (OSQP), and estimators.

The user API. Every controller keeps :class:`Controller`: built once,
``step(x, t)`` returns a frozen :class:`StepResult`, ``reset()`` forgets the
warm start; every estimator keeps :class:`Estimator`. :class:`ControllerSpec`
names a controller setting (name, solver, options) and builds it;
:func:`make_controller` builds one by name. The extension API (the step
skeleton, the solver backends, option tables) is :mod:`mpc.backends`.
"""

from .config import MPCConfig
from .constraints import CircleObstacle, HalfPlane, PathConstraint, WheelSpeedLimit
from .contract import Controller, Estimate, Estimator, Status, StepResult
from .errors import OptionTypeError, SolverFailure, SolverTimeout, UnsafeCacheError
from .estimation import ExtendedKalmanFilter, MovingHorizonEstimator, NoiseSettings, default_noise
from .export import CompiledController
from .linear import OSQP_OPTIONS, LinearMPC
from .nonlinear import SOLVER_OPTIONS, SOLVERS, NonlinearMPC
from .open_loop import OpenLoop
from .path_following import PathFollowingMPC
from .problem import TrackingProblem
from .registry import CONTROLLERS, VARIANTS, ControllerSpec, make_controller, make_variant

__all__ = [
    "CONTROLLERS",
    "OSQP_OPTIONS",
    "SOLVERS",
    "SOLVER_OPTIONS",
    "VARIANTS",
    "CircleObstacle",
    "CompiledController",
    "Controller",
    "ControllerSpec",
    "Estimate",
    "Estimator",
    "ExtendedKalmanFilter",
    "HalfPlane",
    "LinearMPC",
    "MPCConfig",
    "MovingHorizonEstimator",
    "NoiseSettings",
    "NonlinearMPC",
    "PathFollowingMPC",
    "OpenLoop",
    "OptionTypeError",
    "PathConstraint",
    "SolverFailure",
    "SolverTimeout",
    "Status",
    "StepResult",
    "TrackingProblem",
    "UnsafeCacheError",
    "WheelSpeedLimit",
    "default_noise",
    "make_controller",
    "make_variant",
]
