"""Benchmark: the exported RTI's C step against the Python RTI with codegen (``--controller lmpc``: the
exported LinearMPC's against the Python LMPC), back to back.

``python -m experiments.bench.export --scenarios offset,saturation`` exports each scenario's RTI
(``NonlinearMPC(..., solver="rti").export_c``; at the scenario's horizon, or ``--horizon``) into ``--out``
(default ``results/export``), builds it (``-O2``; minutes at N = 20; an export folder of the same version
is kept with its build), and, one scenario after another in this process:

- runs the export's example (``main.c``: the closed loop against the exported RK4 plant, ``--steps``
  steps (default: the scenario's, 909 in 30 s), times from ``clock_gettime``), in a tight loop and
  again with ``--evict`` MB (default 8) written between two steps (``main.c --evict``: the step with
  the caches another program's work leaves, as the binding's step in a Python closed loop finds them);
- runs the scenario (as many steps) in Python with the RTI compiled by CasADi
  (``options={"codegen": True}``) and with :class:`mpc.CompiledController` on the export (the binding),
  times from ``StepResult.solve_time``;

and prints the C step's median, p95 and max, the other medians (us), their ratios and the largest torque
difference of the two closed loops.
Times come from one process on a machine that may be shared: quote medians and ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mpc import CompiledController, LinearMPC, NonlinearMPC
from mpc.export import build_export

from ..report import render_table
from ..scenarios import SCENARIOS, run_scenario

#: ``--controller``: (the controller exported, the Python controller it is compared with), by scenario and
#: configuration.
_CONTROLLERS: dict[str, tuple[Callable[[Any, Any], Any], Callable[[Any, Any], Any]]] = {
    "rti": (lambda s, c: NonlinearMPC(s.controller_model(), s.path(), c, solver="rti"),
            lambda s, c: NonlinearMPC(s.controller_model(), s.path(), c, solver="rti", options={"codegen": True})),
    "lmpc": (lambda s, c: LinearMPC(s.controller_model(), s.path(), c),
             lambda s, c: LinearMPC(s.controller_model(), s.path(), c)),
}


def _version(folder: Path) -> str | None:
    try:
        return str(json.loads((folder / "export.json").read_text())["version"])
    except (OSError, ValueError, KeyError):
        return None


def _main_times(folder: Path, name: str, steps: int, evict_mb: float) -> dict[str, dict[str, float]]:
    """main.c's step times (us) by loop: "tight" and "evicted" (``evict_mb`` MB written between steps)."""
    out = subprocess.run([str(folder / f"{name}_main"), "--evict", repr(evict_mb), str(steps)],
                         capture_output=True, text=True, check=True).stdout
    times = {}
    for loop, start in (("tight", "step time"), ("evicted", "evicted step time")):
        line = next(row for row in out.splitlines() if row.startswith(start))
        parts = dict(part.strip().split(" ", 1) for part in line.split(":", 1)[1].split(","))
        times[loop] = {key: float(value.split()[0]) for key, value in parts.items()}
    return times


def bench_export(names: list[str], out: Path, steps: int | None = None, controller: str = "rti",
                 evict_mb: float = 8.0, horizon: int | None = None) -> list[dict]:
    """One row per scenario: the C step's median / p95 / max (main.c; and its median with ``evict_mb`` MB written
    between steps), the binding's and the Python controller's
    (the RTI with codegen, or the LinearMPC: ``controller`` "rti" or "lmpc") medians in us, and the largest
    torque difference of the binding's and Python's loops; ``steps`` steps each (None: the scenario's), at the
    scenario's horizon or ``horizon``."""
    if steps is not None and not (isinstance(steps, int) and steps >= 1):
        raise ValueError(f"steps={steps!r}: expected a positive whole number or None (the scenario's)")
    if horizon is not None and not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f"horizon={horizon!r}: expected a positive whole number or None (the scenario's)")
    rows = []
    out.mkdir(parents=True, exist_ok=True)
    c_name = f"wmr_{controller}"
    for scenario_name in names:
        s = SCENARIOS[scenario_name]
        folder = out / f"{scenario_name}_{controller}" if controller != "rti" else out / scenario_name
        exported, python_twin = _CONTROLLERS[controller]
        config = s.mpc_config() if horizon is None else dataclasses.replace(s.mpc_config(), horizon=horizon)
        source = exported(s, config)
        with tempfile.TemporaryDirectory(dir=out) as tmp:
            source.export_c(tmp, name=c_name)
            if _version(Path(tmp)) != _version(folder) or not (folder / f"lib{c_name}.so").exists():
                shutil.rmtree(folder, ignore_errors=True)
                shutil.copytree(tmp, folder)
                build_export(folder)
            else:  # the same library: the example's files (not in the version) copied where they changed
                for file in Path(tmp).iterdir():
                    target = folder / file.name
                    if file.is_file() and (not target.exists() or target.read_bytes() != file.read_bytes()):
                        shutil.copyfile(file, target)
        subprocess.run(["make", f"{c_name}_main"], cwd=folder, check=True, capture_output=True)
        n = s.steps() if steps is None else steps
        c_step = _main_times(folder, c_name, n, evict_mb)
        python = python_twin(s, config)
        py = run_scenario(s, python, duration=n * s.dt)
        binding = run_scenario(s, CompiledController(folder), duration=n * s.dt)
        py_us = 1e6 * float(np.median(py.solve_time))
        rows.append({"scenario": scenario_name, "c_median_us": c_step["tight"]["median"],
                     "c_p95_us": c_step["tight"]["p95"], "c_max_us": c_step["tight"]["max"],
                     "c_evicted_median_us": c_step["evicted"]["median"],
                     "binding_median_us": 1e6 * float(np.median(binding.solve_time)), "python_codegen_median_us": py_us,
                     "max_torque_difference_nm": float(np.abs(np.asarray(py.u_command)
                                                              - np.asarray(binding.u_command)).max()),
                     "failures": (py.failures, binding.failures)})
    return rows


def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m experiments.bench.export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", default="offset,saturation,car_offset,car_saturation",
                        help="comma-separated scenarios (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("results") / "export", help="export folders' parent")
    parser.add_argument("--controller", choices=tuple(_CONTROLLERS), default="rti",
                        help="the exported controller: the RTI (against Python with codegen) or the LinearMPC "
                             "(against the Python LMPC)")
    parser.add_argument("--evict", type=float, default=8.0, metavar="MB",
                        help="megabytes main.c writes between two steps in its second loop (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=None,
                        help="steps of each closed loop (default: the scenario's, 909 in 30 s)")
    parser.add_argument("--horizon", type=int, default=None, help="N (default: each scenario's)")
    args = parser.parse_args(argv)
    names = [n for n in args.scenarios.split(",") if n]
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        parser.error(f"unknown scenarios {unknown}: expected some of {', '.join(SCENARIOS)}")
    if not 0 < args.evict <= 4096:
        parser.error(f"--evict {args.evict}: expected megabytes in (0, 4096]")
    if args.steps is not None and args.steps < 1:
        parser.error(f"--steps {args.steps}: expected a positive whole number")
    if args.horizon is not None and args.horizon < 1:
        parser.error(f"--horizon {args.horizon}: expected a positive whole number")
    rows = bench_export(names, args.out, args.steps, args.controller, args.evict, args.horizon)
    cells = [[r["scenario"], f"{r['c_median_us']:.1f}", f"{r['c_p95_us']:.1f}", f"{r['c_max_us']:.1f}",
              f"{r['c_evicted_median_us']:.1f}",
              f"{r['binding_median_us']:.1f}",
              f"{r['python_codegen_median_us']:.1f}", f"{r['c_median_us'] / r['python_codegen_median_us']:.2f}",
              f"{r['binding_median_us'] / r['python_codegen_median_us']:.2f}",
              f"{r['max_torque_difference_nm']:.1e}", "{} / {}".format(*r["failures"])] for r in rows]
    python = "Python codegen median us" if args.controller == "rti" else "Python LMPC median us"
    print(render_table(["scenario", "C median us", "C p95 us", "C max us", f"C evicted ({args.evict:g} MB) median us",
                        "binding median us", python, "C / Python", "binding / Python", "max |du| N m",
                        "failures (Python / C)"], cells, "text", ["left"] + ["right"] * 10))
    return 0


if __name__ == "__main__":
    sys.exit(main())
