"""The real-time iteration backend: one Gauss-Newton QP per step, linearised at the shifted previous plan.

Preparation (before the measurement): shift the previous plan, linearise the
NLP of :class:`mpc.transcription.MultipleShooting` there (Gauss-Newton
Hessian, exact for the least-squares cost) and factorise the QP without its
inequalities by a Riccati recursion. Feedback (with the measurement): a
forward sweep from the measured state. When its inputs leave their bounds,
the active-set Riccati method: the recursion with the inputs of an active set
clamped on their bounds, the set updated from the primal and dual signs
(started from the previous plan's set, shifted by one stage), until it does
not change: the input-bounded QP's optimum (each pass O(N)), and the whole
QP's when the linearised path constraints (soft state bounds, general rows)
hold there with zero slack. Otherwise (path constraints active, or a set that
has not settled after ``active_set_iter`` passes) the QP goes to DAQP on the
condensed QP (onto the inputs, a torque-rate limit's rows general rows of the
condensed QP; with other path rows onto the inputs and slacks, all path rows
general rows, :mod:`.sparse_qp`) or to a CasADi ``conic`` plugin (qrqp, osqp,
hpipm, daqp) on the sparse one (``bounded_qp="sparse"``, long horizons, many
slacks). :meth:`RTIBackend.prepare` runs the
preparation alone; a step that was not prepared runs preparation, angle
alignment and sweep (or the first clamped pass) in one call.

The shifted step (option ``reuse_jacobians``): the shifted plan's stage k is
the kept plan's stage k + 1, so on the exact next sample the previous step's
dynamics Jacobians of stages 1..N-1 serve as this step's of stages 0..N-2 and
only the last stage's is evaluated. The horizon reference is shifted (only its
last sample evaluated) on every exact next sample, whether or not the Jacobians
are: it does not depend on the plan. The gaps, the cost, its gradient and the
path constraints are evaluated at the new plan as always, so a step is still a
Gauss-Newton step on the same NLP, with its dynamics Jacobians evaluated up to
a few samples earlier at points the plan has since left by at most
``reuse_drift`` (summed over those samples); that is when they are reused
(the first samples after a start offset, a kidnapping or a failure evaluate
everything).

A fused step returns what the common step needs (the new plan, its checks,
what a shifted next step takes); an unclamped one whose sweep is not the
QP's solution gets the QP's data from the preparation Function with the
same inputs. The Riccati recursion takes B'PA as (PB)'A (A is sparse).

The package: :mod:`.riccati` (the symbolic algebra of the QP's stage
structure), :mod:`.sparse_qp` (the sparse QP condensed onto the inputs and
slacks, and through a conic plugin), :mod:`.build` (every CasADi Function of
the step, built once),
:mod:`.driver` (:class:`RTIBackend`, the per-step logic).
"""

from .build import (
    BOUNDED_QP_METHODS,
    CLAMPED_QP_DATA,
    CONDENSE_MAX_HORIZON,
    CSE,
    FUSED_OUTPUTS,
    PREP_OUTPUTS,
    RTI_QP_SOLVERS,
    RTIFunctions,
    build_functions,
)
from .driver import RTI_KKT_TOL, RTIBackend
from .riccati import ACTIVE_SET_DUAL_TOL, RiccatiAlgebra

__all__ = [
    "ACTIVE_SET_DUAL_TOL",
    "BOUNDED_QP_METHODS",
    "CLAMPED_QP_DATA",
    "CONDENSE_MAX_HORIZON",
    "CSE",
    "FUSED_OUTPUTS",
    "PREP_OUTPUTS",
    "RTI_KKT_TOL",
    "RTI_QP_SOLVERS",
    "RTIBackend",
    "RTIFunctions",
    "RiccatiAlgebra",
    "build_functions",
]
