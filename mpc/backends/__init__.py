"""The extension API: the controller skeleton and the solver backends behind it.

A controller of :mod:`mpc` is an :class:`MPCController` (the step skeleton:
state and time checks, warm-start clock, bound honouring, failure policy,
the :class:`mpc.StepResult`) with a :class:`Backend` that builds its solver
from a :class:`mpc.TrackingProblem` and solves one step. A new backend
subclasses :class:`Backend`, declares its options as an :class:`OptionTable`
of :class:`Option` entries and its capabilities as class attributes
(``supports_prepare``, ``supports_path_constraints``, ``supports_codegen``,
``supports_disturbance``), and returns an :class:`Outcome` from ``solve``.

The backends here:

- :class:`IpoptBackend`, :class:`FatropBackend`, :class:`SqpBackend` (:mod:`.nlp`):
  full NLP solves of the multiple-shooting transcription;
- :class:`RTIBackend` (:mod:`.rti`): the real-time iteration, one Gauss-Newton
  QP a step with its own Riccati / active-set solver;
- :class:`OSQPBackend` (:mod:`.osqp`): the linearised MPC's sparse QP;
- :mod:`.daqp`: DAQP's exit flags, one map for every user of DAQP.
"""

from ..options import Option, OptionTable
from .base import Backend, Outcome
from .nlp import FatropBackend, IpoptBackend, SqpBackend
from .osqp import OSQP_OPTIONS, OSQPBackend
from .rti import RTIBackend
from .skeleton import MPCController

#: The nonlinear MPC's solvers: name -> backend class.
NLP_BACKENDS: dict[str, type[Backend]] = {
    "ipopt": IpoptBackend,
    "fatrop": FatropBackend,
    "sqp": SqpBackend,
    "rti": RTIBackend,
}

__all__ = [
    "NLP_BACKENDS",
    "OSQP_OPTIONS",
    "Backend",
    "FatropBackend",
    "IpoptBackend",
    "MPCController",
    "OSQPBackend",
    "Option",
    "OptionTable",
    "Outcome",
    "RTIBackend",
    "SqpBackend",
]
