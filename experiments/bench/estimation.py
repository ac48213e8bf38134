"""Benchmark: per-update time and accuracy of the EKF and the MHE along the figure-eight.

``python -m experiments.bench.estimation`` runs the differential drive on the
figure-eight in closed loop: the nominal CVODES plant, a pose sensor (2 mm,
0.01 rad) at the axle midpoint, a torque disturbance (a step of (+1e-3,
-5e-4) N m from 10 s to 20 s plus white noise of 5e-5 N m), and a controller
(default the LTV MPC, ``lmpc``) given the estimate x_hat and d_hat of one
estimator (``--feedback``, default the EKF). The EKF and the MHE (M = 20 by
default) both process every sample, so they are timed and scored on the same
measurements and inputs. It prints, per estimator, the wall-clock time of
``update`` (``Estimate.solve_time``: median, p95, max in ms; the MHE's over
the samples after its window filled, when it solves its own problem) and the
RMS errors of position, heading and disturbance after the first second.
Times come from one process on this machine: quote medians and ratios.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from models import Plant, PoseSensor, diff_drive, figure_eight, sample_reference
from mpc import MPCConfig
from mpc.contract import Estimate
from mpc.estimation import ExtendedKalmanFilter, MovingHorizonEstimator
from mpc.registry import CONTROLLERS, make_controller

from .controllers import format_columns

#: The disturbance of the run: a step on [10 s, 20 s) and white noise held over each sample (N m).
STEP_TORQUE = (1e-3, -5e-4)
STEP_WINDOW = (10.0, 20.0)
NOISE_TORQUE = 5e-5
#: Errors are scored after this time (the estimators' start-up transient).
SCORE_AFTER = 1.0


def run_benchmark(duration: float = 30.0, horizon: int = 20, controller: str = "lmpc", feedback: str = "ekf",
                  seed: int = 0) -> list[dict[str, Any]]:
    """One closed-loop run; a row of timing statistics and RMS errors per estimator."""
    if feedback not in ("ekf", "mhe"):
        raise ValueError(f"feedback={feedback!r}: expected 'ekf' or 'mhe'")
    model, reference = diff_drive(), figure_eight()
    config = MPCConfig()
    dt = config.dt
    steps = int(round(duration / dt))
    times = np.arange(steps) * dt
    ctrl = make_controller(controller, model, reference, config)
    sensor = PoseSensor(position_std=2e-3, heading_std=0.01)
    measurement = sensor.on(model)
    x = sample_reference(model, reference, [0.0]).state[0]
    estimators: dict[str, ExtendedKalmanFilter | MovingHorizonEstimator] = {
        "ekf": ExtendedKalmanFilter.for_controller(ctrl, sensor, x0=x),
                  "mhe": MovingHorizonEstimator.for_controller(ctrl, sensor, x0=x, horizon=horizon)}
    plant = Plant(model, dt)
    rng = np.random.default_rng(seed)
    on = (times >= STEP_WINDOW[0]) & (times < STEP_WINDOW[1])
    disturbance = np.outer(on, STEP_TORQUE) + NOISE_TORQUE * rng.standard_normal((steps, model.nu))
    normals = rng.standard_normal((steps, measurement.ny))
    states = np.empty((steps, model.nx))
    results: dict[str, list[Estimate]] = {name: [] for name in estimators}
    u_prev = None
    ctrl.reset()
    for k in range(steps):
        states[k] = x
        y = measurement.measure(x, normals[k])
        for name, estimator in estimators.items():
            results[name].append(estimator.update(y, u_prev, float(times[k])))
        chosen = results[feedback][-1]
        u = np.asarray(ctrl.step(chosen.x, float(times[k]), disturbance=chosen.d).u, dtype=float)
        u_prev = u
        x = plant.step(x, u + disturbance[k])

    scored = times >= SCORE_AFTER
    rows = []
    for name, estimates in results.items():
        first = horizon - 1 if name == "mhe" else 0  # the MHE solves from its M-th sample on
        ms = 1e3 * np.array([e.solve_time for e in estimates[first:]])
        x_hat = np.array([e.x for e in estimates])
        d_hat = np.array([e.d for e in estimates])
        position = np.sqrt(np.sum((x_hat[:, :2] - states[:, :2]) ** 2, axis=1))[scored]
        rows.append({
            "estimator": name + (f" (M = {horizon})" if name == "mhe" else ""),
            "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max()),
            "rms_position_mm": 1e3 * float(np.sqrt(np.mean(position**2))),
            "rms_heading_mrad": 1e3 * float(np.sqrt(np.mean((x_hat[scored, 2] - states[scored, 2]) ** 2))),
            "rms_disturbance_mNm": 1e3 * float(np.sqrt(np.mean(np.sum((d_hat - disturbance)[scored] ** 2, axis=1)))),
            "bounded_qp_samples": sum("bounds active" in e.message for e in estimates),
            "fallback_samples": sum("EKF's estimate" in e.message for e in estimates),
        })
    return rows


def format_table(rows: list[dict[str, Any]], fmt: str = "text") -> str:
    """The rows as a table in format ``fmt`` (``"text"``, ``"markdown"`` or ``"html"``)."""
    return format_columns((
        ("estimator", "<", lambda r: r["estimator"]), ("median ms", ".4f", lambda r: r["median_ms"]),
        ("p95 ms", ".4f", lambda r: r["p95_ms"]), ("max ms", ".3f", lambda r: r["max_ms"]),
        ("pos mm", ".3f", lambda r: r["rms_position_mm"]), ("head mrad", ".2f", lambda r: r["rms_heading_mrad"]),
        ("d mNm", ".4f", lambda r: r["rms_disturbance_mNm"]), ("QP", "d", lambda r: r["bounded_qp_samples"]),
        ("fallb.", "d", lambda r: r["fallback_samples"]),
    ), rows, fmt)


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m experiments.bench.estimation [--duration S] [--horizon M] ...``."""
    parser = argparse.ArgumentParser(prog="python -m experiments.bench.estimation", description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=30.0, help="run length in s (default 30: one lap)")
    parser.add_argument("--horizon", type=int, default=20, help="the MHE's window M (default 20)")
    parser.add_argument("--controller", default="lmpc", choices=sorted(CONTROLLERS),
                        help="controller given the estimate (default lmpc)")
    parser.add_argument("--feedback", default="ekf", choices=("ekf", "mhe"),
                        help="whose estimate the controller gets (default ekf)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--format", choices=("text", "markdown"), default="text",
                        help="the table: aligned text (default) or a markdown pipe table")
    args = parser.parse_args(argv)
    rows = run_benchmark(args.duration, args.horizon, args.controller, args.feedback, args.seed)
    print(f"diff drive, figure-eight, {args.duration:g} s, pose sensor 2 mm / 0.01 rad, controller "
          f"{args.controller} on the {args.feedback.upper()} estimate; errors after {SCORE_AFTER:g} s")
    print(format_table(rows, args.format))
    return 0


if __name__ == "__main__":
    sys.exit(main())
