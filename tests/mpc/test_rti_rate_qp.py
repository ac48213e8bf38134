"""The Python RTI's QP under a torque-rate limit with input bounds: condensed onto the inputs, the rate rows as
general rows (DAQP), exact where osqp's ADMM failed the KKT check (issue 23).

The QP is the first step's from the offset start of the ``rate_limit`` scenario with a tight torque limit at
N = 10, on which the active-set Riccati passes do not settle and osqp (bounded_qp="sparse") fails: the
condensed solution satisfies the condensed QP's KKT conditions (DAQP's multipliers, checked here) and the
sparse QP's (multipliers of its own, by least squares), and equals CasADi's qrqp on the condensed QP (on the
sparse QP qrqp fails, as osqp and the sparse daqp do); the compiled export's closed loop (its own dense
active-set QP) equals the Python RTI's.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from experiments.scenarios import SCENARIOS
from mpc import NonlinearMPC
from mpc.backends.rti import RTI_KKT_TOL, build_functions
from mpc.casadi_tools import Buffered
from mpc.export import build_export

from .export_harness import assert_same_closed_loop
from .rti_qp_harness import first_step_qp, sparse_qp_kkt

HORIZON = 10
SCENARIO = dataclasses.replace(SCENARIOS["rate_limit"], torque_limit=1e-3)
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")


def _controller(**options) -> NonlinearMPC:
    config = dataclasses.replace(SCENARIO.mpc_config(), horizon=HORIZON)
    return NonlinearMPC(SCENARIO.controller_model(), SCENARIO.path(), config, solver="rti", options=options)


@pytest.fixture(scope="module")
def first_qp():
    """The controller, its state at the start, and the first step's QP data (the cold preparation at t = 0)."""
    ctrl = _controller()
    fns = build_functions(ctrl.problem, ctrl.backend.values, ctrl.backend.options)
    robot, x, qp = first_step_qp(ctrl.problem, fns, SCENARIO)
    return ctrl, robot, x, fns, qp


def test_auto_condenses_the_rate_limited_qp_and_the_sparse_plugin_stays_osqp(first_qp):
    ctrl, _, _, fns, _ = first_qp
    assert fns.condense_rate is not None and fns.condense is None  # (the export keeps its own sparse QP)
    assert fns.qp_solver == "osqp"
    sparse = build_functions(ctrl.problem, {**ctrl.backend.values, "bounded_qp": "sparse"}, ctrl.backend.options)
    assert sparse.condense_rate is None


def test_the_condensed_rate_qp_satisfies_the_kkt_conditions_and_equals_qrqp(first_qp):
    import daqp

    ctrl, robot, x, fns, qp = first_qp
    n = HORIZON * ctrl.problem.nu
    gains = qp["gains"][:fns.gains_size]
    Hc, gc, lo, hi, C, rlo, rhi = (v.copy() for v in Buffered(fns.condense_rate)(gains, qp["H"], qp["q"], x,
                                                                                 qp["w_lin"]))
    Hc, C = Hc.reshape(n, n), C.reshape(n, n, order="F")  # (column-major nonzeros of dense matrices)
    du, _, flag, info = daqp.solve(Hc, gc, C, np.r_[hi, rhi], np.r_[lo, rlo], np.zeros(2 * n, dtype=np.int32))
    assert flag == 1
    lam = info["lam"]  # (> 0 on an upper bound, < 0 on a lower one)
    scale = 1.0 + np.abs(gc).max()
    assert np.abs(Hc @ du + gc + lam[:n] + C.T @ lam[n:]).max() <= 1e-9 * scale  # stationarity
    rows = C @ du
    assert (du >= lo - 1e-12).all() and (du <= hi + 1e-12).all()  # primal feasibility
    assert (rows >= rlo - 1e-12).all() and (rows <= rhi + 1e-12).all()
    value, lower, upper = np.r_[du, rows], np.r_[lo, rlo], np.r_[hi, rhi]
    assert (lam * np.where(lam > 0, upper - value, value - lower)).__abs__().max() <= 1e-12  # complementarity
    # both kinds of rows are active: the torque bounds and the rate rows
    assert np.count_nonzero(lam[:n]) >= 1 and np.count_nonzero(lam[n:]) >= 1
    w_c = Buffered(fns.rollout_rate)(gains, x, qp["w_lin"], du, qp["H"], qp["q"], qp["cost_lin"])[0].copy()

    # the sparse QP's KKT conditions at the rolled-out solution, with multipliers of its own (least squares on
    # the gap rows and the active rows and bounds), whatever solved it
    residual, wrong_sign = sparse_qp_kkt(fns, qp, x, w_c - qp["w_lin"])
    assert residual <= 1e-9 * (1.0 + np.abs(qp["q"]).max()) and wrong_sign <= 1e-9
    # a second exact method on the condensed QP: CasADi's qrqp (on the sparse QP it fails: the last commands'
    # zero Hessian rows, as osqp's ADMM does)
    qrqp = ca.conic("condensed", "qrqp", {"h": ca.DM(Hc).sparsity(), "a": ca.DM(C).sparsity()},
                    {"print_iter": False, "print_header": False, "error_on_fail": True})
    du_q = np.asarray(qrqp(h=ca.DM(Hc), g=gc, a=ca.DM(C), lba=rlo, uba=rhi, lbx=lo, ubx=hi)["x"]).ravel()
    np.testing.assert_allclose(du_q, du, rtol=0, atol=1e-9)
    osqp = Buffered(build_functions(ctrl.problem, {**ctrl.backend.values, "bounded_qp": "sparse"},
                                    ctrl.backend.options).feedback)
    _, _, primal_o, dual_o = osqp(qp["w_lin"], qp["H"], qp["q"], qp["A"], qp["g"], x, np.zeros(ctrl.problem.nu))
    # the QP osqp failed: its KKT check (the driver's tolerance) does not hold
    assert not (primal_o[0] <= RTI_KKT_TOL and dual_o[0] <= RTI_KKT_TOL * (1.0 + np.abs(qp["q"]).max()))
    # the controller's first step takes that solution
    step = ctrl.step(robot, 0.0)
    assert step.status.ok and "condensed QP with the rate rows" in step.message, step.message
    np.testing.assert_allclose(step.u_pred, ctrl.backend.unpack(w_c)[1], rtol=0, atol=1e-12)  # N m


def test_the_compiled_closed_loop_equals_the_python_rti_where_osqp_failed(first_qp, tmp_path):
    """The run of the QP above (osqp, before the condensed rate QP, failed its first steps where the C step
    solved them: the closed loops differed): the torques agree to 1e-9 N m, the statuses and failure counts too
    (the export's dense active-set QP, mpc/export/rti_step.c.in)."""
    ctrl = first_qp[0]
    folder = ctrl.export_c(tmp_path / "rate_qp", name="ctl")
    build_export(folder, FLAGS)
    py = assert_same_closed_loop(ctrl, SCENARIO, folder, 1.0)
    assert py.failures == 0
