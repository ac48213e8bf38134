"""Benchmark: the path-following MPC's RTI step against the tracking RTI's on the same route.

``python -m experiments.bench.path_following`` steps ``mpcc`` (RTI) and ``nmpc`` (RTI) alternately,
sample by sample, on the scenario ``route_follow`` (each against its own plant, from the same
offset start), so that the load of a shared machine falls on both alike, and prints each one's
step time (median, p95, max in ms), their median ratio, and the MPCC's lap time and largest
contouring error (of a run of the scenario with the MPCC). ``--duration`` (s) and ``--horizon`` (N)
replace the scenario's (a run shorter than the lap has no lap time: nan). Times come from one process
on this machine: quote medians and ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from typing import Any

import numpy as np

from models.integrate import Plant
from mpc.registry import ControllerSpec

from ..metrics import compute_metrics
from ..runner import start_state
from ..scenarios import SCENARIOS, run_scenario


def run_benchmark(scenario_name: str = "route_follow", duration: float | None = None,
                  horizon: int | None = None) -> dict[str, np.ndarray]:
    """Step times in ms of ``mpcc`` and ``nmpc`` (both RTI, at the scenario's horizon or ``horizon``), stepped
    alternately on the scenario (for its duration or ``duration`` s)."""
    scenario = SCENARIOS[scenario_name]
    reference, model = scenario.path(), scenario.controller_model()
    specs = {"mpcc": ControllerSpec("mpcc", "rti"), "nmpc": ControllerSpec("nmpc", "rti")}
    config = _config(scenario, horizon)
    controllers = {name: spec.build(model, reference, config) for name, spec in specs.items()}
    plant = Plant(scenario.plant_model(), scenario.dt)
    x = {name: start_state(scenario.plant_model(), reference, scenario.initial_offset) for name in controllers}
    times: dict[str, list[float]] = {name: [] for name in controllers}
    for k in range(scenario.steps(duration)):
        for name, controller in controllers.items():
            result = controller.step(x[name], k * scenario.dt)
            times[name].append(1e3 * result.solve_time)
            x[name] = plant.step(x[name], result.u)
    return {name: np.asarray(v) for name, v in times.items()}


def _config(scenario: Any, horizon: int | None) -> Any:
    """The scenario's MPC configuration, at ``horizon`` when one is given (a positive whole number)."""
    if horizon is None:
        return scenario.mpc_config()
    if not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f"horizon={horizon!r}: expected a positive whole number or None (the scenario's)")
    return dataclasses.replace(scenario.mpc_config(), horizon=horizon)


def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m experiments.bench.path_following", description=__doc__)
    parser.add_argument("--scenario", default="route_follow", choices=sorted(SCENARIOS),
                        help="a scenario with path_following (default: %(default)s)")
    parser.add_argument("--duration", type=float, default=None, help="seconds of each run (default: the scenario's)")
    parser.add_argument("--horizon", type=int, default=None, help="N (default: the scenario's)")
    args = parser.parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        parser.error(f"--duration {args.duration}: expected a positive number of seconds")
    if args.horizon is not None and args.horizon < 1:
        parser.error(f"--horizon {args.horizon}: expected a positive whole number")
    start = time.perf_counter()
    scenario = SCENARIOS[args.scenario]
    times = run_benchmark(args.scenario, args.duration, args.horizon)
    for name, v in times.items():
        print(f"{name} (rti): step median {np.median(v):.3f} ms, p95 {np.percentile(v, 95):.3f} ms, "
              f"max {v.max():.3f} ms")
    print(f"median ratio mpcc / nmpc: {np.median(times['mpcc']) / np.median(times['nmpc']):.2f}")
    mpcc = ControllerSpec("mpcc", "rti").build(scenario.controller_model(), scenario.path(),
                                                _config(scenario, args.horizon))
    metrics = compute_metrics(run_scenario(scenario, mpcc, duration=args.duration))
    print(f"mpcc: lap {metrics.lap_time_s:.3f} s ({metrics.lap_time_over_optimal:.3f} of the least time), "
          f"largest contouring error after 2 s {1e3 * metrics.contour_error_max_m:.3f} mm, failures "
          f"{metrics.failures}, bound violations {metrics.bound_violations} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
