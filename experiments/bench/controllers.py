"""Benchmark: per-step controller time and tracking for every solver and horizon.

``python -m experiments bench`` runs the closed loop on the figure-eight from
the reference start offset by (+0.05 m, -0.05 m, +0.2 rad), on the nominal
CVODES plant, for each controller variant and horizon N, and prints per-step
controller time (median, p95, max), iterations, failures, the RMS position
error after the first 2 s and the closed-loop cost (relative to IPOPT's at
the same N). ``--torque-limit 1e-3`` benchmarks the ``saturation`` case (the
bound below what the reference needs, active on about half of the steps). It
writes the table as JSON. Times are wall-clock seconds inside
``step`` measured in one process; quote medians and ratios from one run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from models import figure_eight
from mpc import MPCConfig, TrackingProblem
from mpc.registry import VARIANTS, make_variant

from ..metrics import compute_metrics
from ..report import render_table
from ..runner import ClosedLoopRecord, run_closed_loop, sample_count, start_state
from ..scenarios import OFFSET


def closed_loop_cost(record: ClosedLoopRecord, problem: TrackingProblem) -> float:
    """Sum over the run of the MPCs' own stage cost |x - x_ref|_Q^2 + |u - u_ff|_R^2.

    Evaluated with ``stage_residual`` of :class:`mpc.TrackingProblem` (the same definition the
    controllers optimise), the angles of x moved into the branch of x_ref.
    """
    x = np.array(record.state[:-1])
    x_ref = np.asarray(record.reference_state[:-1])
    a = problem.angle_indices
    x[:, a] -= 2 * np.pi * np.round((x[:, a] - x_ref[:, a]) / (2 * np.pi))
    r = problem.stage_residual.map(record.steps)(x.T, (record.u_command / problem.u_scale).T, x_ref.T,
                                                 np.asarray(record.u_feedforward).T)
    return float(np.sum(np.square(np.asarray(r))))


def run_benchmark(variants: list[str], horizons: list[int], duration: float = 30.0,
                  progress=None, robot: str = "diff_drive", torque_limit: float | None = None) -> list[dict]:
    """One closed-loop run per (variant, N) on ``robot`` (a key of experiments.scenarios.ROBOTS).

    ``torque_limit`` (N m, every input; None: the robot's default) is the controllers' bound and the
    plant's actuator limit: 1e-3 is the ``saturation`` scenario's, where the bound is active.
    """
    from ..scenarios import ROBOTS

    kind = ROBOTS[robot]
    model, reference = kind.build(kind.params(), None), figure_eight()
    rows: list[dict[str, Any]] = []
    for N in horizons:
        config = MPCConfig(horizon=N, torque_limit=torque_limit)
        problem = TrackingProblem(model, reference, config)  # the cost every variant is scored with
        steps = sample_count(duration, config.dt)
        x0 = start_state(model, reference, OFFSET)
        for name in variants:
            t_build = time.perf_counter()
            ctrl = make_variant(name, model, reference, config)
            build_s = time.perf_counter() - t_build
            rec = run_closed_loop(ctrl, model, reference, steps, config.dt, x0=x0,
                                  torque_limit=problem.torque_limit, controller_label=name)
            m = compute_metrics(rec)
            ms = 1e3 * np.asarray(rec.solve_time)
            rows.append({
                "variant": name, "horizon": N, "steps": rec.steps,
                "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
                "max_ms": float(ms.max()), "iterations_median": float(np.median(rec.iterations)),
                "failures": rec.failures, "rms_position_error_after_2s_m": m.rms_position_error_after_2s_m,
                "max_abs_torque_nm": m.max_abs_torque_nm, "closed_loop_cost": closed_loop_cost(rec, problem),
                "build_s": build_s,
            })
            if progress is not None:
                progress(rows[-1])
    for row in rows:
        base = [r for r in rows if r["variant"] == "ipopt" and r["horizon"] == row["horizon"]]
        row["cost_vs_ipopt"] = row["closed_loop_cost"] / base[0]["closed_loop_cost"] if base else float("nan")
    for row in rows:
        n20 = [r for r in rows if r["variant"] == row["variant"] and r["horizon"] == 20]
        row["median_vs_N20"] = row["median_ms"] / n20[0]["median_ms"] if n20 else float("nan")
    return rows


def format_columns(columns: Sequence[tuple[str, str, Callable[[dict], Any]]], rows: Sequence[dict],
                   fmt: str = "text") -> str:
    """A table of ``rows`` in format ``fmt`` (:data:`experiments.report.TABLE_FORMATS`): per column a
    title, a format spec (``"<"`` aligns left, else right; ``".3f"`` the digits) and the row's value."""
    align = ["left" if spec.startswith("<") else "right" for _, spec, _ in columns]
    cells = [[format(value(r), spec.lstrip("<>^").lstrip("0123456789")) for _, spec, value in columns] for r in rows]
    return render_table([title for title, _, _ in columns], cells, fmt, align)


#: Columns of :func:`format_rows`.
BENCH_COLUMNS: tuple[tuple[str, str, Callable[[dict], Any]], ...] = (
    ("variant", "<", lambda r: r["variant"]), ("N", "d", lambda r: r["horizon"]),
    ("median ms", ".3f", lambda r: r["median_ms"]), ("p95 ms", ".3f", lambda r: r["p95_ms"]),
    ("max ms", ".3f", lambda r: r["max_ms"]), ("iters", ".1f", lambda r: r["iterations_median"]),
    ("fail", "d", lambda r: r["failures"]),
    ("rms>2s mm", ".4f", lambda r: 1e3 * r["rms_position_error_after_2s_m"]),
    ("cost/ipopt", ".4f", lambda r: r["cost_vs_ipopt"]), ("med/N20", ".2f", lambda r: r["median_vs_N20"]),
)


def format_rows(rows: list[dict], fmt: str = "text") -> str:
    """The benchmark records as a table in format ``fmt`` (``"text"``, ``"markdown"`` or ``"html"``)."""
    return format_columns(BENCH_COLUMNS, rows, fmt)


def _list(kind, choices=None):
    def parse(text: str):
        items = [kind(s) for s in text.split(",") if s.strip()]
        if choices is not None:
            bad = [s for s in items if s not in choices]
            if bad:
                raise argparse.ArgumentTypeError(f"unknown {bad}; valid: {', '.join(choices)}")
        return items
    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the ``bench`` subcommand."""
    parser.add_argument("--variants", type=_list(str, tuple(VARIANTS)), default=list(VARIANTS),
                        help=f"comma-separated, from {', '.join(VARIANTS)} (default: all)")
    parser.add_argument("--horizons", type=_list(int), default=[10, 20, 40, 80],
                        help="comma-separated horizons N (default: 10,20,40,80)")
    parser.add_argument("--duration", type=float, default=30.0, help="simulated seconds per run (default 30)")
    parser.add_argument("--robot", choices=("diff_drive", "car"), default="diff_drive",
                        help="the robot (default: diff_drive; car: the rear-wheel-drive car, its default weights)")
    parser.add_argument("--torque-limit", type=float, default=None,
                        help="torque bound of every input in N m, for the controllers and the plant (default: "
                             "the robot's; 1e-3: the saturation scenario's, below what the reference needs)")
    parser.add_argument("--out", default="results", help="output folder for bench.json (default: results/)")
    parser.add_argument("--format", choices=("text", "markdown"), default="text",
                        help="the table on the terminal: aligned text (default) or a markdown pipe table")
    parser.add_argument("--quiet", action="store_true", help="print nothing")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark from parsed arguments; returns the exit code."""
    if not args.duration > 0:
        print(f"--duration must be positive; got {args.duration}", file=sys.stderr)
        return 2
    if args.torque_limit is not None and not args.torque_limit > 0:
        print(f"--torque-limit must be positive; got {args.torque_limit}", file=sys.stderr)
        return 2
    if any(n < 1 for n in args.horizons):
        print(f"--horizons must be positive integers; got {args.horizons}", file=sys.stderr)
        return 2

    def progress(row):
        if not args.quiet:
            print(f"  {row['variant']:<12} N={row['horizon']:<3} median {row['median_ms']:.3f} ms",
                  file=sys.stderr, flush=True)

    rows = run_benchmark(args.variants, args.horizons, args.duration, progress, robot=args.robot,
                         torque_limit=args.torque_limit)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "bench" if args.robot == "diff_drive" else f"bench_{args.robot}"
    path = out / (f"{stem}.json" if args.torque_limit is None else f"{stem}_limit_{args.torque_limit:g}.json")
    path.write_text(json.dumps(rows, indent=2))
    if not args.quiet:
        print(format_rows(rows, args.format))
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))

