"""Nonlinear MPC in CasADi: multiple shooting over the reduced model, behind the shared controller skeleton.

``NonlinearMPC(model, reference, config, solver=...)`` is an
:class:`mpc.backends.MPCController` with the backend named by ``solver``
(:data:`SOLVERS`):

- ``"ipopt"``, ``"fatrop"``, ``"sqp"``: full solves (:mod:`mpc.backends.nlp`);
- ``"rti"``: real-time iteration, one Gauss-Newton QP per step (:mod:`mpc.backends.rti`);
  :meth:`NonlinearMPC.prepare` runs its preparation phase before the
  measurement arrives.

Warm start: on the first step (and after :meth:`reset`) the reference states
and the feedforward torques; after it the previous solution shifted by one
sample with the feedforward appended at the tail.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from models.reference import Reference
from models.robot import Robot

from .backends import NLP_BACKENDS as BACKENDS
from .backends import MPCController
from .config import MPCConfig
from .options import OptionTable

SOLVERS = tuple(BACKENDS)
#: Declared options per solver (name -> Option with type, default, help and target).
SOLVER_OPTIONS: dict[str, OptionTable] = {name: cls.options for name, cls in BACKENDS.items()}


class NonlinearMPC(MPCController):
    """Nonlinear tracking MPC (multiple shooting, CasADi).

    Parameters
    ----------
    model : Robot
        Controller model, e.g. ``diff_drive()`` or ``car_like()``.
    reference : Reference
        Path of the robot's output point, e.g. ``figure_eight()``.
    config : MPCConfig, optional
    solver : {"ipopt", "fatrop", "sqp", "rti"}
    options : mapping, optional
        Per-solver options, see :data:`SOLVER_OPTIONS`; unknown keys raise
        ValueError, wrong types TypeError.
    on_failure : {"fallback", "raise"}
        On a failed solve: return the next input of the shifted previous plan
        (else the feedforward) with status FAILED_FALLBACK / INFEASIBLE_FALLBACK,
        or raise :class:`mpc.SolverFailure`.
    """

    def __init__(self, model: Robot, reference: Reference, config: MPCConfig | None = None,
                 solver: str = "ipopt", options: Mapping[str, Any] | None = None,
                 on_failure: str = "fallback") -> None:
        if solver not in BACKENDS:
            raise ValueError(f"solver={solver!r}: expected one of {SOLVERS}")
        self.solver = solver
        self.name = f"nmpc-{solver}"
        super().__init__(BACKENDS[solver], model, reference, config, options, on_failure,
                         owner=f"solver {solver!r}")

    def export_c(self, folder: str | Path, name: str = "wmr_rti") -> Path:
        """Write this controller (solver "rti") as C sources, a header and build files into ``folder``
        (:func:`mpc.export.export_rti`; a configuration the C step cannot carry out is refused by name)."""
        from .export import export_rti

        return export_rti(self, folder, name=name)
