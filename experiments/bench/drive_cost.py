"""Benchmark: what the drive's compensation costs the RTI per step (issue 22).

``python -m experiments.bench.drive_cost`` runs the RTI (N = 20 by default) on
the figure-eight from the offset start of the comparison, five ways in one
process: plain, with dead-time compensation (the plant's drive acts 2 samples
late), with the torque-rate limit of the ``rate_limit`` scenario (0.02 N m/s,
the plant's applied changes counted against it), with both, and with the
actuator lag of the ``actuator_lag`` scenario (66 ms, modelled). The step
times come from the loops run in lockstep (each sample, each controller steps
once: the machine's noise falls on all of them alike), ``--rounds`` times,
pooled. It prints per variant the controller's step time (median, p95, max,
from ``StepResult.solve_time``: everything inside ``step``), the median's
ratio to the plain step's, the failures, the rate violations and the RMS
position error after 2 s.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from models import Plant, diff_drive, figure_eight
from mpc import MPCConfig, NonlinearMPC

from ..metrics import compute_metrics
from ..runner import run_closed_loop, sample_count, start_state
from ..scenarios import OFFSET

#: The ``delay`` scenario's input delay (2 samples of 33 ms), the ``rate_limit`` scenario's limit (N m/s) and
#: the ``actuator_lag`` scenario's time constant (2 samples).
DELAY, RATE_LIMIT, LAG = 2 * 0.033, 0.02, 2 * 0.033
#: (name, input delay, torque-rate limit, actuator time constant) of the variants.
VARIANTS = (("plain", 0.0, None, None), ("delay", DELAY, None, None), ("rate", 0.0, RATE_LIMIT, None),
            ("delay+rate", DELAY, RATE_LIMIT, None), ("lag", 0.0, None, LAG))


def run(horizon: int = 20, duration: float = 30.0, rounds: int = 2) -> list[dict[str, Any]]:
    """The variants' rows (module docstring).

    The step times come from ``rounds`` runs of the closed loops in lockstep (each sample, each
    controller steps once, on an RK4 plant with its drive), so that the machine's load falls on them
    alike; failures, rate violations and the error from one :func:`run_closed_loop` each (CVODES plant).
    """
    model, reference = diff_drive(), figure_eight()
    dt = MPCConfig().dt
    steps = sample_count(duration, dt)
    x0 = start_state(model, reference, OFFSET)
    controllers = {name: NonlinearMPC(model, reference, MPCConfig(horizon=horizon, input_delay=delay,
                                                                    torque_rate_limit=rate,
                                                                    actuator_time_constant=lag), solver="rti")
                   for name, delay, rate, lag in VARIANTS}
    times: dict[str, list[float]] = {name: [] for name, *_ in VARIANTS}
    for _ in range(rounds):
        plants, states = {}, {}
        for name, delay, rate, lag in VARIANTS:
            ctrl = controllers[name]
            ctrl.reset()
            ff0 = np.asarray(ctrl.problem.horizon_reference(0.0)[1])[:, 0]
            plants[name] = Plant(model, dt, "rk4", input_delay=delay, torque_rate_limit=rate,
                                 actuator_time_constant=lag, initial_input=ff0)
            states[name] = x0.copy()
        for k in range(steps):
            for name, *_ in VARIANTS:
                result = controllers[name].step(states[name], k * dt)
                times[name].append(1e3 * result.solve_time)
                states[name] = plants[name].step(states[name], result.u)
    rows: list[dict[str, Any]] = []
    for name, delay, rate, lag in VARIANTS:
        ctrl = controllers[name]
        rec = run_closed_loop(ctrl, model, reference, steps, dt, x0=x0, torque_limit=ctrl.problem.torque_limit,
                              input_delay=delay, torque_rate_bound=rate, actuator_time_constant=lag,
                              controller_label=f"rti-{name}")
        ms = np.asarray(times[name])
        m = compute_metrics(rec)
        rows.append({"variant": name, "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
                     "max_ms": float(ms.max()), "failures": int(rec.failures),
                     "rate_violations": m.rate_violations,
                     "rms_mm": 1e3 * m.rms_position_error_after_2s_m})
    plain = rows[0]["median_ms"]
    for row in rows:
        row["vs_plain"] = row["median_ms"] / plain
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench.drive_cost", description=__doc__.split("\n")[0])
    parser.add_argument("--horizon", type=int, default=20, help="N (default 20)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per run (default 30)")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds of the runs (default 2)")
    args = parser.parse_args(argv)
    rows = run(args.horizon, args.duration, args.rounds)
    print(f"RTI, N = {args.horizon}, figure-eight, offset start, {args.duration:g} s x {args.rounds} rounds")
    print(f"{'variant':<12}{'median ms':>10}{'p95 ms':>9}{'max ms':>9}{'x plain':>9}{'fail':>6}{'rate viol':>10}"
          f"{'rms>2s mm':>11}")
    for r in rows:
        viol = "-" if r["rate_violations"] is None else str(r["rate_violations"])
        print(f"{r['variant']:<12}{r['median_ms']:>10.3f}{r['p95_ms']:>9.3f}{r['max_ms']:>9.3f}{r['vs_plain']:>9.2f}"
              f"{r['failures']:>6d}{viol:>10}{r['rms_mm']:>11.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
