"""Benchmark of campaigns: closed-loop throughput per worker, Dask scaling and overhead, and the plant's cost.

``python -m experiments.bench.campaign`` (all three parts; ``--parts`` selects):

- ``throughput``: tasks of the example campaign ``mismatch`` (RTI with C code, the
  campaign plant; ``--example starts``: the RTI and the LMPC as exported C, whole closed
  loops in C; ``--compiled``: the controller as exported C, and so the whole closed loop
  in C, the drawn plant's too; ``--controller``) run one after
  another in this process, as one worker runs them: per-step controller time and
  closed-loop time per step (median, p95, max) and closed-loop steps per second, per-task
  setup included;
- ``scaling``: the same campaign (``--samples``, all its controllers) on a LocalCluster
  of 1 and of 2 worker processes: wall time and speed-up, and the task overhead
  (scheduling, serialisation, transfer): 1 - (sum of the tasks' own run times) /
  (workers x wall time), the clusters started and warmed up beforehand;
- ``plants``: cost per sample of each plant candidate (replaying the applied torques of
  CVODES-1e-12 runs) and, for the candidates the runner can build, the largest relative
  change of the tracking metrics against CVODES at 1e-12 on the built-in scenarios, over
  the metrics that a repeated run or a 1e-9 m change of the start leave within 1e-4.

Times are wall clock on this machine; quote them from one run.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from models.integrate import Plant
from mpc.registry import ControllerSpec

from ..campaign import EXAMPLES, load_campaign
from ..campaign.run import dask_client, run_campaign, run_sample
from ..campaign.spec import COMPILED_SOLVERS, CampaignSpec, PlantChoice, campaign_from_table
from ..errors import ConfigError
from ..scenarios import SCENARIOS

#: Metrics compared between plants (tracking errors and effort).
TRACKING_METRICS = ("rms_position_error_m", "max_position_error_m", "final_position_error_m",
                    "rms_position_error_after_2s_m", "max_position_error_after_2s_m", "rms_heading_error_rad",
                    "rms_heading_error_after_2s_rad", "control_effort")
#: Start offset change (m) whose effect on a metric is its floor: no plant is resolved below it.
NUDGE_M = 1e-9
#: Metrics whose floor reaches this relative change are not used to compare plants (a tenth of the 1e-3 target).
FLOOR_LIMIT = 1e-4
#: Plant candidates: label -> (method, Plant keyword arguments).
PLANT_CANDIDATES: dict[str, tuple[str, dict[str, Any]]] = {
    "cvodes(tol=1e-12)": ("cvodes", {}), "cvodes(tol=1e-10)": ("cvodes", {"tol": 1e-10}),
    "cvodes(tol=1e-08)": ("cvodes", {"tol": 1e-8}), "rk4(steps=1)": ("rk4", {}),
    "rk4(steps=2)": ("rk4", {"steps": 2}), "rk4(steps=4)": ("rk4", {"steps": 4}), "rk4(steps=8)": ("rk4", {"steps": 8}),
}


def _stats(values: Any) -> str:
    arr = np.asarray(values, dtype=float)
    return f"median {np.median(arr):.3f}  p95 {np.percentile(arr, 95):.3f}  max {arr.max():.3f}"


def compiled_campaign(spec: CampaignSpec) -> CampaignSpec:
    """``spec`` with each controller that can run as exported C set to its compiled twin (``options =
    {compiled = true}``: rti-c, lmpc-c); the others unchanged."""
    out = []
    for c in spec.controllers:
        solver = COMPILED_SOLVERS.get((c.name, c.solver))
        out.append(c if solver is None else ControllerSpec(c.name, solver, c.options))
    return replace(spec, controllers=tuple(out))


def throughput(samples: int, controller: str = "nmpc", compiled: bool = False,
               example: str = "mismatch") -> dict[str, Any]:
    """Tasks of the example campaign ``example`` for ``controller`` in this process (after one warm-up task);
    ``compiled``: with the controller as exported C (:func:`compiled_campaign`; the example ``starts`` has it
    so, and its whole closed loops run in C: :mod:`experiments.campaign.compiled_loop`)."""
    spec = load_campaign(EXAMPLES[example])
    if compiled:
        spec = compiled_campaign(spec)
    run_sample(spec, samples, controller)  # builds (and compiles) the controller: not timed
    step_ms: list[float] = []
    loop_ms: list[float] = []
    steps, busy = 0, 0.0
    for i in range(samples):
        row, record = run_sample(spec, i, controller)
        step_ms.extend(1e3 * record.solve_time)
        loop_ms.append(1e3 * row["run_time_s"] / record.steps)
        steps += record.steps
        busy += row["run_time_s"]
    out = {"example": example, "controller": controller, "plant": spec.plant.label, "runs": samples, "steps": steps,
           "steps_per_s": steps / busy, "controller_step_ms": step_ms, "closed_loop_step_ms": loop_ms}
    print(f"throughput: {example}, {controller} ({spec.controllers[spec.controller_names.index(controller)].solver}), "
          f"plant {spec.plant.label}, {samples} runs of {record.steps} steps in one process")
    print(f"  controller step [ms]:            {_stats(step_ms)}")
    print(f"  closed-loop time per step [ms]:  {_stats(loop_ms)}  (per run, setup included)")
    print(f"  {out['steps_per_s']:.0f} closed-loop steps/s per worker")
    return out


def _loop(samples: int, queue: Any) -> None:
    """Closed-loop steps per second of ``samples`` nmpc runs of the example campaign in this process."""
    spec = load_campaign(EXAMPLES["mismatch"])
    run_sample(spec, samples, "nmpc")
    start, steps = time.perf_counter(), 0
    for i in range(samples):
        steps += run_sample(spec, i, "nmpc")[1].steps
    queue.put(steps / (time.perf_counter() - start))


def machine_parallelism(samples: int = 8) -> float:
    """Throughput of two plain processes running at once over one alone (no Dask): what 2 cores give now."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    rates = []
    for copies in (1, 2):
        queue = ctx.Queue()
        procs = [ctx.Process(target=_loop, args=(samples, queue)) for _ in range(copies)]
        for proc in procs:
            proc.start()
        rates.append(sum(queue.get() for _ in procs))
        for proc in procs:
            proc.join()
    return rates[1] / rates[0]


def scaling(samples: int) -> dict[str, Any]:
    """The example campaign (``samples``) on 1 and on 2 local workers: wall times, speed-up, overhead.

    Also measures what the machine gives two processes at this moment (:func:`machine_parallelism`):
    a shared virtual machine's second core is not always a whole core.
    """
    spec = load_campaign(EXAMPLES["mismatch"]).with_samples(samples)
    warm = spec.with_samples(1)
    out: dict[str, Any] = {"samples": samples, "plant": spec.plant.label}
    out["machine_parallelism_before"] = machine_parallelism()
    print(f"scaling: two plain processes (no Dask) run {out['machine_parallelism_before']:.2f}x one's throughput")
    for workers in (1, 2):
        with dask_client(workers=workers) as client, tempfile.TemporaryDirectory() as tmp:
            run_campaign(warm, Path(tmp) / "warm", client=client, figures=False)  # builds the controllers
            client.run(_drop_none)
            result = run_campaign(spec, Path(tmp) / "run", client=client, figures=False)
        busy = sum(r["run_time_s"] for r in result.rows)
        out[f"wall_s_{workers}"] = result.elapsed_s
        out[f"overhead_{workers}"] = 1 - busy / (workers * result.elapsed_s)
        print(f"scaling: {len(result.rows)} tasks on {workers} worker(s): {result.elapsed_s:.2f} s wall, "
              f"{busy:.2f} s inside the tasks, overhead {100 * out[f'overhead_{workers}']:.1f} % of worker time")
    out["speedup"] = out["wall_s_1"] / out["wall_s_2"]
    out["machine_parallelism_after"] = machine_parallelism()
    print(f"  speed-up 2 workers / 1 worker: {out['speedup']:.2f}x; two plain processes afterwards: "
          f"{out['machine_parallelism_after']:.2f}x")
    return out


def _drop_none() -> None:
    """Nothing (a round trip to every worker, so that the timed campaign starts on idle workers)."""


def plants() -> dict[str, Any]:
    """Cost per sample of each plant candidate and the metric changes of those the runner can build.

    A metric's floor is its largest change when the reference plant's run is repeated on the reused
    controller (the campaign's situation) or its start is moved by :data:`NUDGE_M`; plants are
    compared over the metrics whose floor is below :data:`FLOOR_LIMIT` (the others, e.g. the LMPC's
    micrometre errors on the car, are listed with their floor and every candidate's change).
    """
    controllers = (("open_loop", None, None), ("nmpc", "rti", {"codegen": True}), ("lmpc", None, None))
    cost: dict[str, list[float]] = {label: [] for label in PLANT_CANDIDATES}
    worst: dict[str, tuple[float, str]] = {}
    noisy: dict[str, float] = {}
    unresolved: dict[str, dict[str, float]] = {}
    for name, scenario in SCENARIOS.items():
        for cname, solver, options in controllers:
            table: dict[str, Any] = {"scenario": name, "samples": 1, "controllers": [cname]}
            if solver is not None:
                table["controller"] = {cname: {"solver": solver, "options": options}}
            reference_spec = replace(campaign_from_table(table), plant=PlantChoice())
            reference, record = run_sample(reference_spec, 0, cname)
            repeat, _ = run_sample(reference_spec, 0, cname)
            dx, dy, dphi = scenario.initial_offset
            nudged = replace(reference_spec, scenario=replace(reference_spec.scenario,
                                                              initial_offset=(dx + NUDGE_M, dy, dphi)))
            moved, _ = run_sample(nudged, 0, cname)
            floor = {key: max(abs(other[key] - reference[key]) / abs(reference[key]) for other in (repeat, moved))
                     for key in TRACKING_METRICS}
            noisy.update({f"{name}/{cname} {key}": f for key, f in floor.items() if f >= FLOOR_LIMIT})
            changes: dict[str, dict[str, float]] = {}
            plant_model = scenario.plant_model()
            torque = np.asarray(record.u_applied) + np.asarray(record.disturbance)
            for label, (method, kwargs) in PLANT_CANDIDATES.items():
                plant = Plant(plant_model, scenario.dt, method=method, **kwargs)
                start = time.perf_counter()
                for k in range(record.steps):
                    plant.step(record.state[k], torque[k])
                cost[label].append((time.perf_counter() - start) / record.steps)
                try:
                    choice = PlantChoice(method, kwargs.get("steps", 1), kwargs.get("tol", 1e-12))
                except ConfigError:
                    continue  # the runner cannot build it
                row, _ = run_sample(replace(reference_spec, plant=choice), 0, cname)
                for key in TRACKING_METRICS:
                    rel = abs(row[key] - reference[key]) / abs(reference[key])
                    changes.setdefault(key, {})[label] = rel
                    if floor[key] < FLOOR_LIMIT and rel > worst.get(label, (-1.0, ""))[0]:
                        worst[label] = (rel, f"{name}/{cname} {key}")
            for key, f in floor.items():
                if f >= FLOOR_LIMIT:
                    unresolved[f"{name}/{cname} {key}"] = {"floor": f, **changes.get(key, {})}
    print("plants: cost per sample along the built-in scenarios' runs (3 controllers x 10 scenarios) and the")
    print("  largest relative change of a tracking metric against cvodes(tol=1e-12), over the resolved metrics")
    out: dict[str, Any] = {"unresolved": unresolved}
    base = np.mean(cost["cvodes(tol=1e-12)"])
    for label in PLANT_CANDIDATES:
        us = 1e6 * float(np.mean(cost[label]))
        change = worst.get(label)
        text = f"{change[0]:.1e} ({change[1]})" if change else "- (run_closed_loop takes no plant_steps / plant_tol)"
        print(f"  {label:18s} {us:7.1f} us/sample ({base / np.mean(cost[label]):.1f}x cheaper)  {text}")
        out[label] = {"us_per_sample": us, "worst_relative_change": None if change is None else change[0],
                      "where": None if change is None else change[1]}
    print(f"  unresolved: {len(unresolved)} of {len(SCENARIOS) * len(controllers) * len(TRACKING_METRICS)} metrics "
          f"change by {FLOOR_LIMIT:g} or more when the run is repeated or the start moved by {NUDGE_M:g} m "
          "(floor), with each candidate's change:")
    for where, values in sorted(unresolved.items(), key=lambda item: -item[1]["floor"]):
        print(f"    {where}: " + ", ".join(f"{k} {v:.1e}" for k, v in values.items()))
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m experiments.bench.campaign``."""
    parser = argparse.ArgumentParser(prog="python -m experiments.bench.campaign", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", default="throughput,scaling,plants",
                        help="comma-separated: throughput, scaling, plants (default: all)")
    parser.add_argument("--samples", type=int, default=32, help="samples of the throughput and scaling runs")
    parser.add_argument("--out", type=Path, default=Path("results/bench_campaign.json"))
    parser.add_argument("--controller", default="nmpc", help="the throughput's controller (default: nmpc)")
    parser.add_argument("--compiled", action="store_true",
                        help="the throughput with the controller as exported C (rti-c, lmpc-c)")
    parser.add_argument("--example", default="mismatch", choices=tuple(EXAMPLES),
                        help="the throughput's example campaign (default: mismatch; starts: compiled loops in C)")
    args = parser.parse_args(argv)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = sorted(set(parts) - {"throughput", "scaling", "plants"})
    if unknown or args.samples < 1:
        parser.error(f"unknown part(s) {unknown}" if unknown else "--samples must be positive")
    results: dict[str, Any] = {}
    if "throughput" in parts:
        results["throughput"] = throughput(args.samples, args.controller, args.compiled, args.example)
    if "scaling" in parts:
        results["scaling"] = scaling(args.samples)
    if "plants" in parts:
        results["plants"] = plants()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2, default=float) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
