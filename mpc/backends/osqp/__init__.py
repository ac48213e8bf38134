"""The OSQP backend of the linearised (LTV) tracking MPC (:class:`mpc.linear.LinearMPC`).

The NMPC's prediction model ``x_{k+1} = F(x_k, u_k)`` (:class:`mpc.problem.TrackingProblem`)
is expanded to first order along the reference and its feedforward
(x_ref,k, u_ff,k), k = 0..N-1:

    e_{k+1} = A_k e_k + B_k du_k + c_k,
    A_k, B_k = dF/dx, dF/du at (x_ref,k, u_ff,k)   (``problem.jacobians``),
    c_k = F(x_ref,k, u_ff,k) - x_ref,k+1           (the defect),

with e = x - x_ref and u = u_ff + du, so the prediction is the first-order
expansion of exactly the NMPC's discrete map. Cost and constraints are the
NMPC's: sum_k |e_k|_Q^2 + |du_k|_R^2 + |e_N|_P^2 with P the Riccati terminal
weight rotated to the horizon end's reference heading, |u_k| <= torque_limit,
soft state bounds on x_0..x_{N-1} whose slacks cost soft_penalty (slack^2 +
slack), and the soft general constraints (the wheel-speed limit among them).

The QP is sparse (states and inputs are decision variables, stage by stage),
built once and set up once; a step only updates numbers with the sparsity
fixed (``l``, ``u``, the values of the constraint matrix and of the terminal
block of the cost) and warm starts OSQP from the previous solution shifted by
one sample. Variables are scaled so that OSQP's tolerances mean something at
torques of 1e-3 N m:

    du_k = u_scale ds_k,   e_k = D z_k  (D: :func:`state_scale`),   slack = sigma / sqrt(2 soft_penalty).

Everything a step needs from the model and the reference comes from one
CasADi Function call evaluated through ``Function.buffer()``. The data of a
stage depend only on its time t + k dt, so on a step at t_prev + dt the data
of stages 1..N-1 of the previous step are shifted in place and the call
evaluates only the new last stage (and the shifted warm start); on any other
step (the first, after :meth:`LinearMPC.reset`, a jump in time) it evaluates
the whole horizon (a stage Function mapped over the N sample times).

Far from the reference the expansion along it does not hold (linearised
along it, a robot kidnapped far from it did not come back). A step whose
measured state is more than ``max_state_error`` from the reference, or whose
first step's expansion is more than ``max_linearisation_error`` off the
model's own step, is solved again with its dynamics rows expanded along the
model's rollout of the shifted previous plan from the measured state instead
(the real-time iteration's point of linearisation, single-shooting style):

    x_bar,0 = x,  x_bar,k+1 = F(x_bar,k, u_bar,k),  u_bar: the shifted plan's inputs,
    e_{k+1} = A_k e_k + B_k du_k + c_k,  A_k, B_k at (x_bar,k, u_bar,k),
    c_k = (x_bar,k+1 - x_ref,k+1) - A_k (x_bar,k - x_ref,k) - B_k (u_bar,k - u_ff,k),

in the same variables (deviations from the reference and feedforward), with
the same cost, bounds and sparsity; only numbers change (A's values, the
dynamics rows' bounds, and for that solve the linear cost, since OSQP solves
for the step from the rollout). The following steps linearise along the
rollout of their shifted plan too, until a solution's first step is back in
the reference expansion's region; then they return to the reference. Option
``far_linearisation="reference"`` keeps the expansion along the reference
and flags such steps ``solved-inexact`` instead.

Modules: :mod:`.qp` (:class:`~.qp.LTVQP`: the layout, the data Functions, the
sparsity templates; :func:`state_scale`), :mod:`.calls` (:class:`~.calls.OSQPCalls`:
the per-step calls into OSQP), :mod:`.backend` (:class:`OSQPBackend`: reset,
the step along the reference or the rollout, classification; :data:`OSQP_OPTIONS`).
"""

from .backend import OSQP_OPTIONS, OSQPBackend
from .qp import state_scale

__all__ = ["OSQP_OPTIONS", "OSQPBackend", "state_scale"]
