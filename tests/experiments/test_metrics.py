"""Metrics on hand-made records with known answers."""

import math

import numpy as np
import pytest

from experiments.metrics import BOUND_TOLERANCE, compute_metrics, heading_error, position_error
from experiments.runner import ClosedLoopRecord
from mpc.contract import Status

DT = 0.1


def make_record(K=50, error=None, heading_offset=0.0, u=None, solve_time=None, status=None, torque_bound=math.inf,
                clipped=None):
    """A straight-line reference along x at 1 m/s; the robot displaced by ``error`` (K + 1, 2)."""
    t = np.arange(K + 1) * DT
    ref = np.zeros((K + 1, 5))
    ref[:, 0], ref[:, 2], ref[:, 3] = t, 0.3, 1.0
    axle = ref.copy()
    if error is not None:
        axle[:, :2] += error
    axle[:, 2] += heading_offset
    zeros = np.zeros((K, 2))
    return ClosedLoopRecord(
        controller="test", scenario="hand", dt=DT, t=t, state=axle, output=axle, reference_output=ref,
        reference_state=ref, measured=axle[:-1], u_command=zeros if u is None else np.asarray(u, float),
        u_applied=zeros, disturbance=zeros, u_feedforward=zeros,
        clipped=np.zeros(K, bool) if clipped is None else clipped,
        status=tuple([Status.SOLVED] * K if status is None else status),
        solve_time=np.full(K, 1e-3) if solve_time is None else np.asarray(solve_time, float),
        iterations=np.zeros(K, int), cost=np.zeros(K), torque_limit=math.inf, torque_bound=torque_bound)


def test_constant_position_error_gives_that_error_everywhere():
    K = 40
    error = np.tile([0.003 * 0.6, -0.003 * 0.8], (K + 1, 1))  # 3 mm
    m = compute_metrics(make_record(K, error=error))
    for value in (m.rms_position_error_m, m.max_position_error_m, m.final_position_error_m,
                  m.rms_position_error_after_2s_m, m.max_position_error_after_2s_m):
        assert value == pytest.approx(3e-3, rel=1e-12)
    assert m.steps == K


def test_rms_and_the_window_after_two_seconds():
    K = 50  # t = 0 .. 5 s; t >= 2 s are samples 20..50 (31 samples)
    t = np.arange(K + 1) * DT
    size = np.where(t < 2.0 - 1e-9, 0.1, 0.002)
    size[-1] = 0.004
    m = compute_metrics(make_record(K, error=np.c_[np.zeros(K + 1), size]))
    assert m.rms_position_error_after_2s_m == pytest.approx(math.sqrt((30 * 0.002**2 + 0.004**2) / 31), rel=1e-12)
    assert m.rms_position_error_m == pytest.approx(math.sqrt((20 * 0.01 + 30 * 0.002**2 + 0.004**2) / 51),
                                                   rel=1e-12)
    assert m.max_position_error_m == pytest.approx(0.1)
    assert m.max_position_error_after_2s_m == pytest.approx(0.004)
    assert m.final_position_error_m == pytest.approx(0.004)


def test_heading_error_is_wrapped():
    rec = make_record(10, heading_offset=2 * np.pi + 0.1)
    np.testing.assert_allclose(heading_error(rec), 0.1, atol=1e-12)
    assert compute_metrics(rec).rms_heading_error_rad == pytest.approx(0.1, abs=1e-12)
    rec = make_record(10, heading_offset=-np.pi - 0.2)  # just past -pi: wraps to pi - 0.2
    np.testing.assert_allclose(heading_error(rec), np.pi - 0.2, atol=1e-12)


def test_effort_max_and_bound_violations():
    K = 20
    u = np.tile([1e-3, -2e-3], (K, 1))
    u[3] = [2.5e-3, 0.0]  # a violation
    u[7] = [0.0, -2.5e-3]  # another one, on the other wheel
    u[9] = [2e-3 * (1 + BOUND_TOLERANCE / 10), 0.0]  # within the solver tolerance: not counted
    m = compute_metrics(make_record(K, u=u, torque_bound=2e-3))
    assert m.control_effort == pytest.approx(float(np.sum(u**2)) * DT, rel=1e-12)
    assert m.control_effort == pytest.approx(DT * (17 * 5e-6 + 2 * 6.25e-6 + (2e-3 * (1 + 1e-7))**2), rel=1e-9)
    assert m.max_abs_torque_nm == pytest.approx(2.5e-3)
    assert m.bound_violations == 2


def test_clipped_samples_and_failures_are_counted():
    K = 10
    status = [Status.SOLVED] * K
    status[2], status[5], status[6] = Status.FAILED_FALLBACK, Status.INFEASIBLE_FALLBACK, Status.SOLVED_INEXACT
    clipped = np.zeros(K, bool)
    clipped[[1, 4, 8]] = True
    m = compute_metrics(make_record(K, status=status, clipped=clipped))
    assert m.failures == 2  # an inexact solve is usable
    assert m.clipped_samples == 3


def test_solve_time_statistics_in_milliseconds():
    K = 100
    m = compute_metrics(make_record(K, solve_time=np.arange(1, K + 1) * 1e-3))  # 1 .. 100 ms
    assert m.solve_time_median_ms == pytest.approx(50.5)
    assert m.solve_time_p95_ms == pytest.approx(95.05)  # linear interpolation between the 95th and 96th
    assert m.solve_time_max_ms == pytest.approx(100.0)


def test_position_error_is_the_axle_midpoint_distance():
    rec = make_record(5, error=np.tile([0.03, 0.04], (6, 1)))
    np.testing.assert_allclose(position_error(rec), 0.05, rtol=1e-12)


def test_a_run_shorter_than_the_settling_window_gives_nan():
    m = compute_metrics(make_record(10))  # 1 s
    assert math.isnan(m.rms_position_error_after_2s_m)
    assert m.rms_position_error_m == 0.0
