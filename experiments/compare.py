"""Compare controllers on scenarios: run them, summarise, write tables, trajectories and figures.

Files written by :func:`write_outputs` into the output folder:

- ``summary.json`` (a list of records, one per run, keys :data:`~experiments.result_files.SUMMARY_KEYS`
  then extras) and ``summary.csv`` (the same rows);
- ``<scenario>_<controller>.csv``: the trajectory of each run
  (:data:`~experiments.result_files.TRAJECTORY_HEADER`, one row per sample; inputs empty on the last);
- per scenario: ``<scenario>_paths.png``, ``<scenario>_position_error.png``,
  ``<scenario>_torques.png``, with estimators ``<scenario>_estimates.png`` (estimated against
  true state and disturbance); for all runs: ``solve_times.png``;
- with animations: ``<scenario>_<controller>.gif``;
- ``report.html`` (:func:`experiments.report.write_comparison_report`): the summary table, each
  scenario's description, settings and figures, the figures of all runs, the versions and the
  machine, in one self-contained file (the figures embedded);
- ``manifest.json`` (:data:`MANIFEST`), written last: ``{"files": [...], "runs": [...],
  "written": ...}``, the names of this run's files above (summaries first, as :func:`write_outputs`
  returns them), its runs (``<scenario>/<controller>``) and when it was written (UTC).

Every file is written atomically: to a temporary name in the folder (``.<name>.partial-<pid>.<ext>``),
then renamed onto its final name (``os.replace``), so no file is ever half written. The marker
``INCOMPLETE`` (:data:`INCOMPLETE_MARKER`, naming the run) is written first and removed last; the
previous manifest is removed after it; trajectories and figures follow, then the summaries and the new
manifest. An interrupted write thus leaves the previous complete set or a folder marked incomplete: the
folder holds a complete run exactly when ``manifest.json`` is there and ``INCOMPLETE`` is not, and the
manifest lists that run's files (files of earlier runs with other names are left alone). Atomic
against an interruption, not against a power cut (no fsync).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import signal
import tempfile
import time
import warnings
from collections import Counter, deque
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import partial
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from mpc.registry import ControllerSpec

from .animate import animate_run
from .controller_cache import ControllerCache, cache_key
from .errors import RunError
from .metrics import Metrics, compute_metrics
from .plots import plot_estimates, plot_limited_states, plot_paths, plot_position_error, plot_solve_times, plot_torques
from .report import render_table, write_comparison_report
from .result_files import SUMMARY_KEYS as SUMMARY_KEYS
from .result_files import TRAJECTORY_HEADER as TRAJECTORY_HEADER
from .result_files import atomic_path as atomic_path
from .result_files import trajectory_csv as trajectory_csv
from .result_files import trajectory_header as trajectory_header
from .result_files import write_summary_csv as write_summary_csv
from .result_files import write_summary_json as write_summary_json
from .result_files import write_trajectory as write_trajectory
from .runner import ClosedLoopRecord, ProgressCallback
from .scenarios import UNCOMPENSATED, Scenario, run_scenario

#: Columns of :func:`format_table`: title, summary key and format (``"milli"``: the value x 1e3, mm or mN m).
SUMMARY_COLUMNS = (
    ("scenario", "scenario", "{}"), ("controller", "controller", "{}"),
    ("RMS err [mm]", "rms_position_error_m", "milli"),
    ("RMS err >2s [mm]", "rms_position_error_after_2s_m", "milli"),
    ("max err [mm]", "max_position_error_m", "milli"), ("final err [mm]", "final_position_error_m", "milli"),
    ("RMS heading [rad]", "rms_heading_error_rad", "{:.3g}"), ("effort [N²m²s]", "control_effort", "{:.3g}"),
    ("max |u| [mN m]", "max_abs_torque_nm", "milli"), ("bound viol.", "bound_violations", "{}"),
    ("clipped", "clipped_samples", "{}"), ("solve med [ms]", "solve_time_median_ms", "{:.3g}"),
    ("p95 [ms]", "solve_time_p95_ms", "{:.3g}"), ("max [ms]", "solve_time_max_ms", "{:.3g}"),
    ("estimator med [ms]", "estimator_time_median_ms", "{:.3g}"),
    ("max state / limit", "max_state_limit_ratio", "{:.3f}"),
    ("rate viol.", "rate_violations", "{}"), ("contour max [mm]", "contour_error_max_m", "milli"),
    ("lap / least time", "lap_time_over_optimal", "{:.3f}"),
    ("failures", "failures", "{}"), ("steps", "steps", "{}"),
)
#: The keys of :data:`SUMMARY_COLUMNS` in the brief table (the terminal's default, the README's): what
#: tells the controllers apart; ``report.html`` and ``summary.csv`` have every column.
BRIEF_COLUMNS = ("scenario", "controller", "rms_position_error_after_2s_m", "max_position_error_m",
                 "max_abs_torque_nm", "bound_violations", "clipped_samples", "solve_time_median_ms",
                 "solve_time_p95_ms", "estimator_time_median_ms", "rate_violations", "contour_error_max_m",
                 "failures")
#: Which columns a table shows: every one, or :data:`BRIEF_COLUMNS`.
COLUMN_SETS = ("brief", "all")
#: The environment variables that size the thread pools of numpy's and scipy's BLAS (OpenBLAS, MKL,
#: Accelerate) and of OpenMP, read once as a process loads them (the list of joblib's loky).
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                    "NUMEXPR_NUM_THREADS")
#: Marker file in an output folder while :func:`write_outputs` writes it (removed when done).
INCOMPLETE_MARKER = "INCOMPLETE"
#: The list of files of the run in an output folder, written last by :func:`write_outputs`.
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class Run:
    """One finished run: its record, metrics and the setting it came from.

    Attributes
    ----------
    scenario : Scenario
    record : ClosedLoopRecord
    metrics : Metrics
    controller_class : str
        The controller's own name (e.g. ``nmpc-ipopt``).
    build_time_s, run_time_s : float
        Wall-clock seconds to build the controller and to run the loop.
    """

    scenario: Scenario
    record: ClosedLoopRecord
    metrics: Metrics
    controller_class: str
    build_time_s: float
    run_time_s: float

    def summary(self) -> dict[str, object]:
        """The summary row: :data:`~experiments.result_files.SUMMARY_KEYS` first, then extras."""
        m = self.metrics.as_dict()
        row: dict[str, object] = {"controller": self.record.controller, "scenario": self.record.scenario}
        row.update({k: m[k] for k in SUMMARY_KEYS[2:]})
        row.update({k: v for k, v in m.items() if k not in row})
        row.update({"controller_class": self.controller_class, "dt_s": self.record.dt,
                    "duration_s": self.record.steps * self.record.dt,
                    "torque_limit_nm": _per_input(self.record.torque_limit),
                    "torque_bound_nm": _per_input(self.record.torque_bound), "seed": self.record.seed,
                    "build_time_s": self.build_time_s, "run_time_s": self.run_time_s})
        return row


def _per_input(values: np.ndarray) -> float | list[float]:
    """One number when every input has the same value, else one per input."""
    values = np.asarray(values, dtype=float)
    return float(values[0]) if np.all(values == values[0]) else [float(v) for v in values]


def run_comparison(
    scenarios: Sequence[Scenario],
    controllers: Sequence[str],
    *,
    nmpc_solver: str = "ipopt",
    duration: float | None = None,
    store_predictions: bool = False,
    estimator: str | None = None,
    progress: Callable[[str], ProgressCallback | None] | None = None,
    on_run: Callable[[Run], None] | None = None,
    jobs: int = 1,
    prepared: dict[str, bytes | None] | None = None,
) -> list[Run]:
    """Run every controller on every scenario (the list in scenario-major order); a path-following
    controller (``mpcc``) only on the scenarios with ``path_following``.

    Parameters
    ----------
    estimator : str, optional
        One of :data:`experiments.scenarios.ESTIMATORS` for every run. None:
        each scenario's own estimator, and for the controllers that use the
        state also the scenario's ``compare_estimators`` (rows labelled
        ``<controller>+<estimator>``). Open loop, which does not use the
        state, runs without one.
    progress : callable, optional
        ``progress(label)`` returns the progress callback of the run labelled
        ``"<scenario>/<controller>"`` (or None). Not called with ``jobs`` > 1.
    on_run : callable, optional
        Called with each finished :class:`Run` (with ``jobs`` > 1 in the order they finish).
    jobs : int
        Processes that run the (scenario, controller) pairs at once (spawned: a script calling this
        with jobs > 1 needs ``if __name__ == "__main__":``; an error in a run is raised here and
        stops the others). 1: one after another in this process. The runs' times are each measured
        in its own process, the processes sharing the machine. In each process a controller is built
        once per setting (model, reference, config, solver and options) and reset for the next run that
        shares it (:mod:`experiments.controller_cache`; its ``build_time_s`` is then 0), for this call only.
    prepared : dict, optional
        With ``jobs`` > 1, filled with the contents of the trajectory CSVs and PNG figures of
        :func:`write_outputs` (file name -> the bytes, None for a figure with nothing to draw) that the
        worker processes make while the runs go on: a scenario's as soon as its runs have finished
        (before the next pair starts), the solve times' at the end. Give it to :func:`write_outputs`
        with the runs returned; nothing is written here. Untouched with ``jobs`` = 1.
    """
    # a path-following controller runs on the scenarios made for it (Scenario.path_following) only
    pairs = [(scenario, name) for scenario in scenarios for name in controllers
             if scenario.path_following or not ControllerSpec(name).follows_path]
    settings: dict[str, Any] = {"nmpc_solver": nmpc_solver, "duration": duration,
                                "store_predictions": store_predictions, "estimator": estimator}
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive number of processes; got {jobs!r}")
    if jobs == 1 or len(pairs) <= 1:
        runs, built = [], ControllerCache()  # this call's controllers, dropped when it returns
        for scenario, name in pairs:
            for run in _pair_runs(scenario, name, built, progress=progress, **settings):
                runs.append(run)
                if on_run is not None:
                    on_run(run)
        return runs
    results: list[list[Run]] = [[] for _ in pairs]
    before = set(multiprocessing.active_children())
    context = multiprocessing.get_context("spawn")
    # (pair index, worker pid) as each pair starts: who ran what. A pipe, not a queue: no semaphore to
    # leak, and each message is one write shorter than PIPE_BUF, atomic among the writers.
    started, report_start = context.Pipe(duplex=False)
    pool = ProcessPoolExecutor(min(jobs, len(pairs)), mp_context=context, initializer=_start_worker,
                               initargs=(report_start,))
    workers: set[Any] = set()
    finished: set[int] = set()
    count = min(jobs, len(pairs))
    waiting = deque(enumerate(pairs))  # pairs not yet submitted, in order
    # files to make, before the pairs: (what of: a scenario, or all runs; the (file name, maker) pairs)
    drawings: deque[tuple[str, list[tuple[str, Callable[[], bytes | None]]]]] = deque()
    drawn_for: list[str] = []  # what each drawing submitted is of, in order
    drawn: set[int] = set()  # the drawings finished (their indices)
    unfinished = Counter(scenario.name for scenario, _ in pairs)
    running: dict[Future, int] = {}  # a worker's task: its pair index, or -1 - k for drawing k

    def submit() -> None:
        if drawings:
            index, (what, files) = -1 - len(drawn_for), drawings.popleft()
            drawn_for.append(what)
            running[pool.submit(_prepare, files, index)] = index
        else:
            index, (scenario, name) = waiting.popleft()
            running[pool.submit(_pair_run_list, scenario, name, settings, index)] = index

    try:
        with worker_threads(count):  # the pool starts a process for each of the first tasks
            for _ in range(count):
                submit()
        workers = set(multiprocessing.active_children()) - before
        while running:  # one task per worker: a drawing that becomes ready goes before the pairs waiting
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                index = running.pop(future)
                if index < 0:
                    assert prepared is not None
                    prepared.update(future.result())
                    drawn.add(index)
                    continue
                results[index] = future.result()
                finished.add(index)
                for run in results[index]:
                    if on_run is not None:
                        on_run(run)
                name = pairs[index][0].name
                unfinished[name] -= 1
                if prepared is not None and unfinished[name] == 0:
                    records = [run.record for i, (scenario, _) in enumerate(pairs) if scenario.name == name
                               for run in results[i]]
                    drawings.append((name, [(_trajectory_name(r), partial(trajectory_csv, r)) for r in records] +
                                     [(f, partial(_png, plot)) for f, plot in _scenario_plots(name, records)]))
                if prepared is not None and len(finished) == len(pairs):
                    everything = [run.record for pair_runs in results for run in pair_runs]
                    drawings.append(("all runs", [(f, partial(_png, plot)) for f, plot in _summary_plots(everything)]))
            while len(running) < count and (drawings or waiting):
                submit()
    except BaseException as err:
        # Ctrl-C, an error in a run or in on_run: the other runs stop (the workers ignore SIGINT)
        pool.shutdown(wait=False, cancel_futures=True)
        for process in set(multiprocessing.active_children()) - before:
            process.terminate()
        if isinstance(err, BrokenProcessPool):
            killed = _killed_worker(workers, started, finished | drawn, pairs, drawn_for)
            if killed is not None:
                raise RunError(killed) from None
            raise RuntimeError(f"a worker process of run_comparison(jobs={jobs}) ended before its runs did "
                               f"({err}); a script that calls it with jobs > 1 must do so under "
                               "'if __name__ == \"__main__\":' (the workers are spawned and import it), or "
                               "use jobs=1") from err
        raise
    finally:
        report_start.close()
        started.close()
    pool.shutdown()
    return [run for pair_runs in results for run in pair_runs]


def _killed_worker(workers: set[Any], started: Any, finished: set[int], pairs: Sequence[tuple[Scenario, str]],
                   drawn_for: Sequence[str]) -> str | None:
    """What a worker killed by a signal was running (a message), or None when no worker was (one that
    exited at start: a script without a main guard). ``drawn_for[k]``: what drawing k (index -1 - k) was of."""
    for process in workers:
        process.join(5)  # terminated above; its exit code tells how it ended
    running: dict[int, int] = {}  # pid -> the pair it started last (-1 - k: drawing k)
    while started.poll():
        index, pid = started.recv()
        running[pid] = index
    # the pool stops the other workers with SIGTERM once one is gone: the culprit ended otherwise
    if any(p.exitcode is not None and p.exitcode >= 0 for p in workers):
        return None  # a worker exited by itself (at start: the script's missing main guard)
    ends = {p.pid: p.exitcode for p in workers if p.exitcode is not None and p.exitcode < 0}
    culprits = [pid for pid, code in ends.items() if code != -signal.SIGTERM] or \
        [pid for pid in ends if running.get(pid) is not None and running[pid] not in finished] or list(ends)
    if not culprits:
        return None
    pid = culprits[0]
    code = ends[pid]
    try:
        how = f"killed by {signal.Signals(-code).name}"
    except ValueError:
        how = f"killed by signal {-code}"
    index = running.get(pid)
    if index is None or index in finished:
        what = "before it started a run"
    elif index < 0:
        what = f"while making the figures and trajectories of {drawn_for[-1 - index]}"
    else:
        what = f"while running {pairs[index][0].name}/{pairs[index][1]}"
    others = sorted(f"{pairs[i][0].name}/{pairs[i][1]}" for p, i in running.items()
                    if p != pid and i >= 0 and i not in finished)
    stopped = f"; stopped with it: {', '.join(others)}" if others else ""
    return f"a worker process (pid {pid}) ended abruptly ({how}) {what}{stopped}"


def _pair_runs(scenario: Scenario, name: str, built: ControllerCache, *, nmpc_solver: str, duration: float | None,
               store_predictions: bool, estimator: str | None,
               progress: Callable[[str], ProgressCallback | None] | None = None) -> Iterator[Run]:
    """The runs of controller ``name`` on ``scenario``: one per estimator (see :func:`run_comparison`)."""
    kinds: tuple[str, ...] = (estimator,) if estimator is not None else \
        tuple(dict.fromkeys((scenario.estimator, *scenario.compare_estimators)))
    spec = ControllerSpec(name).with_solver(nmpc_solver)
    # with a drive: compensated (row "nmpc") and not (row "nmpc-uncompensated"), for the MPCs that model it
    compensations = scenario.compensations if spec.compensates_drive else (True,)
    for compensated in compensations:
        for kind in kinds:
            model, path, config = scenario.controller_model(), scenario.path(), scenario.mpc_config(compensated)
            key = cache_key(spec.name, spec.solver, sorted(spec.options.items()), model, path, config)
            controller, build_s = built.checkout(key, partial(spec.build, model, path, config))
            try:
                if not getattr(controller, "needs_state", True):  # open loop runs once, without estimator
                    if kind != kinds[0]:
                        continue
                    kind = "none"
                label = (name if compensated else f"{name}{UNCOMPENSATED}") + ("" if kind == "none" else f"+{kind}")
                start = time.perf_counter()
                record = run_scenario(scenario, controller, duration=duration, store_predictions=store_predictions,
                                      label=label, estimator=kind, compensated=compensated,
                                      progress=None if progress is None else progress(f"{scenario.name}/{label}"))
                run_s = time.perf_counter() - start
            finally:
                built.checkin(key, controller)  # run_scenario resets it: the next run starts as from a new one
            yield Run(scenario, record, compute_metrics(record), str(getattr(controller, "name", name)),
                      build_s, run_s)


#: The controllers built in a worker process of :func:`run_comparison` (which lives for one call), by what
#: they are built from: the scenarios sharing a controller's settings build it once.
_built: ControllerCache | None = None

#: In a worker process of :func:`run_comparison`: where it says which pair it starts.
_started: Any = None


def _pair_run_list(scenario: Scenario, name: str, settings: dict[str, Any], index: int = -1) -> list[Run]:
    """A worker process's task: the runs of one (scenario, controller) pair."""
    if _started is not None:
        _started.send((index, os.getpid()))
    global _built
    if _built is None:
        _built = ControllerCache()
    return list(_pair_runs(scenario, name, _built, **settings))


def _start_worker(started: Any = None) -> None:
    """Worker processes leave Ctrl-C to the parent, which stops them, and report the pairs they start."""
    global _started
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _started = started


def write_outputs(runs: Sequence[Run], out_dir: Path, animate: bool = False, jobs: int = 1,
                  prepared: Mapping[str, bytes | None] | None = None) -> list[Path]:
    """Write summaries, trajectories and figures of ``runs``, each file atomically (module docstring).

    ``prepared``: trajectories and figures already made, by file name (the ``prepared`` of
    :func:`run_comparison` for these runs), written as they are; the others are made here. ``jobs`` > 1:
    the figures are drawn in that many spawned processes (a script calling this with jobs > 1 needs
    ``if __name__ == "__main__":``). Returns the files of the run, summaries first (the ones
    :data:`MANIFEST` lists; not the manifest), in the same order for any ``jobs``.
    """
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive number of processes; got {jobs!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    labels = [f"{run.record.scenario}/{run.record.controller}" for run in runs]
    marker, manifest = out_dir / INCOMPLETE_MARKER, out_dir / MANIFEST
    written = _now()
    with atomic_path(marker) as tmp:
        tmp.write_text(f"incomplete: experiments.compare.write_outputs (process {os.getpid()}) began writing "
                       f"this folder at {written} and has not finished; runs: {', '.join(labels)}. If this file "
                       f"stays, the writing was interrupted: the files here may mix this run and an earlier "
                       f"one (the summaries and {MANIFEST} are written last).\n")
    manifest.unlink(missing_ok=True)  # it lists the previous run's files, which are being replaced
    made = {} if prepared is None else prepared
    files: list[Path] = []
    for run in runs:
        path = out_dir / _trajectory_name(run.record)
        data = made.get(path.name)
        files.append(write_trajectory(run.record, path) if data is None else _write_file(data, path))
    plots: list[tuple[str, Callable[..., Any]]] = []
    for scenario in dict.fromkeys(run.record.scenario for run in runs):
        plots += _scenario_plots(scenario, [run.record for run in runs if run.record.scenario == scenario])
    plots += _summary_plots([run.record for run in runs])
    if animate:
        plots += [(f"{run.record.scenario}_{run.record.controller}.gif",
                   partial(animate_run, run.record, run.scenario.controller_model())) for run in runs]
    here = iter(_draw_figures([(plot, out_dir / name) for name, plot in plots if name not in made], jobs))
    for name, _ in plots:
        if name not in made:
            drawn = next(here)
        else:  # None: nothing to draw
            data = made[name]
            drawn = None if data is None else _write_file(data, out_dir / name)
        if drawn is not None:
            files.append(drawn)
    rows = [run.summary() for run in runs]
    files.append(write_comparison_report(runs, out_dir, files, format_table(rows, "html")))
    summaries = [write_summary_csv(rows, out_dir / "summary.csv"), write_summary_json(rows, out_dir / "summary.json")]
    files = summaries[::-1] + files
    with atomic_path(manifest) as tmp:
        tmp.write_text(json.dumps({"files": [f.name for f in files], "runs": labels, "written": written},
                                  indent=2) + "\n")
    marker.unlink()
    return files


def _scenario_plots(scenario: str, records: Sequence[ClosedLoopRecord]) -> list[tuple[str, Callable[..., Any]]]:
    """The figures of one scenario's ``records``: (file name, the plot to call with ``path=``)."""
    point = records[0].output_name[:1].upper() + records[0].output_name[1:]
    return [(f"{scenario}_paths.png", partial(plot_paths, records, output_name=point)),
            (f"{scenario}_position_error.png", partial(plot_position_error, records, output_name=point)),
            (f"{scenario}_torques.png", partial(plot_torques, records)),
            (f"{scenario}_limited_states.png", partial(plot_limited_states, records)),
            (f"{scenario}_estimates.png", partial(plot_estimates, records))]


def _summary_plots(records: Sequence[ClosedLoopRecord]) -> list[tuple[str, Callable[..., Any]]]:
    """The figures of all runs (see :func:`_scenario_plots`)."""
    return [("solve_times.png", partial(plot_solve_times, records))]


def _trajectory_name(record: ClosedLoopRecord) -> str:
    return f"{record.scenario}_{record.controller}.csv"


def _prepare(files: Sequence[tuple[str, Callable[[], bytes | None]]], index: int = -1) -> dict[str, bytes | None]:
    """A worker process's task: the contents of each (file name, maker) of :func:`write_outputs`; ``index``
    (negative: a drawing, not a pair) is what the worker reports as it starts."""
    if _started is not None:
        _started.send((index, os.getpid()))
    import matplotlib

    matplotlib.use("Agg")  # (the worker's own; it writes nothing to a screen)
    return {name: make() for name, make in files}


def _png(plot: Callable[..., Any]) -> bytes | None:
    """The PNG ``plot(path=...)`` draws, read back from a private temporary folder (None: nothing to draw)."""
    with tempfile.TemporaryDirectory(prefix="wmr-mpc-figure-") as folder:
        path = Path(folder) / "figure.png"
        return None if plot(path=path) is None else path.read_bytes()


def _write_file(data: bytes, path: Path) -> Path:
    """``data`` written atomically into ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


def _figure(plot: Callable[..., Path | None], path: Path) -> Path | None:
    """Draw one figure atomically into ``path``; None when there is nothing to draw (e.g. no estimator)."""
    with atomic_path(path) as tmp:
        if plot(path=tmp) is None:
            return None
    return path


def _draw_figures(figures: Sequence[tuple[Callable[..., Path | None], Path]], jobs: int) -> list[Path | None]:
    """:func:`_figure` of each (plot, path), in order; in ``jobs`` spawned processes when > 1."""
    if jobs == 1 or len(figures) <= 1:
        return [_figure(plot, path) for plot, path in figures]
    pool = ProcessPoolExecutor(min(jobs, len(figures)), mp_context=multiprocessing.get_context("spawn"),
                               initializer=_start_worker)
    drawn: list[Path | None] = []
    try:
        with worker_threads(min(jobs, len(figures))):
            futures = [pool.submit(_figure, plot, path) for plot, path in figures]
        for future in futures:
            drawn.append(future.result())
    except BrokenProcessPool as err:  # a drawing process died: the runs are done, draw the rest here
        pool.shutdown(wait=False, cancel_futures=True)
        warnings.warn(f"a process drawing the figures ended abruptly ({err}); the remaining "
                      f"{len(figures) - len(drawn)} figure(s) are drawn in this process", RuntimeWarning, stacklevel=3)
        return drawn + [_figure(plot, path) for plot, path in figures[len(drawn):]]
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return drawn


@contextmanager
def worker_threads(workers: int) -> Iterator[None]:
    """Within the block, the processes started get ``cpu_count // workers`` BLAS and OpenMP threads each (at
    least 1; the :data:`THREAD_VARIABLES` the user has not set, restored after the block).

    ``workers`` processes that each ran BLAS with a thread per core would oversubscribe the cores; on a
    busy machine the threads' waits made a controller's build (a DARE per grid point of its terminal
    table) several times slower. One thread per process is what the workers of joblib and Dask use.
    """
    threads = str(max(1, (os.cpu_count() or 1) // max(1, workers)))
    unset = [name for name in THREAD_VARIABLES if name not in os.environ]
    os.environ.update({name: threads for name in unset})
    try:
        yield
    finally:
        for name in unset:
            os.environ.pop(name, None)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _cell(value: Any, unit: str) -> str:
    """One cell of a summary table: ``unit`` of :data:`SUMMARY_COLUMNS` ("milli": x 1e3, 3 digits, else a
    format string); ``-`` for a value a run does not have (NaN; None, as NaN is null in summary.json)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{1e3 * value:.3g}" if unit == "milli" else unit.format(value)


def format_error_table(rows: Sequence[dict[str, object]], fmt: str = "text",
                       key: str = "rms_position_error_after_2s_m") -> str:
    """One number per (scenario, controller) of the summary ``rows``: scenarios down, controllers across.

    ``key`` is a summary key (default: the RMS position error after 2 s, shown in mm like every
    length of :func:`format_table`); rows and columns keep the order of first appearance; ``-``
    where a controller did not run a scenario.
    """
    units = {k: unit for _, k, unit in SUMMARY_COLUMNS}
    if key not in units or key in ("scenario", "controller"):
        raise ValueError(f"key must be a numeric summary column, one of {[k for k in units][2:]}, got {key!r}")
    scenarios = list(dict.fromkeys(str(row["scenario"]) for row in rows))
    controllers = list(dict.fromkeys(str(row["controller"]) for row in rows))
    value = {(str(row["scenario"]), str(row["controller"])): row.get(key, float("nan")) for row in rows}
    unit = units[key]
    title = next(t for t, k, _ in SUMMARY_COLUMNS if k == key)
    table = [[s] + [_cell(value.get((s, c)), unit) for c in controllers] for s in scenarios]
    return render_table([f"scenario ({title})", *controllers], table, fmt, ["left"] + ["right"] * len(controllers))


def format_table(rows: Sequence[dict[str, object]], fmt: str = "text", columns: str = "all") -> str:
    """The summary rows as a table (errors in mm, torques in mN m) in format ``fmt``.

    ``fmt`` is a key of :data:`experiments.report.TABLE_FORMATS`: ``"text"`` (aligned columns),
    ``"markdown"`` (a pipe table) or ``"html"``; every format shows the same digits. ``columns`` is
    ``"all"`` (:data:`SUMMARY_COLUMNS`) or ``"brief"`` (:data:`BRIEF_COLUMNS`). A value a run does not
    have (NaN: no estimator, no solver) is ``-``.
    """
    if columns not in COLUMN_SETS:
        raise ValueError(f"columns must be one of {COLUMN_SETS}, got {columns!r}")
    shown = [c for c in SUMMARY_COLUMNS if columns == "all" or c[1] in BRIEF_COLUMNS]
    table = [[_cell(row.get(key, float("nan")), unit) for _, key, unit in shown] for row in rows]
    align = ["left" if unit == "{}" and key in ("scenario", "controller") else "right" for _, key, unit in shown]
    return render_table([title for title, _, _ in shown], table, fmt, align)
