"""Issue 13 items 8 and 9: ``compare`` / ``track`` check their input before the first run, write every
file atomically with the folder marked incomplete meanwhile, and end on Ctrl-C with one line and exit 130.

Through the public CLI: ``experiments.cli.main`` in this process, or ``python -m experiments`` in a
subprocess that is sent a real SIGINT (a short driver script patches one function of
``experiments.compare`` to say when it has got there).
"""

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import experiments.compare as compare
from experiments.cli.commands import MAX_SAMPLES_PER_RUN, main
from experiments.compare import INCOMPLETE_MARKER, MANIFEST

ROOT = Path(__file__).resolve().parents[2]
QUICK = ["--scenarios", "offset", "--controllers", "lmpc", "--duration", "0.5"]
#: A run that writes every kind of file but builds no MPC (building one takes seconds).
OPEN_LOOP = ["--scenarios", "offset", "--controllers", "open_loop", "--duration", "0.5"]


def run_cli(argv, capsys):
    """(exit code, stdout, stderr) of ``main(argv)``, also when it exits through SystemExit."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_usage_error(code, out, err, *fragments):
    """Exit code 2, no run (nothing on stdout), no traceback, the last stderr line the ``error:`` naming all."""
    assert code == 2
    assert out == ""  # not even the first run's line
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("python -m experiments ") and ": error: " in last
    for fragment in fragments:
        assert fragment in last, (fragment, last)


def partial_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".partial-" in p.name or p.name.startswith(".write-probe"))


def complete_folder(folder: Path) -> dict[str, bytes]:
    """Check that ``folder`` holds one complete run (manifest, no marker, no partial file); its files' bytes."""
    assert not (folder / INCOMPLETE_MARKER).exists()
    assert partial_files(folder) == []
    listed = json.loads((folder / MANIFEST).read_text())["files"]
    for name in listed:
        assert (folder / name).stat().st_size > 0, name
    return {p.name: p.read_bytes() for p in folder.iterdir()}


# ------------------------------------------------------------------ item 9: checked before the first run
GOOD = '[good]\nbase = "offset"\n\n'


@pytest.mark.parametrize("options, fragments", [
    ("{ radiuss = 0.4 }", ["scenario 'bad'", "unknown key(s) ['radiuss'] for reference 'circle'",
                           "valid: center, radius, period"]),
    ("{ radius = -1 }", ["scenario 'bad'", "radius must be a positive finite number; got -1"]),
    ("{ period = 0 }", ["scenario 'bad'", "period must be a positive finite number; got 0"]),
])
def test_bad_reference_options_are_an_error_naming_scenario_and_key_before_any_run(options, fragments, tmp_path,
                                                                                    capsys):
    config = tmp_path / "refs.toml"
    config.write_text(f'{GOOD}[bad]\nreference = "circle"\nreference_options = {options}\n')
    out = tmp_path / "out"
    code, stdout, err = run_cli(["compare", "--config", str(config), "--controllers", "lmpc", "--duration", "0.5",
                                 "--out", str(out)], capsys)
    assert_usage_error(code, stdout, err, str(config), *fragments)
    assert not out.exists()  # checked before the output folder is even made


@pytest.mark.parametrize("command", ["compare", "track"])
@pytest.mark.parametrize("below", [False, True])
def test_an_output_folder_that_cannot_be_made_is_an_error_before_any_run(command, below, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder\n")
    out = blocker / "results" if below else blocker
    argv = ["compare", *QUICK] if command == "compare" else \
        ["track", "--scenario", "offset", "--controller", "lmpc", "--duration", "0.5"]
    code, stdout, err = run_cli([*argv, "--out", str(out)], capsys)
    assert_usage_error(code, stdout, err, f"--out '{out}'", "cannot create or write the output folder",
                       "Not a directory" if below else "File exists")
    assert blocker.read_text() == "not a folder\n"


def test_a_toml_file_that_is_not_utf8_is_an_error(tmp_path, capsys):
    config = tmp_path / "latin1.toml"
    config.write_bytes('[cafe]\ndescription = "caf\u00e9"\n'.encode("latin-1"))
    code, stdout, err = run_cli(["compare", "--config", str(config), "--out", str(tmp_path / "out")], capsys)
    assert_usage_error(code, stdout, err, f"{config} is not valid TOML: it is not UTF-8 text", "byte 0xe9")


def test_a_duration_that_is_not_a_number_names_the_key(tmp_path, capsys):
    config = tmp_path / "five.toml"
    config.write_text('[five]\nbase = "offset"\nduration = "five"\n')
    code, stdout, err = run_cli(["compare", "--config", str(config), "--out", str(tmp_path / "out")], capsys)
    assert_usage_error(code, stdout, err, "scenario 'five'",
                       "Scenario.duration must be a positive number of seconds; got 'five'")


@pytest.mark.parametrize("table, extra, fragments", [
    ("duration = 1e9\ndt = 1e-9\n", [], ["duration = 1e+09 s (its duration)", "dt = 1e-09 s",
                                          "1,000,000,000,000,000,000 samples per run"]),
    ("", ["--duration", "1e7"], ["duration = 1e+07 s (--duration)", "dt = 0.033 s", "303,030,303 samples"]),
])
def test_more_samples_than_the_cap_is_an_error_naming_duration_and_dt(table, extra, fragments, tmp_path, capsys):
    config = tmp_path / "long.toml"
    config.write_text(f'[long]\nbase = "offset"\n{table}')
    code, stdout, err = run_cli(["compare", "--config", str(config), "--controllers", "lmpc", *extra,
                                 "--out", str(tmp_path / "out")], capsys)  # no MemoryError: refused at once
    assert_usage_error(code, stdout, err, "scenario 'long'", f"more than the {MAX_SAMPLES_PER_RUN:,}",
                       *fragments)


# ------------------------------------------------------------------ item 8: atomic outputs, marker, manifest
def test_outputs_carry_a_manifest_of_this_run_and_nothing_half_written(tmp_path, capsys):
    out = tmp_path / "out"
    code, stdout, _ = run_cli(["compare", *OPEN_LOOP, "--out", str(out)], capsys)
    assert code == 0
    files = complete_folder(out)
    manifest = json.loads(files[MANIFEST])
    assert manifest["runs"] == ["offset/open_loop"]
    assert sorted(manifest["files"]) == sorted(set(files) - {MANIFEST})
    assert manifest["files"][:2] == ["summary.json", "summary.csv"]
    assert f"wrote {len(manifest['files'])} files to {out}" in stdout
    rows = json.loads(files["summary.json"])  # as before: a list of row dicts
    assert isinstance(rows, list) and rows[0]["scenario"] == "offset" and rows[0]["controller"] == "open_loop"
    # a second run with another scenario: its manifest lists only its own files; the first run's stay
    code, _, _ = run_cli(["compare", "--scenarios", "nominal", "--controllers", "open_loop", "--duration", "0.5",
                          "--out", str(out)], capsys)
    assert code == 0
    second = json.loads(complete_folder(out)[MANIFEST])
    assert second["runs"] == ["nominal/open_loop"] and "nominal_open_loop.csv" in second["files"]
    assert "offset_open_loop.csv" not in second["files"] and (out / "offset_open_loop.csv").exists()


# ------------------------------------------------------------------ item 8: Ctrl-C
#: ``python -m experiments`` with one function of experiments.compare wrapped so that it prints a word
#: when the command has got there (the test then sends SIGINT).
DRIVER = textwrap.dedent("""
    import signal, sys, time
    import experiments.compare as compare
    from experiments.cli import main

    signal.signal(signal.SIGINT, signal.default_int_handler)  # (see DEFAULT_SIGINT)

    where = sys.argv[1]
    if where == "runs":  # during a run: after its 10th sample
        real_run = compare.run_scenario
        def run_scenario(*args, progress=None, **kwargs):
            def step(done, total):
                if done == 10:
                    print("HERE", flush=True)
                if progress is not None:
                    progress(done, total)
            return real_run(*args, progress=step, **kwargs)
        compare.run_scenario = run_scenario
    else:  # while writing: the trajectories are written, the figures are being drawn (here or in workers)
        real_draw = compare._draw_figures
        def draw_figures(*args, **kwargs):
            print("HERE", flush=True)
            for _ in range(600):  # short sleeps: a SIGINT that lands on another thread (a BLAS one)
                time.sleep(0.1)   # does not end the main thread's sleep, only its next bytecode
            return real_draw(*args, **kwargs)
        compare._draw_figures = draw_figures
    sys.exit(main(sys.argv[2:]))
""")


#: Python code that gives SIGINT Python's default handler: a test run started as a background job of a
#: non-interactive shell inherits SIGINT ignored (POSIX), and the CLI keeps an ignored SIGINT ignored.
DEFAULT_SIGINT = "import signal; signal.signal(signal.SIGINT, signal.default_int_handler)"


@pytest.fixture
def default_sigint():
    """SIGINT with Python's default handler in this process during the test (see DEFAULT_SIGINT)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def interrupt_cli(where: str, argv: list[str]) -> tuple[int, str]:
    """Exit code and stderr of the CLI sent SIGINT once it reports being ``where``."""
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, where, *argv], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line == "HERE\n", (line, proc.stderr.read() if proc.stderr else "")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err


def interrupted_line(err: str) -> str:
    """The one line on stderr, which says it was interrupted (no traceback, no solver's complaint)."""
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("interrupted: ")
    return err.strip()


@pytest.fixture
def previous_results(tmp_path, capsys):
    """An output folder holding a complete earlier run of the same command, and its files' bytes."""
    out = tmp_path / "out"
    assert run_cli(["compare", *OPEN_LOOP, "--out", str(out), "--quiet"], capsys)[0] == 0
    return out, complete_folder(out)


def test_ctrl_c_during_the_runs_exits_130_with_one_line_and_keeps_the_previous_results(previous_results):
    """A real SIGINT in the middle of an NMPC run (IPOPT and CVODES are where CasADi turned it into a
    SystemError or a CVODES failure). Not the LMPC: OSQP takes SIGINT for itself during each solve, and a
    Ctrl-C that lands there may be lost (press it again), which would make this test flaky."""
    out, before = previous_results
    # SIGINT after the 10th sample: the run's 18,181 samples (ten minutes) take far longer than this process
    # may be descheduled before it sends it (at 20 s, 606 samples, the rest of the run took a few seconds of
    # CPU: the run could end, and the writing begin, first); the run is stopped, so they cost nothing
    code, err = interrupt_cli("runs", ["compare", "--scenarios", "offset", "--controllers", "nmpc", "--duration",
                                       "600", "--out", str(out), "--quiet"])
    assert code == 130
    line = interrupted_line(err)
    assert line == f"interrupted: during the runs (0 finished): nothing written, {out} keeps its previous results"
    assert complete_folder(out) == before  # byte for byte


#: Two scenarios for --jobs 2: a short one whose first run to end is the test's cue (a worker then starts
#: long/open_loop), and a long one (an hour: 109,090 samples) whose runs take half a minute and more each:
#: what a Ctrl-C that does not stop the workers would wait for.
SHORT_THEN_LONG = '[short]\nbase = "offset"\nduration = 0.5\n\n[long]\nbase = "mismatch"\nduration = 3600\n'


def test_ctrl_c_during_runs_in_worker_processes_stops_them_and_writes_nothing(previous_results, tmp_path):
    """--jobs 2: SIGINT to the command once the first run has finished (its line on stdout); the workers
    ignore SIGINT and are stopped by the command, which exits 130 with its one line, writes nothing, and
    takes seconds, not the remaining runs' time."""
    out, before = previous_results
    config = tmp_path / "short_then_long.toml"
    config.write_text(SHORT_THEN_LONG)
    command = f"{DEFAULT_SIGINT}; import runpy; runpy.run_module('experiments', run_name='__main__', alter_sys=True)"
    proc = subprocess.Popen([sys.executable, "-c", command, "compare", "--config", str(config),
                             "--controllers", "open_loop,nmpc", "--jobs", "2", "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("short/"), (line, proc.stderr.read() if proc.stderr else "")
        start = time.perf_counter()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        took = time.perf_counter() - start
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130
    finished = interrupted_line(err)
    assert finished.startswith("interrupted: during the runs (") and finished.endswith(
        f" finished): nothing written, {out} keeps its previous results")
    # stopped, not waited for: a run under way, long/open_loop, takes 37 s of CPU (a quiet core's wall time),
    # long's NMPC runs wait behind it; stopping took 0.1-0.2 s with 2 cores at a load of 7-9: the rest of
    # the bound is for a process descheduled meanwhile
    assert took < 10.0
    assert complete_folder(out) == before


def test_ctrl_c_while_writing_exits_130_and_leaves_the_folder_marked_incomplete(previous_results):
    out, before = previous_results
    code, err = interrupt_cli("write", ["compare", *OPEN_LOOP, "--out", str(out), "--quiet"])
    assert code == 130
    line = interrupted_line(err)
    assert line == f"interrupted: while writing: the results in {out} are incomplete (marked by " \
                   f"{out / INCOMPLETE_MARKER})"
    marker = (out / INCOMPLETE_MARKER).read_text()
    assert "runs: offset/open_loop" in marker and "interrupted" in marker
    assert not (out / MANIFEST).exists()  # the previous run's list no longer describes the folder
    assert partial_files(out) == []  # the figure being drawn was not left half written
    assert (out / "summary.json").read_bytes() == before["summary.json"]  # summaries come last
    assert (out / "summary.csv").read_bytes() == before["summary.csv"]
    with (out / "offset_open_loop.csv").open() as fh:  # rewritten whole, not truncated
        rows = list(csv.reader(fh))
    assert len(rows) == 1 + 16 and len(rows[-1]) == len(rows[0])


@pytest.mark.parametrize("casadi_does", ["system_error", "runtime_error_after_sigint", "swallows_sigint"])
def test_what_casadi_makes_of_ctrl_c_is_an_interrupt(casadi_does, monkeypatch, tmp_path, capsys, default_sigint):
    """The forms a Ctrl-C inside CasADi took when SIGINT was sent to compare (while a controller is built,
    where the CLI lets it raise at once): a SystemError whose cause is the KeyboardInterrupt (DM.__array__,
    the IPOPT callback), CVODES' RuntimeError "the right-hand side routine failed" with nothing in its
    chain, or nothing at all (caught, and the work goes on)."""
    real_build = compare.ControllerSpec.build

    def build(self, *args, **kwargs):
        if casadi_does == "system_error":
            raise SystemError("<function DM.__array__> returned a result with an exception set") \
                from KeyboardInterrupt()
        caught = False
        try:
            os.kill(os.getpid(), signal.SIGINT)  # a real Ctrl-C, caught inside "CasADi"
            time.sleep(2)  # the handler raises at once
        except KeyboardInterrupt:
            caught = True
        assert caught
        if casadi_does == "runtime_error_after_sigint":  # raised afresh: no interrupt in its chain
            raise RuntimeError('CVode returned "CV_RHSFUNC_FAIL"')
        return real_build(self, *args, **kwargs)

    monkeypatch.setattr(compare.ControllerSpec, "build", build)
    out = tmp_path / "out"
    code, _, err = run_cli(["compare", *OPEN_LOOP, "--out", str(out), "--quiet"], capsys)
    assert code == 130
    assert interrupted_line(err) == f"interrupted: during the runs (0 finished): nothing written, {out} keeps " \
                                    "its previous results"
    assert list(out.iterdir()) == []
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the CLI's handler is gone


def test_a_script_without_a_main_guard_gets_an_error_not_a_hang(tmp_path):
    """run_comparison(jobs=2) spawns its workers, which import the calling script: one that runs at import
    (no ``if __name__ == "__main__":``) makes them end at start, and the call says so instead of waiting."""
    script = tmp_path / "unguarded.py"
    script.write_text("from experiments.compare import run_comparison\n"
                      "from experiments.scenarios import SCENARIOS\n"
                      "run_comparison([SCENARIOS['offset'], SCENARIOS['nominal']], ['open_loop'], duration=0.5, "
                      "jobs=2)\n")
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 1
    assert "RuntimeError: a worker process of run_comparison(jobs=2) ended before its runs did" in proc.stderr
    assert "if __name__ == \"__main__\":" in proc.stderr.splitlines()[-1]
