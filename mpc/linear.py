"""The linearised (LTV) tracking MPC solved with OSQP: :class:`LinearMPC` (its backend: :mod:`mpc.backends.osqp`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from models.reference import Reference
from models.robot import Robot

from .backends.osqp import OSQP_OPTIONS, OSQPBackend
from .backends.skeleton import MPCController
from .config import MPCConfig
from .contract import check_state

if TYPE_CHECKING:
    import control

__all__ = ["OSQP_OPTIONS", "LinearMPC"]


class LinearMPC(MPCController):
    """Linearised tracking MPC: LTV model along the reference, sparse QP solved by OSQP.

    Near the reference (the usual case) the dynamics are expanded along the
    reference and its feedforward. A step whose state has left that
    expansion's region (options ``max_state_error``,
    ``max_linearisation_error``) is solved again with the dynamics expanded
    along the model's rollout of the shifted previous plan from the measured
    state (module docstring), and so are the steps after it until a solution
    is back in the region. Such a step's status is SOLVED when OSQP solved its
    QP (SOLVED_INEXACT if that expansion's own first step is
    ``max_linearisation_error`` off the model's), its message says
    "linearised along the model's rollout of the shifted plan" and why, its
    cost is the QP's (the NMPC's cost of the planned deviations from the
    reference, plus the soft-bound cost of the measured state), and its
    iterations count both solves. With ``far_linearisation="reference"`` such
    steps keep the expansion along the reference and are flagged
    SOLVED_INEXACT (a robot kidnapped 7 m away then never returns).

    Parameters
    ----------
    model : Robot
        Controller model, e.g. ``diff_drive()`` or ``car_like()``.
    reference : Reference
        Path of the robot's output point, e.g. ``figure_eight()``.
    config : MPCConfig, optional
        Horizon, weights and constraints, shared with the NMPC.
    options : mapping, optional
        Solver options, see :data:`OSQP_OPTIONS`; unknown keys raise.
    on_failure : {"fallback", "raise"}
        On a failed solve: return the next input of the shifted previous plan
        (else the feedforward, clipped to the torque bounds) with status
        FAILED_FALLBACK / INFEASIBLE_FALLBACK, or raise :class:`mpc.SolverFailure`.

    Attributes
    ----------
    problem : TrackingProblem
        The shared discretisation, reference, cost and constraints.
    scale : ndarray (nx,)
        Units of the state error in the QP (:func:`state_scale`).
    """

    name = "lmpc"
    backend: OSQPBackend

    def __init__(self, model: Robot, reference: Reference, config: MPCConfig | None = None,
                 options: Mapping[str, Any] | None = None, on_failure: str = "fallback") -> None:
        super().__init__(OSQPBackend, model, reference, config, options, on_failure, owner="LinearMPC")
        self.scale = self.backend.scale

    def export_c(self, folder: str | Path, name: str = "wmr_lmpc") -> Path:
        """Write this controller as C sources (OSQP's embedded code among them), a header and build files into
        ``folder`` (:func:`mpc.export.export_lmpc`; a configuration the C step cannot carry out is refused by
        name). Load the folder with :class:`mpc.CompiledController`."""
        from .export import export_lmpc

        return export_lmpc(self, folder, name=name)

    def linearisation(self, t: float) -> control.StateSpace:
        """Error dynamics e_{k+1} = A e_k + B du_k at time ``t`` as a discrete ``control.StateSpace``.

        A and B are the Jacobians of the shared discrete map at the reference
        state x_ref(t) and the held feedforward of [t, t + dt) (inputs in their
        own units, unscaled); C = I, D = 0, dt = ``config.dt``; signals named
        by the model's labels.
        """
        import control

        pr = self.problem
        _, t = check_state(np.zeros(pr.nx), t, pr.nx)
        X, U = (np.asarray(a) for a in pr.horizon_reference(t))
        A, B = (np.asarray(m) for m in pr.jacobians(X[:, 0], U[:, 0]))
        states, inputs = list(pr.state_labels), list(pr.model.input_labels)
        return control.ss(A, B, np.eye(pr.nx), np.zeros((pr.nx, pr.nu)), self.config.dt,
                          states=states, inputs=inputs, outputs=states, name=f"{self.name}_error_dynamics")
