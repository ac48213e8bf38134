"""Benchmark: the path-following MPC's RTI step against the tracking RTI's on the same route.

``python -m experiments.bench.path_following`` steps ``mpcc`` (RTI) and ``nmpc`` (RTI) alternately,
sample by sample, on the scenario ``route_follow`` (each against its own plant, from the same
offset start), so that the load of a shared machine falls on both alike, and prints each one's
step time (median, p95, max in ms), their median ratio, and the MPCC's lap time and largest
contouring error. Times come from one process on this machine: quote medians and ratios.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from models.integrate import Plant
from mpc.registry import ControllerSpec

from ..metrics import compute_metrics
from ..runner import start_state
from ..scenarios import SCENARIOS, run_scenario


def run_benchmark(scenario_name: str = "route_follow") -> dict[str, np.ndarray]:
    """Step times in ms of ``mpcc`` and ``nmpc`` (both RTI), stepped alternately on the scenario."""
    scenario = SCENARIOS[scenario_name]
    reference, model = scenario.path(), scenario.controller_model()
    specs = {"mpcc": ControllerSpec("mpcc", "rti"), "nmpc": ControllerSpec("nmpc", "rti")}
    controllers = {name: spec.build(model, reference, scenario.mpc_config()) for name, spec in specs.items()}
    plant = Plant(scenario.plant_model(), scenario.dt)
    x = {name: start_state(scenario.plant_model(), reference, scenario.initial_offset) for name in controllers}
    times: dict[str, list[float]] = {name: [] for name in controllers}
    for k in range(scenario.steps()):
        for name, controller in controllers.items():
            result = controller.step(x[name], k * scenario.dt)
            times[name].append(1e3 * result.solve_time)
            x[name] = plant.step(x[name], result.u)
    return {name: np.asarray(v) for name, v in times.items()}


def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m experiments.bench.path_following", description=__doc__)
    parser.add_argument("--scenario", default="route_follow", help="a scenario with path_following")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    times = run_benchmark(args.scenario)
    for name, v in times.items():
        print(f"{name} (rti): step median {np.median(v):.3f} ms, p95 {np.percentile(v, 95):.3f} ms, "
              f"max {v.max():.3f} ms")
    print(f"median ratio mpcc / nmpc: {np.median(times['mpcc']) / np.median(times['nmpc']):.2f}")
    metrics = compute_metrics(run_scenario(SCENARIOS[args.scenario], "mpcc", nmpc_solver="rti"))
    print(f"mpcc: lap {metrics.lap_time_s:.3f} s ({metrics.lap_time_over_optimal:.3f} of the least time), "
          f"largest contouring error after 2 s {1e3 * metrics.contour_error_max_m:.3f} mm, failures "
          f"{metrics.failures}, bound violations {metrics.bound_violations} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
