"""Monte-Carlo campaigns: the description and its sampling, and real Dask runs on localhost.

The Dask tests start a real scheduler and real worker processes (``python -m dask scheduler`` /
``python -m dask worker`` on 127.0.0.1, free ports) and a LocalCluster, and shut them down.
"""

import base64
import csv
import inspect
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from experiments.campaign import EXAMPLES, load_campaign, run_campaign, run_sample, run_task
from experiments.campaign.results import TIMING_COLUMNS, columns, read_results
from experiments.campaign.spec import PlantChoice, campaign_from_table, default_plant
from experiments.cli.commands import main
from experiments.errors import ConfigError
from experiments.metrics import compute_metrics
from experiments.runner import run_closed_loop
from experiments.scenarios import SCENARIOS, run_scenario

SMALL = """
name = "small"
scenario = { base = "noise", duration = 2.5 }
controllers = ["open_loop", "lmpc"]
samples = 6
seed = 7

[parameters]
plant.m = { dist = "uniform", low = 0.7, high = 1.3, relative = true }
plant.d = { dist = "normal", mean = 0.01, std = 0.005 }
initial_offset = { dist = "uniform", low = [-0.05, -0.05, -0.2], high = [0.05, 0.05, 0.2] }
seed = { dist = "integers", low = 0, high = 1000 }
"""


def _toml(tmp_path: Path, text: str, name: str = "campaign.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


class _Table(list):
    """Rows compared cell by cell, exactly (NaN equal to NaN): every cell of a repeated run repeats bit for bit,
    the LMPC's too (its reset() restores OSQP's adapted step size, so a reused LMPC steps as a fresh one)."""

    def __eq__(self, other):
        return len(self) == len(other) and all(_same_row(a, b) for a, b in zip(self, other))

    __hash__ = None


def _same_row(a, b):
    if a.keys() != b.keys():
        return False
    for key, x in a.items():
        y = b[key]
        if isinstance(x, float) and isinstance(y, float):
            if not (math.isnan(x) and math.isnan(y)) and x != y:
                return False
        elif x != y:
            return False
    return True


def _deterministic(rows):
    """The rows without the wall-clock and machine columns."""
    return _Table({k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return load_campaign(_toml(tmp_path_factory.mktemp("spec"), SMALL))


@pytest.fixture(scope="module")
def reference_run(small, tmp_path_factory):
    """The small campaign on a LocalCluster with one worker process."""
    return run_campaign(small, tmp_path_factory.mktemp("local1"), workers=1)


#: Seconds a Dask scheduler or worker process may take to start and register on a loaded machine: a guard
#: against a hang, not a wait (each wait ends as soon as the process is up, a few seconds on a quiet machine).
STARTUP_S = 300


def _scheduler_address(scheduler_file: Path, scheduler: subprocess.Popen, seconds: float = STARTUP_S) -> str:
    """The address in the file the scheduler writes once it listens. The file exists before its text is in
    it (Dask opens it, then writes): read until it parses, not once it exists (a scheduler descheduled
    between the two leaves it empty)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and scheduler.poll() is None:
        try:
            return str(json.loads(scheduler_file.read_text())["address"])
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            time.sleep(0.1)
    raise AssertionError(f"the Dask scheduler wrote no address into {scheduler_file} within {seconds:g} s "
                         f"(its exit code: {scheduler.poll()})")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A real scheduler and two real worker processes on localhost, both registered with the scheduler (a test
    that connects at once, as the CLI does with its 10 s --timeout, must find them up); yields (address,
    start_worker)."""
    from distributed import Client

    folder = tmp_path_factory.mktemp("dask")
    scheduler_file = folder / "scheduler.json"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--scheduler-file",
                               str(scheduler_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]

    def start_worker(name: str, nanny: bool = True) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-m", "dask", "worker", "--scheduler-file", str(scheduler_file),
                                 "--host", "127.0.0.1", "--nthreads", "1", "--name", name, "--no-dashboard",
                                 "--dashboard-address", "127.0.0.1:0",
                                 *([] if nanny else ["--no-nanny"])],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        procs.append(proc)
        return proc

    try:
        address = _scheduler_address(scheduler_file, procs[0])
        start_worker("w1")
        start_worker("w2")
        with Client(address, timeout=STARTUP_S, set_as_default=False) as starting:
            starting.wait_for_workers(2, timeout=STARTUP_S)
        yield address, start_worker
    finally:
        for proc in reversed(procs):
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.fixture(scope="module")
def client(cluster):
    from distributed import Client

    with Client(cluster[0], timeout=STARTUP_S, set_as_default=False) as c:
        yield c


# ------------------------------------------------------------------------------------ the description
def test_example_campaign_samples_mass_inertia_offset_and_start():
    spec = load_campaign(EXAMPLES["mismatch"])
    assert spec.samples == 200 and spec.controller_names == ("open_loop", "nmpc", "lmpc")
    assert spec.parameter_columns == ("plant.m", "plant.J", "plant.d", "initial_offset.0", "initial_offset.1",
                                      "initial_offset.2")
    draws = np.array([[v[0] for v in spec.draw(i).values()][:3] for i in range(200)])
    m, J = SCENARIOS["offset"].model.m, SCENARIOS["offset"].model.J
    assert draws[:, 0].min() >= 0.7 * m and draws[:, 0].max() <= 1.3 * m and np.ptp(draws[:, 0]) > 0.5 * m
    assert draws[:, 1].min() >= 0.7 * J and draws[:, 1].max() <= 1.3 * J
    assert draws[:, 2].min() >= 0.0 and draws[:, 2].max() <= 0.03


def test_sample_i_depends_only_on_seed_index_and_key(small, tmp_path):
    more = small.with_samples(50)
    for i in range(small.samples):
        for key, value in small.draw(i).items():
            assert np.array_equal(more.draw(i)[key], value)
    # another parameter added or removed leaves the others' draws unchanged
    fewer = campaign_from_table({"scenario": {"base": "noise"}, "seed": 7, "parameters": {
        "plant": {"m": {"dist": "uniform", "low": 0.7, "high": 1.3, "relative": True}}}})
    assert all(np.array_equal(fewer.draw(i)["plant.m"], small.draw(i)["plant.m"]) for i in range(6))
    other_seed = campaign_from_table({"scenario": "noise", "seed": 8, "parameters": {
        "plant": {"m": {"dist": "uniform", "low": 0.7, "high": 1.3, "relative": True}}}})
    assert not np.array_equal(other_seed.draw(0)["plant.m"], small.draw(0)["plant.m"])
    seeds = [small.draw(i)["seed"][0] for i in range(6)]
    assert all(isinstance(s, (int, np.integer)) and 0 <= s <= 1000 for s in seeds) and len(set(seeds)) > 1
    scenario = small.scenario_for(small.draw(2))
    assert scenario.plant.m == pytest.approx(small.draw(2)["plant.m"][0])
    assert scenario.seed == seeds[2] and scenario.noise_position == SCENARIOS["noise"].noise_position


def test_every_distribution_draws_from_its_support():
    table = {"scenario": "disturbance", "samples": 300, "parameters": {
        "noise_position": {"dist": "loguniform", "low": 1e-4, "high": 1e-2},
        "disturbance_noise": {"dist": "choice", "values": [0.0, 0.05, 0.1], "weights": [1, 0, 3]},
        "torque_limit": {"dist": "fixed", "value": 4e-3},
        "disturbance_step": {"dist": "uniform", "low": [0.1, 0.0], "high": [0.3, 0.0001]},
        "plant": {"J": {"dist": "normal", "mean": 1.0, "std": 0.1, "relative": True}},
    }}
    spec = campaign_from_table(table)
    draws = [spec.draw(i) for i in range(300)]
    noise = np.array([d["noise_position"][0] for d in draws])
    assert noise.min() >= 1e-4 and noise.max() <= 1e-2
    assert np.mean(noise < 1e-3) == pytest.approx(0.5, abs=0.12)  # log-uniform: half the mass per decade
    assert {d["disturbance_noise"][0] for d in draws} == {0.0, 0.1}  # weight 0 never drawn
    assert all(d["torque_limit"][0] == 4e-3 for d in draws)
    step = np.array([d["disturbance_step"] for d in draws])
    assert step[:, 0].min() >= 0.1 and step[:, 0].max() <= 0.3 and step[:, 1].max() <= 1e-4
    J = np.array([d["plant.J"][0] for d in draws])
    assert np.mean(J) == pytest.approx(SCENARIOS["disturbance"].model.J, rel=0.03)
    assert spec.parameter_columns == ("noise_position", "disturbance_noise", "torque_limit", "disturbance_step.0",
                                      "disturbance_step.1", "plant.J")


@pytest.mark.parametrize("text, message", [
    ('scenario = "offset"\nsampels = 3', r"unknown key\(s\) \['sampels'\] \('sampels': did you mean 'samples'"),
    ('scenario = "offset"\nsamples = -4', "samples must be a positive integer; got -4"),
    ('scenario = "offset"\nsamples = 0', "samples must be a positive integer"),
    ('samples = 4', "scenario is required"),
    ('scenario = "nowhere"', "base = 'nowhere' is not a known scenario"),
    ('scenario = "offset"\ncontrollers = ["nmpc", "pid"]', r"unknown controller\(s\) \['pid'\]"),
    ('scenario = "offset"\ncontrollers = ["nmpc"]\n[controller.nmpc]\nsolver = "cplex"', "solver = 'cplex'"),
    ('scenario = "offset"\ncontrollers = ["lmpc"]\n[controller.lmpc]\noptions = { eps_abz = 1e-3 }',
     "unknown option"),
    ('scenario = "offset"\ncontrollers = ["lmpc"]\n[controller.nmpc]\nsolver = "rti"', "not in controllers"),
    ('scenario = "offset"\n[parameters]\nplant.mass = { dist = "uniform", low = 1, high = 2 }',
     "'plant.mass' cannot be sampled"),
    ('scenario = "offset"\n[parameters]\nplant.m = { dist = "gaussian", mean = 1, std = 2 }',
     "dist = 'gaussian' is not a distribution"),
    ('scenario = "offset"\n[parameters]\nplant.m = { dist = "uniform", low = 1 }', r"\(uniform\) needs high"),
    ('scenario = "offset"\n[parameters]\nplant.m = { low = 1, high = 2 }', "parameters.plant.m needs dist"),
    ('scenario = "offset"\n[parameters]\nplant.m = { dist = "uniform", low = 2, high = 1 }', "low must be below high"),
    ('scenario = "offset"\n[parameters]\nplant.m = { dist = "uniform", low = 1, high = 2, scale = 3 }',
     r"unknown key of parameters.plant.m \(uniform\)\(s\) \['scale'\]"),
    ('scenario = "offset"\n[parameters]\nplant.m = { dist = "normal", mean = 1, std = 0 }', "std must be positive"),
    ('scenario = "offset"\n[parameters]\nnoise_position = { dist = "loguniform", low = 0, high = 1 }',
     "loguniform needs low > 0"),
    ('scenario = "offset"\n[parameters]\ninitial_offset = { dist = "uniform", low = [0, 0], high = [1, 1] }',
     "low must be a number or a list of 3 numbers"),
    ('scenario = "nominal"\n[parameters]\ninitial_offset = { dist = "uniform", low = 0.5, high = 2, relative = true }',
     "relative = true multiplies the base value"),
    ('scenario = "offset"\n[parameters]\nseed = { dist = "uniform", low = 0, high = 9 }', "seed takes integers"),
    ('scenario = "offset"\n[parameters]\nnoise_speed = { dist = "choice", values = [1, 2], weights = [0, 0] }',
     "weights must be 2 non-negative numbers"),
    ('scenario = "offset"\n[plant]\nmethod = "rk45"', "plant method = 'rk45'"),
    ('scenario = "offset"\n[plant]\nmethod = "cvodes"\nsteps = 4', "CVODES takes tol"),
    ('scenario = "offset"\nsuccess_rms_error_m = -1', "success_rms_error_m must be a positive number"),
])
def test_bad_campaign_files_are_rejected_with_the_reason(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message):
        load_campaign(_toml(tmp_path, text))


def test_plain_description_round_trips_and_is_json(small):
    from experiments.campaign.spec import campaign_from_plain

    again = campaign_from_plain(json.loads(small.json()))
    assert again.json() == small.json() and again.fingerprint() == small.fingerprint()
    assert again.with_samples(99).fingerprint() == small.fingerprint()


def test_scenario_file_bases_resolve_relative_to_the_campaign(tmp_path):
    _toml(tmp_path, '[slow]\nbase = "offset"\nduration = 2.0\n[slow.plant]\nm = 0.8\n', "scen.toml")
    spec = load_campaign(_toml(tmp_path, 'scenario_file = "scen.toml"\nscenario = "slow"\n'
                                         '[parameters]\nplant.J = { dist = "fixed", value = 1.1, relative = true }'))
    assert spec.scenario.duration == 2.0 and spec.scenario.plant.m == 0.8
    assert spec.scenario_for(spec.draw(0)).plant.J == pytest.approx(1.1 * spec.scenario.plant.J)


# ------------------------------------------------------------------------------------ runs in this process
def test_a_task_is_run_scenario_of_its_sample_and_a_reused_controller_repeats_a_fresh_one(small):
    small = replace(small, plant=PlantChoice("cvodes"))  # the scenario's own plant, as run_scenario uses
    rows = {}
    for sample in (0, 1, 0):  # the cached LMPC runs sample 1 in between
        row, record = run_sample(small, sample, "lmpc")
        rows.setdefault(sample, []).append(row)
    fresh = compute_metrics(run_scenario(small.scenario_for(small.draw(0)), "lmpc")).as_dict()
    first, again = ({k: v for k, v in row.items() if k in fresh} for row in rows[0])
    assert all(first[k] == v or (math.isnan(v) and math.isnan(first[k])) for k, v in fresh.items()
               if k not in TIMING_COLUMNS)  # the first run of a fresh controller: exactly run_scenario's
    fresh["controller"] = first["controller"] = again["controller"] = "lmpc"
    assert _deterministic([again]) == _deterministic([fresh])
    assert again["rms_position_error_m"] == fresh["rms_position_error_m"]
    assert rows[0][1]["build_time_s"] == 0.0 and rows[0][0]["status"] == "ok"
    assert record.steps == 75 and set(rows[0][0]) == set(columns(small))


def test_a_run_that_raises_is_a_failed_row(small):
    out = run_task(small.json(), 3, "nmpc")  # not a controller of this campaign
    row = out["row"]
    assert row["status"] == "error" and "StopIteration" in row["error"] and out["record"] is None
    assert row["rms_position_error_m"] is None and row["plant.m"] == pytest.approx(small.draw(3)["plant.m"][0])


# ------------------------------------------------------------------------------------ real Dask runs
def test_local_cluster_writes_table_summary_and_figures(reference_run, small):
    result = reference_run
    rows = result.rows
    assert [(r["sample"], r["controller"]) for r in rows] == [(i, c) for i in range(6) for c in ("open_loop", "lmpc")]
    assert all(r["status"] == "ok" and r["steps"] == 75 and r["plant"] == small.plant.label for r in rows)
    assert _deterministic(read_results(result.out_dir)) == _deterministic(rows)
    with (result.out_dir / "results.csv").open() as fh:
        csv_rows = list(csv.DictReader(fh))
    assert [float(r["rms_position_error_m"]) for r in csv_rows] == [r["rms_position_error_m"] for r in rows]
    summary = {r["controller"]: r for r in json.loads((result.out_dir / "summary.json").read_text())}
    lmpc, open_loop = summary["lmpc"], summary["open_loop"]
    assert lmpc["runs"] == 6 and lmpc["finished"] == 6 and open_loop["p_beats_open_loop"] is None
    errors = sorted(r["rms_position_error_m"] for r in rows if r["controller"] == "lmpc")
    assert lmpc["rms_error_median_m"] == pytest.approx(np.median(errors)) and lmpc["rms_error_worst_m"] == errors[-1]
    beats = np.mean([a["rms_position_error_m"] < b["rms_position_error_m"] for b, a in zip(rows[::2], rows[1::2])])
    assert lmpc["p_beats_open_loop"] == pytest.approx(beats)
    for name in ("ecdf_rms_error", "error_vs_parameters", "solve_times"):
        path = result.out_dir / f"{name}.png"
        with Image.open(path) as image:
            assert path in result.files and image.size[0] > 600, name
    report = result.out_dir / "report.html"  # the campaign's page: its summary and every figure embedded
    assert report in result.files and result.files[-1] == report
    page = report.read_text()
    assert all(base64.b64encode((result.out_dir / f"{n}.png").read_bytes()).decode() in page
               for n in ("ecdf_rms_error", "error_vs_parameters", "solve_times"))


def test_campaign_through_a_remote_scheduler_equals_the_local_one_row_for_row(cluster, reference_run, tmp_path):
    config = _toml(tmp_path, SMALL)
    code = main(["campaign", str(config), "--scheduler", cluster[0], "--out", str(tmp_path / "out"), "--quiet"])
    assert code == 0
    remote = read_results(tmp_path / "out")
    assert _deterministic(remote) == _deterministic(reference_run.rows)
    assert {r["worker"] for r in remote} <= {"w1", "w2"}


def test_killed_worker_loses_nothing(cluster, client, reference_run, small, tmp_path):
    victim = cluster[1]("victim", nanny=False)
    client.wait_for_workers(3, timeout=STARTUP_S)
    address = next(a for a, w in client.scheduler_info()["workers"].items() if w["name"] == "victim")
    killed = {}

    def kill_when_busy(row):
        if killed:
            return
        running = [k for k in client.processing(workers=[address]).get(address, ()) if "-prepare-" not in str(k)]
        if running:
            killed["tasks"] = running
            victim.kill()
            victim.wait()

    result = run_campaign(small, tmp_path / "out", client=client, on_row=kill_when_busy, figures=False)
    assert killed.get("tasks"), "the victim was killed while it ran a run of the campaign"
    assert all(r["status"] == "ok" for r in result.rows)
    assert _deterministic(result.rows) == _deterministic(reference_run.rows)
    assert _deterministic(read_results(tmp_path / "out")) == _deterministic(reference_run.rows)


def test_interrupted_campaign_resumes_to_the_same_table(client, reference_run, small, tmp_path):
    out = tmp_path / "out"

    def interrupt(row, seen=[]):  # noqa: B006 - counts the rows of this one run
        seen.append(row)
        if len(seen) == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_campaign(small, out, client=client, on_row=interrupt, figures=False)
    kept = read_results(out)
    assert len(kept) == 4 and all(r["status"] == "ok" for r in kept)
    with (out / "results.csv").open("a") as fh:
        fh.write("5,lm")  # a line cut by the interruption
    with pytest.raises(SystemExit, match="2"):  # no --resume: refused
        main(["campaign", str(_toml(tmp_path, SMALL)), "--scheduler", client.scheduler.address, "--out", str(out),
              "--quiet"])
    resumed = run_campaign(small, out, client=client, resume=True, figures=False)
    assert resumed.ran == 12 - 4
    assert _deterministic(resumed.rows) == _deterministic(reference_run.rows)
    assert _deterministic(read_results(out)) == _deterministic(reference_run.rows)
    extended = run_campaign(small.with_samples(7), out, client=client, resume=True, figures=False)
    assert extended.ran == 2 and _deterministic(extended.rows[:12]) == _deterministic(reference_run.rows)
    other = campaign_from_table({"scenario": "noise", "samples": 6, "controllers": ["open_loop"]})
    with pytest.raises(Exception, match="holds another campaign"):
        run_campaign(other, out, client=client, resume=True)


def test_invalid_samples_are_rows_and_the_campaign_goes_on(client, tmp_path):
    spec = campaign_from_table({"scenario": {"base": "offset", "duration": 0.5}, "samples": 6, "seed": 3,
                                "controllers": ["open_loop"],
                                "parameters": {"plant": {"m": {"dist": "normal", "mean": 0.1, "std": 0.3}}}})
    result = run_campaign(spec, tmp_path / "out", client=client, figures=False)
    status = {r["sample"]: r["status"] for r in result.rows}
    negative = {i for i in range(6) if spec.draw(i)["plant.m"][0] <= 0}
    assert negative and {i for i, s in status.items() if s == "invalid"} == negative
    assert all(status[i] == "ok" for i in set(range(6)) - negative)
    assert "DiffDriveParams.m" in next(r["error"] for r in result.rows if r["status"] == "invalid")
    assert result.summary[0]["invalid"] == len(negative)


@pytest.mark.parametrize("args, message", [
    ([], "give a campaign file"),
    (["CONFIG", "--example", "mismatch"], "give a campaign file"),
    (["missing.toml"], "cannot read campaign file"),
    (["BAD"], "unknown key"),
    (["--example", "mismatch", "--scheduler", "tcp://127.0.0.1:9", "--timeout", "1"],
     "cannot reach the Dask scheduler at 'tcp://127.0.0.1:9' within 1 s"),
    (["--example", "mismatch", "--scheduler", "tcp://127.0.0.1:9", "--workers", "2"], "workers applies"),
])
def test_cli_user_errors_exit_2_without_a_traceback(tmp_path, capsys, args, message):
    args = [str(_toml(tmp_path, SMALL)) if a == "CONFIG" else str(_toml(tmp_path, 'scenario = "x"\nsampels = 1'))
            if a == "BAD" else a for a in args]
    with pytest.raises(SystemExit) as exit_info:
        main(["campaign", *args, "--out", str(tmp_path / "out"), "--quiet"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and message in err and "Traceback" not in err


def test_trajectories_come_back_only_when_asked(client, small, tmp_path):
    one = campaign_from_table({"scenario": {"base": "offset", "duration": 1.0}, "samples": 2,
                               "controllers": ["open_loop"]})
    result = run_campaign(one, tmp_path / "with", client=client, keep_records=True, figures=False)
    assert sorted(result.records) == [(0, "open_loop"), (1, "open_loop")]
    assert result.records[(1, "open_loop")].steps == 30
    assert compute_metrics(result.records[(1, "open_loop")]).rms_position_error_m == result.rows[1][
        "rms_position_error_m"]
    assert run_campaign(one, tmp_path / "without", client=client, figures=False).records == {}


def test_the_campaign_plant_is_rk4_with_8_substeps_once_the_runner_passes_substeps():
    takes_steps = "plant_steps" in inspect.signature(run_closed_loop).parameters
    assert default_plant() == (PlantChoice("rk4", 8) if takes_steps else PlantChoice("cvodes"))
    if not takes_steps:
        with pytest.raises(ConfigError, match="takes no plant_steps"):
            PlantChoice("rk4", 8)
    assert PlantChoice("rk4", 1).runner_options() == {} and PlantChoice("rk4", 1).label == "rk4(steps=1)"
