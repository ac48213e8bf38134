"""Campaigns against careless or hostile input and faults (issue 25): refused at load with exit 2, or
stopped with one error line, the finished rows kept.

The Dask runs use one in-process cluster (a scheduler and one single-threaded worker in this process,
on a localhost TCP port), short scenarios and one or two samples.
"""

import errno
import os
import socket
import threading
import time
from pathlib import Path

import pytest

from experiments.campaign import campaign_from_table, load_campaign, run_campaign
from experiments.campaign.results import ResultsTable
from experiments.cli.commands import main
from experiments.errors import CampaignError, ConfigError, RunError
from experiments.limits import MAX_CAMPAIGN_SAMPLES, MAX_INPUT_FILE_BYTES, MAX_SAMPLES_PER_RUN


def _campaign(tmp_path: Path, text: str, name: str = "campaign.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _cli(args, capsys):
    """``main(args)``: (exit code, stderr)."""
    try:
        code = main(args)
    except SystemExit as stop:
        code = stop.code
    return code, capsys.readouterr().err


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err and lines, err
    return lines[-1]


@pytest.fixture(scope="module")
def cluster():
    """A scheduler and one worker in this process (threads), reachable at a tcp:// address."""
    from distributed import LocalCluster

    with LocalCluster(processes=False, n_workers=1, threads_per_worker=1, protocol="tcp",
                      dashboard_address=":0") as local:
        yield local


@pytest.fixture(scope="module")
def client(cluster):
    from distributed import Client

    with Client(cluster.scheduler_address, set_as_default=False) as c:
        yield c


SHORT = {"scenario": {"base": "offset", "duration": 0.5}, "samples": 2, "seed": 1, "controllers": ["open_loop"]}


# --------------------------------------------------------------- 19-21: settings that fail every run
@pytest.mark.parametrize("scenario, what", [
    ('{ base = "offset", duration = 0.5, mpc = { Q = [1.0, 2.0] } }', "must be 5 x 5"),
    ('{ base = "offset", duration = 0.5, reference_options = { amplitude = -1.0 } }', "amplitude"),
    ('{ base = "offset", duration = 0.5, estimator = "mhe", estimator_options = { horizon = 1 } }', "horizon"),
])
def test_settings_that_fail_every_run_are_refused_before_any_run(tmp_path, capsys, scenario, what):
    path = _campaign(tmp_path, f'scenario = {scenario}\ncontrollers = ["lmpc"]\nsamples = 2\n')
    out = tmp_path / "out"
    code, err = _cli(["campaign", str(path), "--out", str(out), "--quiet", "--scheduler", "tcp://127.0.0.1:9",
                      "--timeout", "1"], capsys)
    assert code == 2
    line = _one_error_line(err)
    assert "error:" in line and what in line and "cannot reach" not in line
    assert not (out / "results.csv").exists()


# --------------------------------------------------------------- 15: runs shorter than 2 s
def test_a_campaign_of_runs_shorter_than_2_s_writes_its_figures(client, tmp_path):
    spec = campaign_from_table({**SHORT, "controllers": ["open_loop", "lmpc"],
                                "parameters": {"plant": {"m": {"dist": "uniform", "low": 0.9, "high": 1.1,
                                                               "relative": True}}}})
    result = run_campaign(spec, tmp_path / "out", client=client)
    assert all(r["status"] == "ok" for r in result.rows) and len(result.rows) == 4
    names = {f.name for f in result.files}
    assert {"ecdf_rms_error.png", "error_vs_parameters.png", "solve_times.png", "report.html"} <= names
    assert all(r["rms_error_after_2s_median_m"] is None for r in result.summary)


# --------------------------------------------------------------- 16-18: draws numpy cannot make
@pytest.mark.parametrize("parameters, key", [
    ({"seed": {"dist": "integers", "low": 0, "high": 2**63 - 1}}, "parameters.seed"),
    ({"seed": {"dist": "integers", "low": -5, "high": 10}}, "parameters.seed"),
    ({"seed": {"dist": "choice", "values": [3, -1]}}, "parameters.seed"),
    ({"seed": {"dist": "fixed", "value": -1}}, "parameters.seed"),
    ({"plant": {"d": {"dist": "uniform", "low": -1.7e308, "high": 1.7e308}}}, "parameters.plant.d"),
])
def test_draws_numpy_cannot_make_are_refused_at_load_naming_the_key(parameters, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        campaign_from_table({**SHORT, "parameters": parameters})


def test_the_largest_seed_is_drawn(tmp_path):
    spec = campaign_from_table({**SHORT, "parameters": {"seed": {"dist": "integers", "low": 2**63 - 3,
                                                                 "high": 2**63 - 2}}})
    assert {int(spec.draw(i)["seed"][0]) for i in range(8)} <= {2**63 - 3, 2**63 - 2}


# --------------------------------------------------------------- 22-25: files and sizes
def _load_in_thread(path: Path, seconds: float = 10.0):
    """load_campaign(path) in a thread: (exception or None, whether it finished within ``seconds``)."""
    outcome: list[BaseException | None] = []

    def target():
        try:
            load_campaign(path)
            outcome.append(None)
        except BaseException as err:  # noqa: BLE001 - reported to the test
            outcome.append(err)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    return (outcome[0] if outcome else None), not thread.is_alive()


@pytest.mark.parametrize("kind", ["device", "fifo", "folder", "oversized"])
def test_a_scenario_file_that_is_not_a_small_regular_file_is_refused(tmp_path, kind):
    if kind == "device":
        target = "/dev/zero"
    elif kind == "fifo":
        target = str(tmp_path / "fifo")
        os.mkfifo(target)
    elif kind == "folder":
        target = str(tmp_path)
    else:
        target = str(tmp_path / "big.toml")
        with open(target, "wb") as fh:  # sparse: no disk used
            fh.truncate(MAX_INPUT_FILE_BYTES + 1)
    path = _campaign(tmp_path, f'scenario_file = "{target}"\nscenario = "offset"\n')
    err, finished = _load_in_thread(path)
    if not finished and kind == "fifo":
        with open(target, "wb"):  # release the reader
            pass
    assert finished, f"load_campaign of a {kind} scenario_file did not return"
    assert isinstance(err, ConfigError) and "scenario_file" in str(err) or target in str(err), err


def test_samples_and_duration_over_the_caps_are_refused(tmp_path, capsys):
    with pytest.raises(ConfigError, match="samples"):
        campaign_from_table({**SHORT, "samples": 10**12})
    assert campaign_from_table({**SHORT, "samples": MAX_CAMPAIGN_SAMPLES}).samples == MAX_CAMPAIGN_SAMPLES
    with pytest.raises(ConfigError, match="MAX_SAMPLES_PER_RUN"):
        campaign_from_table({**SHORT, "scenario": {"base": "offset", "duration": 1e6}})
    dt = campaign_from_table(SHORT).scenario.dt
    campaign_from_table({**SHORT, "scenario": {"base": "offset", "duration": 0.9 * MAX_SAMPLES_PER_RUN * dt}})
    path = _campaign(tmp_path, 'scenario = { base = "offset", duration = 0.5 }\ncontrollers = ["open_loop"]\n')
    code, err = _cli(["campaign", str(path), "--samples", str(10**12), "--out", str(tmp_path / "o"), "--quiet"],
                     capsys)
    assert code == 2 and "samples" in _one_error_line(err)


# --------------------------------------------------------------- 33: compare's scenario names
def test_compare_refuses_a_scenario_name_too_long_for_a_file_name_before_the_runs(tmp_path, capsys):
    name = "n" * 300
    config = tmp_path / "long.toml"
    config.write_text(f'[{name}]\nbase = "offset"\nduration = 0.5\n')
    out = tmp_path / "out"
    code, err = _cli(["compare", "--config", str(config), "--controllers", "open_loop", "--jobs", "1", "--out",
                      str(out), "--quiet"], capsys)
    assert code == 2
    assert "300 characters" in _one_error_line(err)
    assert not out.exists() or not any(out.iterdir())
