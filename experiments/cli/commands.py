"""Command line: ``python -m experiments <command>`` (alias ``wmr-mpc``).

Commands:

- ``compare``: open loop, NMPC and linearised MPC on the scenarios; a table and
  ``summary.json``, ``summary.csv``, trajectories and figures in ``--out``;
- ``track``: one controller on one scenario, the same outputs;
- ``openloop``: the textbook's open-loop experiment (Example 2.11);
- ``bench``: per-step solver timings for every solver and horizon;
- ``campaign``: Monte-Carlo campaigns on Dask (robustness statistics over sampled scenarios).

``compare`` and ``track`` check everything they can before the first run (scenario files and their
references evaluated at t = 0, at most :data:`MAX_SAMPLES_PER_RUN` samples per run, an output folder
that can be created and written); a problem is one ``error:`` line and exit code 2. Their files are
written atomically, with the folder marked ``INCOMPLETE`` while they are (see
:mod:`experiments.compare`). Ctrl-C (SIGINT) is one ``interrupted:`` line on stderr saying what the
output folder holds, and exit code 130.
"""

from __future__ import annotations

import argparse
import atexit
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

from ..errors import Interrupted, RunError, UsageError
from ..limits import MAX_SAMPLES_PER_RUN
from .args import check_output_folder, name_list, positive_seconds
from .interrupts import InterruptWatch, caused_by_interrupt
from .progress import ProgressBar

if TYPE_CHECKING:  # the CLI imports the experiments lazily (fast --help)
    from ..compare import Run
    from ..scenarios import Scenario

_PROG = "python -m experiments"
#: Exit code after Ctrl-C (128 + SIGINT, as a shell reports it).
INTERRUPTED_EXIT_CODE = 130


def _scenarios(args: argparse.Namespace, names: Sequence[str] | None):
    """Scenarios named ``names`` (None: the built-in ones of ``--robot``, or the file's with --config)."""
    from dataclasses import replace

    from ..errors import ConfigError
    from ..scenario_files import load_scenarios
    from ..scenarios import SCENARIOS, scenarios_of

    known = dict(SCENARIOS)
    if args.config is not None:
        try:
            from_file = load_scenarios(args.config)
        except ConfigError as err:
            raise UsageError(str(err)) from None
        known.update(from_file)
        if names is None:
            names = list(from_file)
    names = list(scenarios_of(args.robot)) if names is None else names
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UsageError(f"unknown scenario(s) {', '.join(map(repr, unknown))}; valid: {', '.join(known)}")
    chosen = [known[n] for n in names]
    if args.seed is not None:
        chosen = [replace(s, seed=args.seed) for s in chosen]
    return chosen


def _controllers(names: Sequence[str] | None) -> list[str]:
    from ..scenarios import CONTROLLERS

    if names is None:
        return list(CONTROLLERS)
    unknown = [n for n in names if n not in CONTROLLERS]
    if unknown:
        raise UsageError(f"unknown controller(s) {', '.join(map(repr, unknown))}; valid: {', '.join(CONTROLLERS)}")
    return list(names)


def check_runs(scenarios: Sequence[Scenario], duration: float | None = None,
               max_samples: int = MAX_SAMPLES_PER_RUN) -> None:
    """Raise a UsageError naming the scenario unless each can run: its reference builds and is finite at
    t = 0, and a run has at most ``max_samples`` samples (``duration``: instead of the scenario's).
    """
    for scenario in scenarios:
        seconds = scenario.duration if duration is None else duration
        try:
            steps = scenario.steps(duration)
            scenario.path()  # builds the reference from reference_options and evaluates it at t = 0
        except ValueError as err:
            raise UsageError(f"scenario {scenario.name!r}: {err}") from None
        if steps > max_samples:
            where = "--duration" if duration is not None else "its duration"
            raise UsageError(f"scenario {scenario.name!r}: duration = {seconds:g} s ({where}) at dt = "
                             f"{scenario.dt:g} s is {steps:,} samples per run, more than the {max_samples:,} a run "
                             "may have (MAX_SAMPLES_PER_RUN); shorten the duration or lengthen dt")


def _run(args: argparse.Namespace, scenario_names: Sequence[str] | None,
         controller_names: Sequence[str] | None) -> int:
    from mpc.registry import CONTROLLERS as REGISTRY

    from ..compare import INCOMPLETE_MARKER, format_table, run_comparison, write_outputs
    from ..scenarios import SCENARIOS
    scenarios = _scenarios(args, scenario_names)
    controllers = _controllers(controller_names)
    if all(REGISTRY[c].follows_path for c in controllers) and not any(s.path_following for s in scenarios):
        followers = [s.name for s in SCENARIOS.values() if s.path_following]
        raise UsageError(f"{', '.join(controllers)} follow(s) a path: it runs on the scenarios with path_following "
                         f"(built in: {', '.join(followers)}); none of {', '.join(s.name for s in scenarios)} has it")
    if args.estimator == "none" and [c for c in controllers if REGISTRY[c].needs_state]:
        blind = [s.name for s in scenarios if s.sensor != "full"]
        if blind:
            raise UsageError(f"scenario(s) {', '.join(blind)} measure only part of the state (sensor "
                             f"{', '.join(sorted({s.sensor for s in scenarios if s.sensor != 'full'}))}); the "
                             "MPCs need a state estimate: use --estimator ekf or mhe (or leave it out)")
    check_runs(scenarios, args.duration)
    out = Path(args.out)
    check_output_folder(out)
    say = (lambda *a: None) if args.quiet else print
    show_bars = not args.quiet and sys.stderr.isatty()
    finished: list[Run] = []
    bars: list[ProgressBar] = []

    with InterruptWatch() as watch:
        def progress(label: str) -> Callable[[int, int], None]:  # called as a run starts (controller built)
            bar = ProgressBar(label) if show_bars else None
            if bar is not None:
                bars.append(bar)
            watch.deferring = True  # Ctrl-C ends the run after the current sample

            def step(done: int, total: int) -> None:
                watch.check()
                watch.deferring = done < total
                if bar is not None:
                    bar(done, total)
            return step

        def report(run: Run) -> None:
            watch.deferring = False
            watch.check()
            finished.append(run)
            m = run.metrics
            rms = m.rms_position_error_after_2s_m
            error = (f"RMS error after 2 s {1e3 * rms:.3g} mm" if math.isfinite(rms)
                     else "no RMS error after 2 s (shorter run)")
            on_path = ""  # a run along a path: its contouring error and lap time
            if math.isfinite(m.contour_error_max_m):
                on_path = f", contouring error after 2 s at most {1e3 * m.contour_error_max_m:.3g} mm"
                if math.isfinite(m.lap_time_over_optimal):
                    on_path += f", lap {m.lap_time_s:.3f} s ({m.lap_time_over_optimal:.3f} of the least time)"
            say(f"{run.record.scenario}/{run.record.controller}: {error}{on_path}, "
                f"median solve {m.solve_time_median_ms:.3g} ms, "
                f"failures {m.failures} ({run.build_time_s + run.run_time_s:.1f} s)")

        def interrupted(err: BaseException, what: str) -> Interrupted | None:
            if not watch.explains(err):
                return None
            if any(bar.open for bar in bars):
                sys.stderr.write("\n")  # end the progress bar's line
            return Interrupted(what)

        start = time.perf_counter()
        prepared: dict[str, bytes | None] = {}  # trajectories and figures the workers make between the runs
        try:
            runs = run_comparison(scenarios, controllers, nmpc_solver=args.nmpc_solver, duration=args.duration,
                                  store_predictions=args.animate, estimator=args.estimator,
                                  progress=progress, on_run=report, jobs=getattr(args, "jobs", 1), prepared=prepared)
            watch.check()
        except BaseException as err:
            stop = interrupted(err, f"during the runs ({len(finished)} finished): nothing written, {out} "
                                    "keeps its previous results")
            if stop is not None:
                raise stop from None
            if isinstance(err, RunError):  # a worker process killed: which pair, and what the folder holds
                raise RunError(f"{err}: nothing written, {out} keeps its previous results") from None
            raise
        elapsed = time.perf_counter() - start
        try:
            # a swallowed Ctrl-C here: all written
            files = write_outputs(runs, out, animate=args.animate, jobs=getattr(args, "jobs", 1), prepared=prepared)
        except BaseException as err:
            marked = (out / INCOMPLETE_MARKER).exists()
            stop = interrupted(err, f"while writing: the results in {out} are incomplete (marked by "
                                    f"{out / INCOMPLETE_MARKER})" if marked else
                               f"before writing: nothing written, {out} keeps its previous results")
            if stop is None:
                raise
            raise stop from None
        watch.deferring = True  # a Ctrl-C from here on only ends the command once it has printed
        say("")
        say(format_table([run.summary() for run in runs], args.format, args.columns))
        say(f"\n{len(runs)} run(s) in {elapsed:.1f} s; wrote {len(files)} files to {args.out}")
        if watch.requested:
            raise Interrupted(f"after writing: the results in {out} are complete")
    return 0


def _compare(args: argparse.Namespace) -> int:
    return _run(args, args.scenarios, args.controllers)


def _track(args: argparse.Namespace) -> int:
    return _run(args, [args.scenario], [args.controller])


def _openloop(args: argparse.Namespace) -> int:
    from ..textbook import run_openloop, write_openloop

    run = run_openloop(args.mode)
    files = write_openloop(run, Path(args.out))
    if not args.quiet:
        print(f"open loop ({args.mode}): {run.t.size} samples, t = 0..{run.t[-1]:.3f} s")
        print(f"  final position error {1e3 * run.final_error:.6g} mm")
        print(f"  max position error   {1e3 * run.max_error:.6g} mm")
        print(f"  max |torque|         {abs(run.torque).max():.6g} N m")
        if run.zoh_max_error is not None:
            print(f"  max position error with torques held over Ts (midpoint rule): "
                  f"{1e3 * run.zoh_max_error:.6g} mm")
        for f in files:
            print(f"  wrote {f}")
    return 0


def _add_run_options(p: argparse.ArgumentParser) -> None:
    from mpc.registry import NMPC_SOLVERS as SOLVERS

    from ..compare import COLUMN_SETS
    from ..scenarios import ESTIMATORS, ROBOTS

    p.add_argument("--config", type=Path, metavar="FILE",
                   help="TOML file of scenarios (keys: see experiments/scenario_files.py); they join the built-in "
                        "ones and are the default selection")
    p.add_argument("--nmpc-solver", choices=SOLVERS, default="rti",
                   help="solver of nmpc (default: rti, the real-time iteration; rti-c: the RTI exported to C, run "
                        "through "
                        "mpc.CompiledController; ipopt, fatrop, sqp: full solves)")
    p.add_argument("--robot", choices=tuple(ROBOTS), default="diff_drive",
                   help="whose built-in scenarios run by default (default: diff_drive; car: the car_* scenarios)")
    p.add_argument("--duration", type=positive_seconds, metavar="SECONDS",
                   help="simulate this long instead of the scenario's duration (at most "
                        f"{MAX_SAMPLES_PER_RUN:,} samples of the scenario's dt)")
    p.add_argument("--seed", type=int, help="seed for disturbances and noise (default: the scenario's)")
    p.add_argument("--estimator", choices=ESTIMATORS,
                   help="estimator between sensor and controller for every run (default: each scenario's own, "
                        "and compare adds the rows of its compare_estimators, e.g. nmpc+ekf)")
    p.add_argument("--out", default="results", help="output folder (default: results/); manifest.json, "
                                                     "written last, lists the run's files")
    p.add_argument("--animate", action="store_true", help="also write a GIF per run")
    p.add_argument("--quiet", action="store_true", help="print nothing (no table, no progress bar)")
    p.add_argument("--format", choices=("text", "markdown"), default="text",
                   help="the table on the terminal: aligned text (default) or a markdown pipe table")
    p.add_argument("--columns", choices=COLUMN_SETS, default="brief",
                   help="the table's columns: brief (default: errors, torques, bounds, solve times, failures) or "
                        "all; report.html and summary.csv in --out have all")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the CLI."""
    from ..scenarios import CONTROLLERS, SCENARIOS
    from ..textbook import OPENLOOP_MODES
    from .args import positive_int

    parser = argparse.ArgumentParser(prog=_PROG, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("compare", help="compare controllers on scenarios (the main job)",
                       description="Run the controllers on the scenarios; print a table and write results.")
    p.add_argument("--scenarios", type=name_list, metavar="A,B",
                   help=f"comma-separated scenarios (default: all of --robot): {', '.join(SCENARIOS)}")
    p.add_argument("--controllers", type=name_list, metavar="A,B",
                   help=f"comma-separated controllers (default: all): {', '.join(CONTROLLERS)}")
    p.add_argument("--jobs", type=positive_int, default=os.cpu_count() or 1, metavar="N",
                   help="processes running the (scenario, controller) pairs at once and drawing each scenario's "
                        "figures once its runs are done (default: one per core, "
                        "here %(default)s; 1: one after another in this process, with progress bars)")
    _add_run_options(p)
    p.set_defaults(func=_compare, parser=p)

    p = sub.add_parser("track", help="one controller on one scenario",
                       description="Run one controller on one scenario; print its metrics and write results.")
    p.add_argument("--controller", required=True, choices=CONTROLLERS)
    p.add_argument("--scenario", required=True, metavar="NAME",
                   help=f"a scenario: {', '.join(SCENARIOS)} (or one from --config)")
    _add_run_options(p)
    p.set_defaults(func=_track, parser=p)

    p = sub.add_parser("openloop", help="the textbook's open-loop experiment (Example 2.11)")
    p.add_argument("--mode", choices=OPENLOOP_MODES, default="book")
    p.add_argument("--out", default="results", help="output folder (default: results/)")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=_openloop, parser=p)

    from ..bench import controllers as bench

    p = sub.add_parser("bench", help="per-step solver timings for every solver and horizon",
                       description=bench.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bench.add_arguments(p)
    p.set_defaults(func=bench.run, parser=p)

    from . import campaign

    p = sub.add_parser("campaign", help="Monte-Carlo campaign on Dask: robustness statistics over sampled scenarios",
                       description=campaign.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    campaign.add_arguments(p)
    p.set_defaults(func=campaign.run, parser=p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (2 for bad names or files, 1 for a run stopped part-way,
    130 after Ctrl-C).

    Called as the program (``argv`` None: ``python -m experiments``, ``wmr-mpc``), a Ctrl-C after the
    command, while the process shuts down, is one line on stderr and exit code 130 too, never a
    traceback or a process killed by SIGINT (:class:`ProcessExit`).
    """
    if argv is not None:
        return _main(argv)
    ending = ProcessExit()
    try:
        code = _main(None)
    except SystemExit as stop:  # argparse: --help, or a usage error (printed)
        code = stop.code if isinstance(stop.code, int) else 0 if stop.code is None else 1
    finally:
        ending.begin()
    ending.code = code
    return code


class ProcessExit:
    """The end of the program after its command: Ctrl-C (SIGINT) is one ``interrupted`` line and exit
    code 130 until the process is gone.

    Made before the command runs, it registers its :meth:`finish` with :mod:`atexit` first, so that it
    runs last, after the exit handlers registered later (logging's, multiprocessing's joins of worker
    processes and release of their semaphores); :meth:`begin`, when the command has returned, installs
    the SIGINT handler, which covers the joins of threads and processes and those exit handlers;
    :meth:`finish` flushes the output and ends the process with :attr:`code` (``os._exit``) instead of
    the interpreter's teardown of modules, which restores SIGINT's default (a Ctrl-C there would kill
    the process).
    """

    def __init__(self) -> None:
        self.code: int | None = None
        atexit.register(self.finish)

    def begin(self) -> None:
        """Install the SIGINT handler (main thread only)."""
        try:
            signal.signal(signal.SIGINT, self._interrupted)
        except ValueError:  # not the main thread
            pass

    @staticmethod
    def _interrupted(signum: int, frame: object) -> None:
        try:
            os.write(2, b"interrupted: while exiting (the command had finished)\n")
        finally:
            os._exit(INTERRUPTED_EXIT_CODE)

    def finish(self) -> None:
        """Flush stdout and stderr and end the process with :attr:`code` (nothing when it is None: the
        command raised, the interpreter reports it)."""
        if self.code is None:
            return
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(self.code)


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")  # the CLI writes figures to files; library functions leave the backend alone
    try:
        return args.func(args)
    except UsageError as err:
        args.parser.error(str(err))  # exits with status 2
        return 2  # pragma: no cover
    except Interrupted as err:
        print(f"interrupted: {err}", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    except RunError as err:  # stopped part-way: what was kept is in the message
        print(f"{_PROG} {args.command}: error: {err}", file=sys.stderr)
        return 1
    except Exception as err:  # CasADi's SystemError around a KeyboardInterrupt, in any command
        if not caused_by_interrupt(err):
            raise
        print(f"interrupted ({type(err).__name__} around a KeyboardInterrupt)", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
