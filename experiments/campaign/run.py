"""Running a campaign on Dask: one task per (sample, controller), one row of metrics back per task.

A task is plain data: the campaign as JSON, the sample index and the
controller's name (:func:`run_task`). The worker draws the sample (the same
draw as anywhere else: :meth:`CampaignSpec.draw`), builds the scenario, takes
the controller from its own cache or builds it (construction costs 0.2-0.5 s,
several seconds the first time in a process), runs the closed loop and sends
back one row (:mod:`experiments.campaign.results`); no trajectory crosses the
wire unless ``keep_records`` asks for it. A compiled controller (``options =
{compiled = true}``) runs its whole closed loop in C where it can
(:mod:`experiments.campaign.compiled_loop`), else in the Python loop.

Failures: a run that raises becomes a row with ``status = "error"`` and the
exception's message; a task whose worker dies is rescheduled by Dask on
another worker (up to the scheduler's ``distributed.scheduler.allowed-failures``,
3 by default) and after that becomes a row with ``status = "lost"``; other
exceptions of a task are retried ``spec.retries`` times. The campaign goes on
either way. Rows are written as they arrive, so an interrupted campaign keeps
what it finished and ``resume=True`` runs only what is missing.
"""

from __future__ import annotations

import logging
import math
import os
import pickle
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from ..controller_cache import ControllerCache
from ..errors import CampaignError, RunError
from ..metrics import compute_metrics
from ..report import write_campaign_report
from ..runner import ClosedLoopRecord, run_closed_loop, start_state
from ..scenarios import Scenario
from .compiled_loop import loop_refusal, run_loop_in_c
from .results import ResultsTable, failed_row, summarise, write_figures, write_summary
from .spec import CampaignSpec, campaign_from_plain, check_campaign

#: Settings (keys) whose idle controllers a worker process keeps (least recently used dropped).
CACHE_SIZE = 8
#: Default seconds a campaign waits for a worker to join a cluster that has none left.
WORKER_WAIT_S = 30.0
#: Seconds between checks of the cluster's workers while no row arrives.
_POLL_S = 0.5


# ------------------------------------------------------------------------------------------ worker side
@dataclass
class _Prepared:
    """A controller and what its runs share (model, reference, bounds, feedforward peak), built once."""

    controller: Any
    model: Any
    reference: Any
    config: Any
    torque_bound: np.ndarray
    peak_feedforward: dict[int, np.ndarray] = field(default_factory=dict)


#: Idle controllers by key, per worker process; a task takes one out and puts it back, so that
#: threads of one worker never share a controller.
_cache = ControllerCache(CACHE_SIZE)


@lru_cache(maxsize=8)
def _spec(spec_json: str) -> CampaignSpec:
    import json

    return campaign_from_plain(json.loads(spec_json))


def _key(spec: CampaignSpec, name: str, scenario: Scenario) -> bytes:
    """What the controller of ``name`` depends on: its settings, the robot, its model, reference and config."""
    choice = next(c for c in spec.controllers if c.name == name)
    config = scenario.mpc_config()
    return pickle.dumps((choice.plain(), scenario.robot, scenario.coordinates, scenario.model, scenario.reference,
                         sorted(scenario.reference_options.items()), scenario.dt, replace(config, constraints=()),
                         tuple(_constraint_key(c) for c in config.constraints)))


def _constraint_key(constraint: object) -> object:
    """A constraint in a cache key: its pickle, or its identity when it holds a function (a moving disc)."""
    try:
        return pickle.dumps(constraint)
    except (pickle.PicklingError, AttributeError, TypeError):
        return ("object", id(constraint))


def _checkout(spec: CampaignSpec, name: str, scenario: Scenario) -> tuple[bytes, _Prepared, float]:
    """An idle controller of ``name`` for ``scenario`` (built when there is none) and the seconds spent building."""
    key = _key(spec, name, scenario)

    def build() -> _Prepared:
        choice = next(c for c in spec.controllers if c.name == name)
        model, reference, config = scenario.controller_model(), scenario.path(), scenario.mpc_config()
        return _Prepared(choice.build(model, reference, config), model, reference, config,
                         config.resolved(model).torque_limit)

    prepared, seconds = _cache.checkout(key, build)
    return key, prepared, seconds


def _checkin(key: bytes, prepared: _Prepared) -> None:
    _cache.checkin(key, prepared)


def _reset(prepared: _Prepared) -> None:
    """Forget the previous run: a reset controller steps as a freshly built one (its backend's ``reset``,
    OSQP's adapted step size included), so a row does not depend on the tasks its worker ran before."""
    prepared.controller.reset()


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except (ImportError, ValueError):
        return f"local-{os.getpid()}"


def run_sample(spec: CampaignSpec, sample: int, name: str) -> tuple[dict[str, Any], ClosedLoopRecord]:
    """Run controller ``name`` on sample ``sample`` of ``spec`` in this process; the row and the record.

    The closed loop is :func:`experiments.scenarios.run_scenario`'s (the same arguments), with the
    controller, its model and the reference's feedforward peak taken from the worker's cache and the
    campaign's plant.
    """
    values = spec.draw(sample)
    scenario = spec.scenario_for(values)
    start = time.perf_counter()
    key, prepared, build_s = _checkout(spec, name, scenario)
    try:
        steps = scenario.steps()
        if steps not in prepared.peak_feedforward:
            prepared.peak_feedforward[steps] = scenario.peak_feedforward()
        _reset(prepared)
        disturbance = scenario.torque_disturbance(prepared.peak_feedforward[steps])
        if loop_refusal(spec, scenario, prepared.controller) is None:  # the whole loop in C (compiled_loop)
            record = run_loop_in_c(prepared.controller, scenario, prepared.model, prepared.reference, steps,
                                   spec.plant.steps, prepared.torque_bound, disturbance,
                                   prepared.config.reference_mode, name, key)
        else:
            plant_model = scenario.plant_model()
            record = run_closed_loop(
                prepared.controller, plant_model, prepared.reference, steps, scenario.dt,
                controller_model=prepared.model,
                x0=start_state(plant_model, prepared.reference, scenario.initial_offset),
                plant_method=spec.plant.method, torque_limit=scenario.torque_limit, torque_bound=prepared.torque_bound,
                disturbance=disturbance, sensor=scenario.sensor_spec(), estimator=scenario.make_estimator(),
                estimator_label=scenario.estimator, seed=scenario.seed, reference_mode=prepared.config.reference_mode,
                controller_label=name, scenario_label=scenario.name, **spec.plant.runner_options(),
                **scenario.plant_drive(),
            )
    finally:
        _checkin(key, prepared)
    metrics = compute_metrics(record).as_dict()
    success = (metrics["failures"] == 0 and math.isfinite(metrics["rms_position_error_after_2s_m"])
               and metrics["rms_position_error_after_2s_m"] <= spec.success_rms_error_m)
    row = {"sample": sample, "controller": name, "status": "ok", "error": "", "success": bool(success),
           **spec.row_values(values), **metrics,
           "solve_time_mean_ms": float(1e3 * np.mean(record.solve_time)),
           "run_time_s": time.perf_counter() - start, "build_time_s": build_s, "worker": _worker_name(),
           "plant": spec.plant.label}
    return row, record


def run_task(spec_json: str, sample: int, controller: str, keep_record: bool = False) -> dict[str, Any]:
    """One task (runs in a Dask worker): ``{"row": row, "record": record or None}``.

    A run that raises gives a failed row (``status = "error"``) with the exception's message.
    """
    spec = _spec(spec_json)
    start = time.perf_counter()
    try:
        row, record = run_sample(spec, sample, controller)
    except Exception as err:  # noqa: BLE001 - any failure of a run is a row of the table
        row = failed_row(spec, sample, controller, "error", f"{type(err).__name__}: {err}")
        row.update(run_time_s=time.perf_counter() - start, worker=_worker_name())
        return {"row": row, "record": None}
    return {"row": row, "record": record if keep_record else None}


def _warm_up() -> int:
    """Import what the tasks need (run once per worker when connecting); the worker's pid."""
    import control  # noqa: F401
    import scipy.linalg  # noqa: F401

    import experiments.campaign.run  # noqa: F401

    return os.getpid()


def prepare_worker(spec_json: str, threads: int = 1) -> float:
    """Build the campaign's controllers for its base scenario in this worker (``threads`` of each); seconds spent.

    Submitted to every worker before the tasks, so that they build their controllers at the same
    time rather than in their first tasks; a worker that joins later builds them in its first tasks.
    """
    spec = _spec(spec_json)
    start = time.perf_counter()
    for name in spec.controller_names:
        built = [_checkout(spec, name, spec.scenario) for _ in range(threads)]
        for key, prepared, _ in built:
            _checkin(key, prepared)
    return time.perf_counter() - start


# ------------------------------------------------------------------------------------------ client side
@contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None,
                timeout: float = 10.0) -> Iterator[Any]:
    """A Dask client: on a new ``LocalCluster`` (one single-threaded worker process per core, or
    ``workers``), or connected to the scheduler at ``scheduler`` (``tcp://host:port``).

    Raises
    ------
    CampaignError
        The scheduler cannot be reached within ``timeout`` seconds, it has no workers, or its
        workers cannot import this library.
    """
    from distributed import Client, LocalCluster

    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise CampaignError(f"workers must be a positive integer; got {workers!r}")
    cluster = None
    if scheduler is not None:
        if workers is not None:
            raise CampaignError("workers applies to the local cluster; a scheduler brings its own workers")
        probe_scheduler(scheduler, timeout)
        try:
            client = Client(scheduler, timeout=timeout, set_as_default=False)
        except Exception as err:  # noqa: BLE001 - OSError, TimeoutError, a reply Dask cannot parse, ...
            raise CampaignError(f"cannot reach the Dask scheduler at {scheduler!r} within {timeout:g} s: "
                                f"{type(err).__name__}: {err}") from None
    else:
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=logging.ERROR)
        client = Client(cluster, set_as_default=False)
    try:
        try:
            client.wait_for_workers(1, timeout=timeout)
        except TimeoutError:
            raise CampaignError(f"the Dask scheduler at {client.scheduler.address} has no workers "
                                f"(waited {timeout:g} s)") from None
        try:
            client.run(_warm_up)
        except Exception as err:  # noqa: BLE001 - whatever the workers raise while importing
            raise CampaignError(f"the Dask workers cannot import wmr-mpc ({type(err).__name__}: {err}); "
                                "install it in the workers' environment") from None
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


#: Largest first message a Dask server's handshake may announce (bytes); an HTTP reply reads as far more.
_MAX_HANDSHAKE_BYTES = 1 << 20


def probe_scheduler(address: str, timeout: float) -> None:
    """Check that a ``tcp://`` address answers as a Dask server does: it sends its handshake on connection.

    A server that accepts and stays silent (Dask's client would wait past its own timeout) or replies
    with something else (an HTTP server; Dask would read its text as a message length and run out of
    memory) is refused here. Other schemes (``tls://``, ``inproc://``) are left to Dask.

    Raises
    ------
    CampaignError
        Naming the address: unreachable, silent for ``timeout`` seconds, or not speaking Dask's protocol.
    """
    import socket

    from distributed.comm import parse_address
    from distributed.comm.addressing import parse_host_port

    try:
        scheme, location = parse_address(address)
        if scheme != "tcp":
            return
        host, port = parse_host_port(location)
    except (ValueError, TypeError) as err:
        raise CampaignError(f"--scheduler {address!r} is not an address like tcp://host:8786: {err}") from None
    head = b""
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            deadline = time.monotonic() + timeout
            while len(head) < 8:
                sock.settimeout(max(deadline - time.monotonic(), 1e-3))
                chunk = sock.recv(8 - len(head))
                if not chunk:
                    break
                head += chunk
    except TimeoutError:
        raise CampaignError(f"the server at {address!r} accepted the connection but sent no Dask handshake "
                            f"within {timeout:g} s: is it a Dask scheduler?") from None
    except OSError as err:
        raise CampaignError(f"cannot reach the Dask scheduler at {address!r} within {timeout:g} s: "
                            f"{type(err).__name__}: {err}") from None
    if len(head) < 8:
        raise CampaignError(f"the server at {address!r} closed the connection without a Dask handshake: "
                            "is it a Dask scheduler?")
    if head.startswith(b"HTTP") or int.from_bytes(head, "little") > _MAX_HANDSHAKE_BYTES:
        raise CampaignError(f"the server at {address!r} does not speak Dask's protocol (it sent {head!r}): "
                            "is it a Dask scheduler (default port 8786)?")


@dataclass(frozen=True)
class CampaignResult:
    """A finished (or resumed) campaign.

    Attributes
    ----------
    spec : CampaignSpec
    out_dir : Path
    rows : list of dict
        The table, one row per (sample, controller), sorted.
    summary : list of dict
        One row per controller (:func:`experiments.campaign.results.summarise`).
    files : list of Path
    ran : int
        Tasks run by this call (the others were in the folder already).
    elapsed_s : float
        Wall clock from the first submission to the last row.
    records : dict
        ``(sample, controller) -> ClosedLoopRecord`` when ``keep_records``.
    """

    spec: CampaignSpec
    out_dir: Path
    rows: list[dict[str, Any]]
    summary: list[dict[str, Any]]
    files: list[Path]
    ran: int
    elapsed_s: float
    records: dict[tuple[int, str], ClosedLoopRecord] = field(default_factory=dict)


def run_campaign(
    spec: CampaignSpec,
    out_dir: str | Path,
    *,
    client: Any = None,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    progress: bool = False,
    keep_records: bool = False,
    figures: bool = True,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    timeout: float = 10.0,
    worker_wait: float = WORKER_WAIT_S,
) -> CampaignResult:
    """Run ``spec`` on Dask and write its table, summary and figures into ``out_dir``.

    Parameters
    ----------
    client : distributed.Client, optional
        Use this client (else one is made: ``scheduler`` or a new LocalCluster of ``workers``).
    resume : bool
        Keep the rows already in ``out_dir`` (same campaign, any number of samples) and run only the
        missing (sample, controller) pairs; without it, ``out_dir`` must hold no results.
    progress : bool
        A progress bar over tasks (tqdm) on stderr.
    keep_records : bool
        Also bring the trajectories back (``CampaignResult.records``).
    on_row : callable, optional
        Called with every row as it arrives (after it is written).
    timeout : float
        Seconds to wait for the scheduler and its first worker.
    worker_wait : float
        Seconds to wait for a worker to join when the cluster has none left (every worker killed);
        then a RunError, the finished rows kept for ``resume``.

    Raises
    ------
    ConfigError
        A controller, the reference or the estimator cannot be built (:func:`check_campaign`).
    CampaignError
        The folder holds other results, another campaign is writing into it, it cannot be written,
        or the scheduler cannot be reached.
    RunError
        The folder filled up, or every worker was gone for ``worker_wait`` seconds; the finished rows
        are in ``results.csv``.
    """
    if scheduler is not None and workers is not None:
        raise CampaignError("workers applies to the local cluster; a scheduler brings its own workers")
    if not (isinstance(worker_wait, (int, float)) and not isinstance(worker_wait, bool) and worker_wait > 0
            and math.isfinite(worker_wait)):
        raise CampaignError(f"worker_wait must be a positive number of seconds; got {worker_wait!r}")
    if client is None and scheduler is not None:
        probe_scheduler(scheduler, timeout)  # first: cheaper than building the controllers
    check_campaign(spec)  # a controller or estimator that cannot be built: one error, nothing submitted
    out = Path(out_dir)
    try:
        table = ResultsTable(out, spec, resume=resume)
    except OSError as err:
        raise CampaignError(f"cannot create or write the output folder {out}: {err.strerror or err}") from None
    records: dict[tuple[int, str], ClosedLoopRecord] = {}
    tasks: list[tuple[int, str]] = []
    start = time.perf_counter()
    try:
        for i in range(spec.samples):  # samples the scenario rejects (a negative mass) are rows without a task
            mine = [c for c in spec.controller_names if (i, c) not in table.done]
            if not mine:
                continue
            try:
                spec.scenario_for(spec.draw(i))
            except ValueError as err:
                for c in mine:
                    _append(table, failed_row(spec, i, c, "invalid", str(err)))
            else:
                tasks.extend((i, c) for c in mine)
        if tasks:
            if client is None:
                with dask_client(workers, scheduler, timeout) as own:
                    _submit_all(own, spec, tasks, table, records, keep_records, progress, on_row, worker_wait)
            else:
                _submit_all(client, spec, tasks, table, records, keep_records, progress, on_row, worker_wait)
    except RunError:
        table.abandon()  # the journal keeps the finished rows for --resume
        raise
    except OSError as err:  # the scheduler's connection lost (CommClosedError), ...
        table.abandon()
        raise RunError(f"the campaign lost its Dask cluster ({type(err).__name__}: {err}); the finished rows "
                       f"are in {table.csv_path}: run again with --resume") from None
    except BaseException:  # Ctrl-C, a scheduler gone, every worker gone: the finished rows are written
        try:
            table.close()
        except OSError:
            table.abandon()  # the journal keeps the finished rows for --resume
        raise
    try:
        table.close()
        elapsed = time.perf_counter() - start
        rows = table.rows()
        summary = summarise(spec, rows)
        files = [table.parquet_path, table.csv_path, *write_summary(summary, out)]
        if figures:
            files += write_figures(spec, rows, out)
        files.append(write_campaign_report(out, summary))  # last: it embeds the figures
    except OSError as err:
        raise RunError(f"cannot write the results into {out}: {err.strerror or err}; the rows are in "
                       f"{table.csv_path}: make room and run again with --resume to write the rest") from None
    return CampaignResult(spec, out, rows, summary, files, len(tasks), elapsed, records)


def _append(table: ResultsTable, row: dict[str, Any]) -> None:
    """``table.append(row)``; a write that fails (a full disk) is a RunError saying where the rows are."""
    try:
        table.append(row)
    except OSError as err:
        raise RunError(f"cannot write the results into {table.out_dir}: {err.strerror or err}; the finished rows "
                       f"are in {table.csv_path}: make room and run again with --resume") from None


def _submit_all(client: Any, spec: CampaignSpec, tasks: list[tuple[int, str]], table: ResultsTable,
                records: dict[tuple[int, str], ClosedLoopRecord], keep_records: bool, progress: bool,
                on_row: Callable[[dict[str, Any]], None] | None, worker_wait: float = WORKER_WAIT_S) -> None:
    from distributed import wait
    from tqdm import tqdm

    spec_json = spec.json()
    prefix = f"wmr-campaign-{spec.fingerprint()}"
    window = max(32, 4 * sum(client.nthreads().values()))
    pending = iter(tasks)
    owner: dict[str, tuple[int, str]] = {}

    def submit(task: tuple[int, str]) -> Any:
        i, c = task
        future = client.submit(run_task, spec_json, i, c, keep_records, key=f"{prefix}-{i}-{c}", pure=False,
                               retries=spec.retries)
        owner[future.key] = task
        return future

    # every worker builds the controllers first, all at once (a task pinned to it), then runs tasks
    preparing = [client.submit(prepare_worker, spec_json, threads, workers=[address], allow_other_workers=False,
                               pure=False, key=f"{prefix}-prepare-{address}") for address, threads in
                 client.nthreads().items()]
    running = {submit(t) for _, t in zip(range(window), pending)}
    bar = tqdm(total=len(tasks), desc=f"campaign {spec.name}", unit="run", disable=not progress, file=sys.stderr,
               dynamic_ncols=True)
    no_workers_since: float | None = None
    try:
        while running:
            try:
                with client.as_current():  # wait() takes the current client
                    done = set(wait(list(running), timeout=_POLL_S, return_when="FIRST_COMPLETED").done)
            except TimeoutError:
                done = set()
            if not done:  # nothing arrived: is anyone left to run the tasks?
                if client.nthreads():
                    no_workers_since = None
                elif no_workers_since is None:
                    no_workers_since = time.monotonic()
                elif time.monotonic() - no_workers_since > worker_wait:
                    raise RunError(f"the Dask cluster at {client.scheduler.address} has had no worker for "
                                   f"{worker_wait:g} s (all of them ended); {len(table.done)} rows are in "
                                   f"{table.csv_path}: start workers and run again with --resume")
                continue
            no_workers_since = None
            for future in done:
                running.discard(future)
                i, c = owner.pop(future.key)
                if future.status == "finished":
                    result = future.result()
                    row = result["row"]
                    if result["record"] is not None:
                        records[(i, c)] = result["record"]
                else:
                    err = future.exception()
                    row = failed_row(spec, i, c, "lost", f"{type(err).__name__}: {err}")
                future.release()
                _append(table, row)
                bar.update(1)
                if on_row is not None:
                    on_row(row)
                nxt = next(pending, None)
                if nxt is not None:
                    running.add(submit(nxt))
    finally:
        bar.close()
        client.cancel([*preparing, *running])
