"""Campaigns against careless or hostile input and faults (issue 25): refused at load with exit 2, or
stopped with one error line, the finished rows kept.

The Dask runs use one in-process cluster (a scheduler and one single-threaded worker in this process,
on a localhost TCP port), short scenarios and one or two samples.
"""

import errno
import os
import signal
import socket
import subprocess
import sys
import textwrap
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
def test_settings_that_fail_every_run_are_refused_before_any_run(cluster, tmp_path, capsys, scenario, what):
    path = _campaign(tmp_path, f'scenario = {scenario}\ncontrollers = ["lmpc"]\nsamples = 2\n')
    out = tmp_path / "out"
    code, err = _cli(["campaign", str(path), "--out", str(out), "--quiet", "--scheduler", cluster.scheduler_address],
                     capsys)
    assert code == 2
    line = _one_error_line(err)
    assert "error:" in line and what in line
    assert not (out / "results.csv").exists()


# --------------------------------------------------------------- 15: runs shorter than 2 s
def test_a_campaign_of_runs_shorter_than_2_s_writes_its_figures(client, tmp_path):
    spec = campaign_from_table({**SHORT, "parameters": {"plant": {"m": {"dist": "uniform", "low": 0.9, "high": 1.1,
                                                               "relative": True}}}})
    result = run_campaign(spec, tmp_path / "out", client=client)
    assert all(r["status"] == "ok" for r in result.rows) and len(result.rows) == 2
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
def _load_in_thread(path: Path, seconds: float = 60.0):
    """load_campaign(path) in a thread: (exception or None, whether it finished within ``seconds``): a guard
    against a read that never returns, not a speed limit (the refusal takes milliseconds; the join ends then)."""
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
    assert isinstance(err, ConfigError) and "scenario_file" in str(err) and target in str(err), err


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


# --------------------------------------------------------------- 26-28: the output folder
def test_an_output_folder_that_cannot_be_written_is_one_error_line_exit_2(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    path = _campaign(tmp_path, 'scenario = { base = "offset", duration = 0.5 }\ncontrollers = ["open_loop"]\n'
                               "samples = 1\n")
    code, err = _cli(["campaign", str(path), "--out", str(blocker / "out"), "--quiet"], capsys)
    assert code == 2 and "--out" in _one_error_line(err)
    with pytest.raises(CampaignError, match="cannot create or write"):
        run_campaign(campaign_from_table(SHORT), blocker / "out")


def test_a_full_disk_stops_the_campaign_with_one_line_exit_1_and_keeps_the_rows(client, cluster, tmp_path,
                                                                                 capsys, monkeypatch):
    real_append = ResultsTable.append
    calls = []

    def append(self, row):
        calls.append(row)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_append(self, row)

    monkeypatch.setattr(ResultsTable, "append", append)
    spec = campaign_from_table({**SHORT, "samples": 3})
    out = tmp_path / "out"
    with pytest.raises(RunError, match="No space left on device.*--resume"):
        run_campaign(spec, out, client=client)
    assert (out / "results.csv").read_text().count("\n") == 2  # the header and the finished row
    calls.clear()
    path = _campaign(tmp_path, 'scenario = { base = "offset", duration = 0.5 }\ncontrollers = ["open_loop"]\n'
                               "samples = 3\nseed = 1\n")
    code, err = _cli(["campaign", str(path), "--out", str(tmp_path / "cli"), "--quiet", "--scheduler",
                      cluster.scheduler_address], capsys)
    assert code == 1 and "No space left on device" in _one_error_line(err)
    monkeypatch.undo()
    resumed = run_campaign(spec, out, client=client, resume=True, figures=False)
    assert resumed.ran == 2 and [r["status"] for r in resumed.rows] == ["ok"] * 3


def test_a_second_campaign_into_a_folder_in_use_is_refused_exit_2(tmp_path, capsys):
    out = tmp_path / "out"
    first = ResultsTable(out, campaign_from_table(SHORT))
    try:
        path = _campaign(tmp_path, 'scenario = { base = "nominal", duration = 0.5 }\ncontrollers = ["open_loop"]\n'
                                   "samples = 1\n")
        code, err = _cli(["campaign", str(path), "--out", str(out), "--quiet"], capsys)
        assert code == 2 and "another campaign" in _one_error_line(err)
        with pytest.raises(CampaignError, match="another campaign"):
            ResultsTable(out, campaign_from_table(SHORT), resume=True)
    finally:
        first.close()
    ResultsTable(out, campaign_from_table(SHORT), resume=True).close()  # released


# --------------------------------------------------------------- 29-31: the scheduler
class _Server:
    """A localhost TCP server that accepts connections and sends ``reply`` (nothing: stays silent)."""

    def __init__(self, reply: bytes = b"") -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.reply, self.conns, self.address = reply, [], f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(conn)
            if self.reply:
                conn.sendall(self.reply)

    def close(self) -> None:
        self.sock.close()
        for conn in self.conns:
            conn.close()


@pytest.mark.parametrize("reply, timeout, message", [
    (b"", 1, "no Dask handshake"),
    # the server's thread sends its reply once it has accepted: a timeout it cannot miss (at 1 s, a thread
    # left unscheduled for a second on a loaded machine would make it "no Dask handshake"); the reply ends
    # the wait at once, which the time bound below checks
    (b"HTTP/1.0 400 Bad Request\r\n\r\n", 60, "does not speak Dask"),
])
def test_a_scheduler_address_that_is_not_dask_is_exit_2_after_the_timeout(tmp_path, capsys, reply, timeout,
                                                                           message):
    server = _Server(reply)
    try:
        path = _campaign(tmp_path, 'scenario = { base = "offset", duration = 0.5 }\ncontrollers = ["open_loop"]\n'
                                   "samples = 1\n")
        start = time.monotonic()
        code, err = _cli(["campaign", str(path), "--out", str(tmp_path / "out"), "--quiet", "--scheduler",
                          server.address, "--timeout", str(timeout)], capsys)
        assert code == 2 and message in _one_error_line(err)
        # the probe's 1 s for silence, no wait after a reply (not Dask's client's longer wait, nor the
        # 60 s); the margin is for a loaded machine
        assert time.monotonic() - start < 20
    finally:
        server.close()


def test_a_cluster_whose_workers_all_end_stops_after_the_wait_and_keeps_the_rows(client, tmp_path):
    from distributed import Client, LocalCluster

    spec = campaign_from_table(SHORT)
    out = tmp_path / "out"
    assert run_campaign(spec, out, client=client, figures=False).ran == 2
    with LocalCluster(processes=False, n_workers=0, dashboard_address=":0") as empty, \
            Client(empty, set_as_default=False) as no_workers:  # as after every worker was killed
        start = time.monotonic()
        with pytest.raises(RunError, match="no worker for 1 s"):
            run_campaign(spec.with_samples(4), out, client=no_workers, resume=True, worker_wait=1.0)
        assert time.monotonic() - start < 30
    rows = (out / "results.csv").read_text().splitlines()
    assert [r.split(",")[:3] for r in rows[1:]] == [["0", "open_loop", "ok"], ["1", "open_loop", "ok"]]
    assert run_campaign(spec.with_samples(3), out, client=client, resume=True, figures=False).ran == 1


# --------------------------------------------------------------- 32, 38: compare --jobs 2 under signals
ROOT = Path(__file__).resolve().parents[2]


def _compare_process(tmp_path: Path, args: list[str], script: str = "") -> "subprocess.Popen[str]":
    """``python -c`` running the CLI as the program (``main()`` reads sys.argv), after ``script``."""
    code = (f"import sys\n{script}\nfrom experiments.cli.commands import main\n"
            f"sys.argv = ['experiments', *{args!r}]\nsys.exit(main())\n")
    return subprocess.Popen([sys.executable, "-c", code], cwd=tmp_path, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_compare_with_a_killed_worker_says_which_pair_in_one_line_exit_1(tmp_path):
    import psutil

    out = tmp_path / "out"
    # 10 min runs (18,181 samples): the victim, chosen once it has used 2.5 s of CPU (the imports take
    # about 1 s), is still running its pair even when this process is descheduled for many seconds before it
    # looks (at 60 s, a pair ended first in CI); the kill stops both runs, so their length costs nothing
    proc = _compare_process(tmp_path, ["compare", "--scenarios", "offset,nominal", "--controllers", "nmpc",
                                       "--duration", "600", "--jobs", "2", "--out", str(out), "--quiet"])
    try:
        parent, victim, deadline = psutil.Process(proc.pid), None, time.monotonic() + 120
        while victim is None and time.monotonic() < deadline and proc.poll() is None:
            for child in parent.children():
                try:  # a spawned worker that has imported the library and started its pair
                    if "spawn_main" in " ".join(child.cmdline()) and sum(child.cpu_times()[:2]) > 2.5:
                        victim = child
                        break
                except psutil.NoSuchProcess:
                    pass
            time.sleep(0.2)
        assert victim is not None, "no worker process ran"
        victim.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 1
    line = _one_error_line(err)
    # the victim ran a pair, or (one pair done first on a very busy machine) was making that scenario's files
    what = ("running offset/nmpc", "running nominal/nmpc", "figures and trajectories of offset",
            "figures and trajectories of nominal")
    assert "SIGKILL" in line and f"pid {victim.pid}" in line and any(w in line for w in what), line
    assert len([x for x in err.splitlines() if x.strip()]) == 1, err
    assert not out.exists() or not (out / "manifest.json").exists()


#: A thread that the interpreter joins as it exits (as it joins a process pool's threads): a slow shutdown.
#: It says when the shutdown has begun (the main thread has ended: the command has returned), then holds it
#: until the test, having sent SIGINT, writes a line to its stdin. (A fixed 30 s sleep from the start could
#: run out before a loaded machine got to the shutdown; and the kernel may hand the SIGINT to this thread,
#: whose wait it does not end, while the main thread stays blocked in the join and runs the handler only
#: once the join returns.)
SLOW_TO_END = textwrap.dedent("""
    import threading
    def hold_the_shutdown():
        threading.main_thread().join()  # returns once the interpreter has begun to shut down
        print("SHUTTING DOWN", flush=True)
        sys.stdin.readline()
    threading.Thread(target=hold_the_shutdown).start()
""")


def test_ctrl_c_of_compare_while_it_shuts_down_is_exit_130_and_one_line(tmp_path):
    """The shutdown held open by a thread the interpreter joins; one job (the shutdown is the same whatever
    ran before, and spawning workers costs seconds)."""
    out = tmp_path / "out"
    proc = _compare_process(tmp_path, ["compare", "--scenarios", "offset", "--controllers", "open_loop",
                                       "--duration", "0.5", "--jobs", "1", "--out", str(out)],
                            script=SLOW_TO_END)
    try:
        assert proc.stdout is not None and proc.stdin is not None
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line == "SHUTTING DOWN\n":
                break
        assert lines[-1:] == ["SHUTTING DOWN\n"] and any(x.startswith("1 run(s) in") for x in lines), lines
        proc.send_signal(signal.SIGINT)
        try:  # ended at once when the main thread got the SIGINT; else another thread got it, by now
            proc.wait(timeout=2)
        except subprocess.TimeoutExpired:
            proc.stdin.write("SIGINT sent\n")  # the thread ends: the join returns, the handler runs
            proc.stdin.flush()
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130
    assert _one_error_line(err).startswith("interrupted") and len(err.strip().splitlines()) == 1, err
    assert (out / "manifest.json").exists()
