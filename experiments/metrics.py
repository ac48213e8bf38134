"""Figures of merit of a closed-loop run.

Position error is the distance between the plant's output point (the axle
midpoint of a differential drive, the rear-axle midpoint of a car) and the
reference, ``|p(t_k) - p_ref(t_k)|`` in m, at every sample t_0 .. t_K: the
output point is the point the reference describes (the flat output), whatever
coordinates the controller or the plant use. Heading error is
``phi(t_k) - phi_ref(t_k)`` wrapped to [-pi, pi). The indices of position and
heading come from the robot (recorded in the run).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from models.angles import wrap_angle
from models.path_projection import project_on_path

from .runner import ClosedLoopRecord

#: Relative tolerance on the torque bound: solvers may overshoot a bound by
#: their own tolerance (IPOPT relaxes bounds by 1e-8 relative).
BOUND_TOLERANCE = 1e-6
#: Absolute tolerance in N m of the count of rate violations (:func:`rate_violations`).
RATE_TOLERANCE = 1e-9
#: A sample is a collision when the clearance to an obstacle is below -COLLISION_TOLERANCE (m): the
#: constraints are soft with an exact penalty, met by the NLP solvers to about 1e-9 m, by the RTI to
#: about 1e-6 m and by the LMPC (first order along its plan) to about 1e-5 m.
COLLISION_TOLERANCE = 1e-5
#: The obstacle window of the error metric: from OBSTACLE_LEAD (s) before the first sample where the
#: reference comes within OBSTACLE_MARGIN (m) of touching an obstacle (an MPC sees it a horizon ahead)
#: to OBSTACLE_RECOVERY (s) after the last.
OBSTACLE_MARGIN = 0.1
OBSTACLE_LEAD = 1.0
OBSTACLE_RECOVERY = 3.0
#: An open path's lap ends when the output point first comes within LAP_TOLERANCE (m) of the path's end.
LAP_TOLERANCE = 0.005


@dataclass(frozen=True)
class Metrics:
    """Metrics of one run (units in the names).

    Attributes
    ----------
    rms_position_error_m, max_position_error_m, final_position_error_m : float
        Over all samples t_0 .. t_K.
    rms_position_error_after_2s_m, max_position_error_after_2s_m : float
        Over the samples with t_k >= 2 s (the transient excluded).
    rms_heading_error_rad, rms_heading_error_after_2s_rad : float
        Wrapped heading error.
    control_effort : float
        Integral of |u|^2 dt of the commanded torques in N^2 m^2 s (exact for
        torques held over each sample).
    max_abs_torque_nm : float
        Largest |commanded input| over all inputs.
    bound_violations : int
        Samples where a commanded input exceeds its ``torque_bound`` by more
        than :data:`BOUND_TOLERANCE` (relative).
    clipped_samples : int
        Samples where the plant's actuator clipped the command.
    solve_time_median_ms, solve_time_p95_ms, solve_time_max_ms : float
        Wall-clock time of the controller's ``step`` calls.
    failures : int
        Steps whose status is not ok (solver fallbacks).
    state_limit_violations : int
        Samples where a plant state lies outside the robot's own limits (a
        car's steering angle) by more than :data:`BOUND_TOLERANCE` (relative).
    max_state_limit_ratio : float
        Largest |state| / limit over the limited states (NaN: no limits).
    steps : int
        Number of samples K.
    rms_estimate_position_error_after_2s_m : float
        RMS distance between the estimated and the true output point for t_k >= 2 s (NaN: no estimator).
    estimator_time_median_ms, estimator_time_p95_ms, estimator_time_max_ms : float
        Wall-clock time of the estimator's updates (NaN: no estimator).
    skipped_measurements : int
        Measurements the estimator skipped (not finite).
    min_clearance_m : float
        Smallest distance of the robot's edge to an obstacle's edge or a wall (NaN: no obstacles).
    collisions : int
        Samples with a clearance below -:data:`COLLISION_TOLERANCE`.
    rms_position_error_outside_obstacles_m : float
        RMS position error for t_k >= 2 s outside the obstacles' windows (:func:`obstacle_window`;
        NaN: no obstacles).
    rate_violations : int
        Changes of the applied torque from one sample to the next (the drive's mean over each sample,
        per input) beyond ``torque_rate_bound * dt`` + :data:`RATE_TOLERANCE` N m (0 without a rate bound).
    contour_error_rms_m, contour_error_max_m : float
        Distance of the output point to the reference's geometric path (its projection on the
        path's spline, :func:`models.path_projection.project_on_path`) for t_k >= 2 s: the error
        across the path, whatever the timing (NaN: the reference is not a path's).
    lap_time_s : float
        An open path: the first t_k at which the output point is within :data:`LAP_TOLERANCE` of the
        path's end; a closed one: the first t_k at which the projected progress has grown by one
        length (NaN: not reached in the run, or no path).
    lap_time_over_optimal : float
        ``lap_time_s`` over the least time of the path under the timing's limits
        (``ClosedLoopRecord.optimal_duration``; NaN: no lap or no time-optimal timing).
    """

    rms_position_error_m: float
    max_position_error_m: float
    final_position_error_m: float
    rms_position_error_after_2s_m: float
    max_position_error_after_2s_m: float
    rms_heading_error_rad: float
    rms_heading_error_after_2s_rad: float
    control_effort: float
    max_abs_torque_nm: float
    bound_violations: int
    clipped_samples: int
    solve_time_median_ms: float
    solve_time_p95_ms: float
    solve_time_max_ms: float
    failures: int
    steps: int
    state_limit_violations: int = 0
    max_state_limit_ratio: float = float("nan")
    rms_estimate_position_error_after_2s_m: float = float("nan")
    estimator_time_median_ms: float = float("nan")
    estimator_time_p95_ms: float = float("nan")
    estimator_time_max_ms: float = float("nan")
    skipped_measurements: int = 0
    min_clearance_m: float = float("nan")
    collisions: int = 0
    rms_position_error_outside_obstacles_m: float = float("nan")
    rate_violations: int = 0
    contour_error_rms_m: float = float("nan")
    contour_error_max_m: float = float("nan")
    lap_time_s: float = float("nan")
    lap_time_over_optimal: float = float("nan")

    def as_dict(self) -> dict[str, float | int]:
        """The metrics as a plain dict (JSON-ready)."""
        return asdict(self)


def position_error(record: ClosedLoopRecord) -> np.ndarray:
    """Output-point position error (K + 1,) in m."""
    idx = list(record.position_indices)
    return np.hypot(*(record.output[:, idx] - record.reference_output[:, idx]).T)


def heading_error(record: ClosedLoopRecord) -> np.ndarray:
    """Heading error (K + 1,) in rad, wrapped to [-pi, pi)."""
    h = record.heading_index
    return wrap_angle(record.output[:, h] - record.reference_output[:, h])


def compute_metrics(record: ClosedLoopRecord, settle_time: float = 2.0) -> Metrics:
    """Metrics of ``record``; ``settle_time`` (s) starts the "after 2 s" window.

    A window with no samples (a run shorter than ``settle_time``) gives NaN.
    """
    pos, head = position_error(record), heading_error(record)
    late = record.t >= settle_time - 1e-9 * record.dt
    u = np.asarray(record.u_command)
    solve_ms = 1e3 * np.asarray(record.solve_time)
    bound = record.torque_bound * (1 + BOUND_TOLERANCE)
    limit_violations, limit_ratio = _state_limits(record)
    optional: dict[str, float | int] = {}  # the estimation and the obstacle metrics, where they apply
    if record.estimate_output is not None and record.estimator_time is not None:
        idx = list(record.position_indices)
        est_err = np.hypot(*(record.estimate_output[:, idx] - record.output[:-1, idx]).T)
        est_ms = 1e3 * np.asarray(record.estimator_time)
        optional = {"rms_estimate_position_error_after_2s_m": _rms(est_err[late[:-1]]),
                      "estimator_time_median_ms": float(np.median(est_ms)),
                      "estimator_time_p95_ms": float(np.percentile(est_ms, 95)),
                      "estimator_time_max_ms": float(est_ms.max()),
                      "skipped_measurements": int(np.count_nonzero(np.asarray(record.estimate_skipped)))}
    if record.obstacles:
        optional.update(_obstacle_metrics(record, pos, late))
    optional["rate_violations"] = rate_violations(record)
    if record.path is not None:
        optional.update(path_metrics(record, late))
    return Metrics(
        rms_position_error_m=_rms(pos),
        max_position_error_m=float(pos.max()),
        final_position_error_m=float(pos[-1]),
        rms_position_error_after_2s_m=_rms(pos[late]),
        max_position_error_after_2s_m=float(pos[late].max()) if late.any() else float("nan"),
        rms_heading_error_rad=_rms(head),
        rms_heading_error_after_2s_rad=_rms(head[late]),
        control_effort=float(np.sum(u**2) * record.dt),
        max_abs_torque_nm=float(np.abs(u).max()),
        bound_violations=int(np.count_nonzero(np.any(np.abs(u) > bound, axis=1))),
        clipped_samples=record.clipped_samples,
        solve_time_median_ms=float(np.median(solve_ms)),
        solve_time_p95_ms=float(np.percentile(solve_ms, 95)),
        solve_time_max_ms=float(solve_ms.max()),
        failures=record.failures,
        state_limit_violations=limit_violations,
        max_state_limit_ratio=limit_ratio,
        steps=record.steps,
        **optional,  # type: ignore[arg-type]
    )


def rate_violations(record: ClosedLoopRecord) -> int:
    """Sample-to-sample changes of the applied torque (per input) beyond the record's torque-rate bound
    times dt plus :data:`RATE_TOLERANCE` (0 without a bound)."""
    if record.torque_rate_bound is None or record.u_drive is None or record.steps < 2:
        return 0
    change = np.abs(np.diff(np.asarray(record.u_drive), axis=0))
    return int(np.count_nonzero(change > np.asarray(record.torque_rate_bound) * record.dt + RATE_TOLERANCE))


def clearance(record: ClosedLoopRecord) -> np.ndarray:
    """(K + 1,) smallest clearance in m to the record's obstacles at each sample (inf: none)."""
    out = np.full(record.t.size, np.inf)
    for obstacle in record.obstacles:
        out = np.minimum(out, obstacle.clearance(record.positions, record.t))
    return out


def obstacle_window(record: ClosedLoopRecord) -> np.ndarray:
    """(K + 1,) True inside an obstacle's window (:data:`OBSTACLE_LEAD`, :data:`OBSTACLE_MARGIN`,
    :data:`OBSTACLE_RECOVERY`)."""
    window = np.zeros(record.t.size, dtype=bool)
    for obstacle in record.obstacles:
        near = np.flatnonzero(obstacle.clearance(record.reference_positions, record.t) < OBSTACLE_MARGIN)
        for run in np.split(near, np.flatnonzero(np.diff(near) > 1) + 1):  # one window per pass
            if run.size:
                window |= (record.t >= record.t[run[0]] - OBSTACLE_LEAD) & \
                    (record.t <= record.t[run[-1]] + OBSTACLE_RECOVERY)
    return window


def _obstacle_metrics(record: ClosedLoopRecord, pos: np.ndarray, late: np.ndarray) -> dict[str, float | int]:
    c = clearance(record)
    return {"min_clearance_m": float(c.min()), "collisions": int(np.count_nonzero(c < -COLLISION_TOLERANCE)),
            "rms_position_error_outside_obstacles_m": _rms(pos[late & ~obstacle_window(record)])}


def path_metrics(record: ClosedLoopRecord, late: np.ndarray) -> dict[str, float]:
    """The contouring error over the samples ``late`` and the lap time of a run along a path (see :class:`Metrics`)."""
    path = record.path
    projection = project_on_path(path, record.positions)
    contour = projection.distance[late]
    if path.closed:
        progress = np.unwrap(projection.s, period=path.length)
        done = np.flatnonzero(progress - progress[0] >= path.length)
    else:
        end = np.asarray(path.position(path.length)).ravel()
        done = np.flatnonzero(np.hypot(*(record.positions - end).T) <= LAP_TOLERANCE)
    lap = float(record.t[done[0]]) if done.size else float("nan")
    return {"contour_error_rms_m": _rms(contour),
            "contour_error_max_m": float(contour.max()) if contour.size else float("nan"),
            "lap_time_s": lap,
            "lap_time_over_optimal": float("nan") if record.optimal_duration is None else lap / record.optimal_duration}


def _state_limits(record: ClosedLoopRecord) -> tuple[int, float]:
    """Violations of the robot's own state limits and the largest state / limit ratio."""
    x = np.asarray(record.state)
    lo = np.full(x.shape[1], -np.inf) if record.state_lower is None else np.asarray(record.state_lower)
    hi = np.full(x.shape[1], np.inf) if record.state_upper is None else np.asarray(record.state_upper)
    limited = np.isfinite(lo) | np.isfinite(hi)
    if not limited.any():
        return 0, float("nan")
    scale = np.where(np.isfinite(hi), np.abs(hi), np.abs(lo))[limited]
    over = np.any((x[:, limited] < lo[limited] - BOUND_TOLERANCE * scale)
                  | (x[:, limited] > hi[limited] + BOUND_TOLERANCE * scale), axis=1)
    ratio = np.maximum(np.where(np.isfinite(hi[limited]), x[:, limited] / np.abs(hi[limited]), 0.0),
                       np.where(np.isfinite(lo[limited]), -x[:, limited] / np.abs(lo[limited]), 0.0))
    return int(np.count_nonzero(over)), float(ratio.max())


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if values.size else float("nan")
