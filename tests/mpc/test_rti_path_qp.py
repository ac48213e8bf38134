"""The Python RTI's sparse QP with path rows (the car's soft steering rows) and a torque-rate limit: condensed onto
the inputs and slacks with all its path rows as DAQP's general rows (mpc/backends/rti/sparse_qp.py, the exported
C step's QP), exact where osqp's ADMM failed the KKT check (issue 23).

The QP is the first step's of the car with a rate limit from the offset start at N = 12, on which osqp (the
conic plugin "auto" takes under a rate limit) failed the step: its KKT check (at N = 20 its torques exceed a
bound by 2.6e-10 N m, 100x the controller's tolerance). The condensed solution holds the sparse QP's KKT
conditions (multipliers of their own, by least squares: the certificate of the optimum of a convex QP,
whichever method gave it; CasADi's qrqp fails on the condensed QP) and the bounds to 1e-15. A short closed
loop (N = 5, every bounded step to the QP) has no failure, where osqp on the sparse QP
(``bounded_qp="sparse"``) fails steps.
"""

from __future__ import annotations

import dataclasses

import daqp
import numpy as np
import pytest

from experiments.scenarios import SCENARIOS, run_scenario
from mpc import NonlinearMPC
from mpc.backends.rti import RTI_KKT_TOL, RTIBackend, build, build_functions
from mpc.casadi_tools import Buffered
from mpc.problem import TrackingProblem

from .rti_qp_harness import first_step_qp, sparse_qp_kkt

#: The car with torque bounds and a torque-rate limit (tests/mpc/test_export_rate.py's "car_rate").
SCENARIO = dataclasses.replace(SCENARIOS["car_saturation"], torque_rate_limit=(0.02, 0.004))
#: The first step's QP fails osqp from N = 12 (N = 10 does not).
HORIZON = 12


def _functions(horizon: int, **options):
    """The problem of SCENARIO at ``horizon`` and its RTI Functions with ``options``."""
    config = dataclasses.replace(SCENARIO.mpc_config(), horizon=horizon)
    problem = TrackingProblem(SCENARIO.controller_model(), SCENARIO.path(), config)
    return problem, build_functions(problem, RTIBackend.options.validate(options, "rti"), RTIBackend.options)


@pytest.fixture(scope="module")
def first_qp():
    problem, fns = _functions(HORIZON)
    return (problem, fns, *first_step_qp(problem, fns, SCENARIO))


def test_auto_condenses_the_sparse_qp_with_its_path_rows(first_qp):
    problem, fns, *_ = first_qp
    lay = fns.transcription.layout
    assert lay.nslack > 0 and fns.rate is not None  # (soft steering rows besides the rate rows)
    assert fns.condense_path is not None and fns.rollout_path is not None
    assert fns.condense is None and fns.condense_rate is None
    assert fns.qp_solver == "osqp"  # (the sparse QP's plugin, kept for bounded_qp="sparse")
    # within the size limits: N <= 30, inputs and slacks <= 200
    assert lay.N <= build.CONDENSE_MAX_HORIZON and lay.N * (lay.nu + lay.nslack) <= build.DENSE_QP_MAX_VARIABLES


def test_a_qp_beyond_the_size_limit_keeps_the_conic_plugin(first_qp, monkeypatch):
    lay = first_qp[1].transcription.layout
    # one variable fewer allowed than this QP's inputs and slacks at N = 3: not condensed
    monkeypatch.setattr(build, "DENSE_QP_MAX_VARIABLES", 3 * (lay.nu + lay.nslack) - 1)
    _, large = _functions(3)
    assert large.condense_path is None and large.condense is None and large.condense_rate is None


def test_the_condensed_path_qp_is_optimal_and_within_the_bounds_where_osqp_was_not(first_qp):
    problem, fns, robot, x, qp = first_qp
    gains = qp["gains"][:fns.gains_size]
    off = np.zeros(problem.nu)
    Hz, gz, C, d, lo, hi = (v.copy() for v in Buffered(fns.condense_path)(gains, qp["H"], qp["q"], x,
                                                                           qp["w_lin"], qp["A"], qp["g"], off))
    n, m = gz.size, d.size
    Hz, C = Hz.reshape(n, n), C.reshape(m, n)  # (C row-major in the buffer)
    z, _, flag, _ = daqp.solve(Hz, gz, C, np.r_[hi, d], np.r_[lo, np.full(m, -np.inf)],
                               np.zeros(n + m, dtype=np.int32))
    assert flag == 1
    w, _ = (v.copy() for v in Buffered(fns.rollout_path)(gains, x, qp["w_lin"], z, qp["H"], qp["q"],
                                                         qp["cost_lin"]))
    dw = w - qp["w_lin"]
    # the sparse QP's KKT conditions at the rolled-out solution, multipliers of their own, whatever solved it
    residual, wrong_sign = sparse_qp_kkt(fns, qp, x, dw)
    assert residual <= 1e-9 * (1.0 + np.abs(qp["q"]).max()) and wrong_sign <= 1e-9
    ms = fns.transcription
    # the controller's check of a plan (mpc.backends.base.Backend.bound_tolerance): the torques within their
    # bounds to 1e-8 of the bound, here to 1e-15, and one of them on its bound
    tolerance = 1e-8 * problem.torque_limit
    excess = np.abs(w[ms.si] * problem.u_scale) - problem.torque_limit
    assert (excess <= 1e-15).all() and np.abs(excess).min() <= 1e-15
    # osqp on the sparse QP (the plugin of bounded_qp="sparse"): its solution fails the driver's KKT check
    # (here: primal residual 1.4e-5) or its torques exceed a bound by more than that tolerance (ADMM's accuracy;
    # at N = 20: 2.6e-10 N m): the step failed
    w_o, _, primal, dual = (v.copy() for v in Buffered(fns.feedback)(qp["w_lin"], qp["H"], qp["q"], qp["A"],
                                                                      qp["g"], x, off))
    kkt = primal[0] <= RTI_KKT_TOL and dual[0] <= RTI_KKT_TOL * (1.0 + np.abs(qp["q"]).max())
    assert not kkt or ((np.abs(w_o[ms.si] * problem.u_scale) - problem.torque_limit) > tolerance).any()


def test_a_short_closed_loop_of_the_car_with_a_rate_limit_does_not_fail():
    """N = 5, active_set_iter = 0 (every step with a bound active goes to the QP), 1 s: no failure with the
    condensed QP; osqp on the sparse QP fails steps of the same run (the path the condensed QP replaced)."""
    config = dataclasses.replace(SCENARIO.mpc_config(), horizon=5)
    runs = {}
    for method in ("auto", "sparse"):
        ctrl = NonlinearMPC(SCENARIO.controller_model(), SCENARIO.path(), config, solver="rti",
                            options={"bounded_qp": method, "active_set_iter": 0})
        messages, step = [], ctrl.step

        def recorded(x, t, disturbance=None, step=step, messages=messages):
            result = step(x, t, disturbance)
            messages.append(result.message)
            return result

        ctrl.step = recorded  # type: ignore[method-assign]
        runs[method] = (run_scenario(SCENARIO, ctrl, duration=1.0), messages)
    record, messages = runs["auto"]
    assert record.failures == 0 and all(s.ok for s in record.status)
    assert sum("sparse QP condensed with its path rows" in m for m in messages) >= 10
    record, messages = runs["sparse"]
    assert record.failures > 0 and any("QP KKT residuals" in m for m in messages)
