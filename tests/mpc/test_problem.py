"""The shared tracking problem's terminal weight against direct Riccati solutions (python-control)."""

import math

import casadi as ca
import control
import numpy as np
import pytest
from threadpoolctl import threadpool_info

from models import diff_drive, figure_eight, reference_from_expression
from mpc import MPCConfig, TrackingProblem
from mpc.problem import TERMINAL_GRID_STEP

MODEL = diff_drive()
CFG = MPCConfig()


def dare_at(problem: TrackingProblem, t: float) -> np.ndarray:
    """Stabilising DARE solution of the linearisation at the reference at t, solved here directly."""
    X, U = (np.asarray(a) for a in problem.horizon_reference(t))
    A, B = (np.asarray(m) for m in problem.jacobians(X[:, 0], U[:, 0]))
    return control.dare(A, B, problem.Q, problem.R)[0]


def blas_threads() -> list[tuple[str, int]]:
    return sorted((str(i["filepath"]), int(i["num_threads"])) for i in threadpool_info() if i["user_api"] == "blas")


def test_periodic_table_is_the_riccati_solution_at_the_horizon_end():
    before = blas_threads()
    pr = TrackingProblem(MODEL, figure_eight(), CFG)  # (its DAREs on one BLAS thread, the process's restored)
    assert blas_threads() == before
    for t in (0.0, 5 * TERMINAL_GRID_STEP, 17.0):  # grid points
        P = dare_at(pr, t)
        np.testing.assert_allclose(pr.terminal_matrix(t, 0.0), P, rtol=1e-9, atol=1e-9 * np.abs(P).max())
        np.testing.assert_allclose(pr.terminal_matrix(t + 30.0, 0.0), pr.terminal_matrix(t, 0.0), rtol=1e-12)
    t = 17.0 + 0.5 * TERMINAL_GRID_STEP  # between grid points: close to the exact solution, and PD
    P, P_exact = pr.terminal_matrix(t, 0.0), dare_at(pr, t)
    assert np.abs(P - P_exact).max() < 0.02 * np.abs(P_exact).max()
    assert np.linalg.eigvalsh(P).min() > 0
    assert np.abs(pr.terminal_matrix(0.0, 0.0) - pr.terminal_matrix(7.5, 0.0)).max() > 0.05 * np.abs(P).max()


def test_rotated_weight_is_exact_on_a_circle_given_without_its_period():
    """A circle has constant speed and curvature: the linearisation at a later point is the rotated one,
    so rotating the t = 0 solution must give the DARE solution there."""
    w = 2 * math.pi / 30
    ring = reference_from_expression(lambda t: ca.vertcat(1.1 + 0.5 * ca.cos(w * t), 0.9 + 0.5 * ca.sin(w * t)))
    pr = TrackingProblem(MODEL, ring, CFG)
    for t in (3.0, 11.7):
        phi = float(np.asarray(pr.horizon_reference(t)[0])[2, 0])
        P = dare_at(pr, t)
        np.testing.assert_allclose(pr.terminal_matrix(t, phi), P, rtol=1e-7, atol=1e-7 * np.abs(P).max())


def test_given_terminal_weight_is_used_as_is():
    Qt = np.diag([1.0, 2.0, 3.0, 4.0, 5.0])
    pr = TrackingProblem(MODEL, figure_eight(), MPCConfig(Q_terminal=Qt))
    np.testing.assert_allclose(pr.terminal_matrix(3.0, 1.0), Qt, atol=1e-12)


def test_terminal_residual_matches_the_weight():
    pr = TrackingProblem(MODEL, figure_eight(), CFG)
    x, xr, t = ca.SX.sym("x", 5), ca.SX.sym("xr", 5), ca.SX.sym("t")
    f = ca.Function("r", [x, xr, t], [ca.sumsqr(pr.terminal_residual(x, xr, t))])
    e = np.array([0.01, -0.02, 0.1, 0.03, -0.2])
    xr0 = np.array([1.0, 1.0, 0.5, 0.3, 0.1])
    assert float(f(xr0 + e, xr0, 12.3)) == pytest.approx(e @ pr.terminal_matrix(12.3, 0.5) @ e, rel=1e-12)
