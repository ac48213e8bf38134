"""The command line end to end, on short runs, and the TOML scenario files."""

import csv
import io
import json
import math

import numpy as np
import pytest
from PIL import Image

from experiments.cli.commands import build_parser, main
from experiments.cli.progress import ProgressBar
from experiments.compare import SUMMARY_KEYS, TRAJECTORY_HEADER, run_comparison
from experiments.errors import ConfigError
from experiments.scenario_files import SCENARIO_KEYS, load_scenarios
from experiments.scenarios import CONTROLLERS, SCENARIOS
from mpc.registry import ControllerSpec

REQUIRED_KEYS = {
    "controller", "scenario", "rms_position_error_m", "max_position_error_m", "final_position_error_m",
    "rms_position_error_after_2s_m", "rms_heading_error_rad", "control_effort", "max_abs_torque_nm",
    "bound_violations", "solve_time_median_ms", "solve_time_p95_ms", "solve_time_max_ms", "failures", "steps",
}


@pytest.fixture(scope="module")
def compare_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    code = main(["compare", "--duration", "3", "--scenarios", "offset,saturation", "--out", str(out), "--quiet"])
    return code, out


def test_compare_writes_summaries_trajectories_and_figures(compare_run):
    code, out = compare_run
    assert code == 0
    controllers = [c for c in CONTROLLERS if not ControllerSpec(c).follows_path]  # mpcc: route_follow's only
    rows = json.loads((out / "summary.json").read_text())
    assert [(r["scenario"], r["controller"]) for r in rows] == [
        (s, c) for s in ("offset", "saturation") for c in controllers]
    assert set(SUMMARY_KEYS) == REQUIRED_KEYS
    for row in rows:
        assert REQUIRED_KEYS <= set(row)
        assert row["steps"] == 90  # 3 s / 0.033 s
    with (out / "summary.csv").open() as fh:
        csv_rows = list(csv.DictReader(fh))
    assert len(csv_rows) == len(rows)
    assert float(csv_rows[0]["rms_position_error_m"]) == pytest.approx(rows[0]["rms_position_error_m"], rel=1e-12)
    for row in rows:
        with (out / f"{row['scenario']}_{row['controller']}.csv").open() as fh:
            traj = list(csv.reader(fh))
        assert tuple(traj[0]) == TRAJECTORY_HEADER and len(traj) == 1 + 91
        errors = np.array([float(r[TRAJECTORY_HEADER.index("position_error")]) for r in traj[1:]])
        assert math.sqrt(np.mean(errors**2)) == pytest.approx(row["rms_position_error_m"], rel=1e-6)
    for name in ("offset_paths", "offset_position_error", "offset_torques", "saturation_paths",
                 "saturation_position_error", "saturation_torques", "solve_times"):
        assert (out / f"{name}.png").stat().st_size > 20_000, name


def test_compare_saturation_open_loop_is_clipped_and_the_mpcs_respect_the_bound(compare_run):
    _, out = compare_run
    rows = {(r["scenario"], r["controller"]): r for r in json.loads((out / "summary.json").read_text())}
    open_loop = rows[("saturation", "open_loop")]
    assert open_loop["clipped_samples"] > 0 and open_loop["bound_violations"] == open_loop["clipped_samples"]
    assert open_loop["max_abs_torque_nm"] > 1e-3
    for mpc_name in ("nmpc", "lmpc"):
        assert rows[("saturation", mpc_name)]["bound_violations"] == 0
        assert rows[("saturation", mpc_name)]["max_abs_torque_nm"] <= 1e-3
        assert rows[("saturation", mpc_name)]["failures"] == 0
    assert rows[("offset", "open_loop")]["clipped_samples"] == 0


def test_compare_feedback_beats_open_loop_from_an_offset(compare_run):
    _, out = compare_run
    rows = {(r["scenario"], r["controller"]): r for r in json.loads((out / "summary.json").read_text())}
    assert rows[("offset", "nmpc")]["final_position_error_m"] < 0.1 * rows[("offset", "open_loop")][
        "final_position_error_m"]


def test_track_prints_a_table_and_animates(tmp_path, capsys):
    assert main(["track", "--controller", "nmpc", "--scenario", "offset", "--duration", "0.5", "--animate",
                 "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "no RMS error after 2 s (shorter run)" in out
    header = next(line for line in out.splitlines() if line.startswith("scenario"))
    row = next(line for line in out.splitlines() if line.startswith("offset "))
    assert "RMS err >2s [mm]" in header and "effort" not in header  # the brief columns by default
    assert row.split()[:2] == ["offset", "nmpc"]
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert len(rows) == 1 and rows[0]["controller"] == "nmpc" and rows[0]["controller_class"] == "nmpc-rti"
    gif = Image.open(tmp_path / "offset_nmpc.gif")
    assert gif.n_frames > 10
    assert (tmp_path / "offset_nmpc.gif").stat().st_size < 2_000_000


def test_quiet_prints_nothing(tmp_path, capsys):
    assert main(["track", "--controller", "open_loop", "--scenario", "nominal", "--duration", "0.2",
                 "--out", str(tmp_path), "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""


@pytest.mark.parametrize("argv, message", [
    (["compare", "--scenarios", "offset,bogus"], "unknown scenario(s) 'bogus'; valid: nominal, offset"),
    (["compare", "--controllers", "nmpc,fancy"], "unknown controller(s) 'fancy'; valid: open_loop, nmpc, lmpc"),
    (["track", "--controller", "fancy", "--scenario", "offset"], "invalid choice: 'fancy'"),
    (["track", "--controller", "nmpc", "--scenario", "bogus"], "unknown scenario(s) 'bogus'"),
    (["compare", "--nmpc-solver", "magic"], "invalid choice: 'magic'"),
    (["compare", "--duration", "-1"], "expected a positive number of seconds"),
    (["compare", "--jobs", "0"], "expected a positive integer"),
])
def test_unknown_names_exit_with_code_2_and_list_the_valid_ones(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--out", str(tmp_path), "--quiet"])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_config_file_scenarios_run_and_derive_from_built_ins(tmp_path):
    config = tmp_path / "mine.toml"
    config.write_text(
        '[wide]\nbase = "offset"\ninitial_offset = [0.1, 0.0, -0.3]\ndescription = "wider"\n\n'
        '[wide.plant]\nm = 0.9\n\n[wide.mpc]\nhorizon = 10\n\n'
        '[loop]\nreference = "circle"\nreference_options = { radius = 0.4, period = 20.0 }\nduration = 1.0\n'
        'torque_limit = 2e-3\nseed = 7\n')
    scenarios = load_scenarios(config)
    wide, loop = scenarios["wide"], scenarios["loop"]
    assert wide.initial_offset == (0.1, 0.0, -0.3) and wide.plant.m == 0.9 and wide.plant.d == 0.01
    assert wide.mpc_config().horizon == 10 and wide.duration == SCENARIOS["offset"].duration
    assert loop.path().name == "circle" and loop.mpc_config().torque_limit == 2e-3 and loop.seed == 7
    out = tmp_path / "out"
    assert main(["track", "--config", str(config), "--scenario", "wide", "--controller", "nmpc",
                 "--duration", "0.3", "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "summary.json").read_text())[0]["scenario"] == "wide"
    assert main(["compare", "--config", str(config), "--controllers", "open_loop", "--out", str(out),
                 "--quiet"]) == 0  # default: the file's scenarios
    assert [r["scenario"] for r in json.loads((out / "summary.json").read_text())] == ["wide", "loop"]


@pytest.mark.parametrize("text, message", [
    ('[x]\nbase = "offset"\nhorizon = 10\n', "unknown key(s) ['horizon']; valid: base, description"),
    ('[x]\n[x.plant]\nmass = 1.0\n', "unknown plant key(s) ['mass'] for robot 'diff_drive'; valid: m, J, L, r, d"),
    ('[x]\nrobot = "car"\n[x.plant]\nL = 0.1\n',
     "unknown plant key(s) ['L'] for robot 'car'; valid: m, J, Js, wheelbase"),
    ('[x]\nrobot = "tank"\n', "robot = 'tank' is not a robot; valid: diff_drive, car"),
    ('[x]\nrobot = "car"\ncoordinates = "geometric"\n', "has one set of coordinates"),
    ('[x]\n[x.mpc]\ndt = 0.01\n', "set dt at the top level"),
    ('[x]\n[x.mpc]\nhorizn = 3\n', "unknown mpc key(s) ['horizn']; valid: horizon"),
    ('[x]\nbase = "nope"\n', "base = 'nope' is not a known scenario"),
    ('[offset]\nduration = 3\n', "the name is built in"),
    ('[x]\n[x.plant]\nm = -1.0\n', "DiffDriveParams.m (mass) must be positive"),
    ('[x]\nduration = "long"\n', "scenario 'x'"),
    ('x = 1\n', "must be a table"),
    ('[x\n', "not valid TOML"),
])
def test_bad_config_files_are_rejected_with_a_clear_message(text, message, tmp_path):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_scenarios(config)
    assert message in str(exc.value)


def test_bad_config_file_on_the_command_line_exits_with_code_2(tmp_path, capsys):
    config = tmp_path / "bad.toml"
    config.write_text('[x]\nvelocity = 3\n')
    with pytest.raises(SystemExit) as exc:
        main(["compare", "--config", str(config), "--out", str(tmp_path), "--quiet"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "unknown key(s) ['velocity']" in err and all(k in err for k in SCENARIO_KEYS)


def test_progress_bar_appears_only_for_long_runs():
    stream = io.StringIO()
    bar = ProgressBar("quick", stream=stream, delay=60.0)
    for k in range(1, 11):
        bar(k, 10)
    assert stream.getvalue() == ""
    bar = ProgressBar("slow", stream=stream, delay=0.0)
    for k in range(1, 11):
        bar(k, 10)
    text = stream.getvalue()
    assert text.startswith("\rslow") and text.endswith("10/10    0.0 s\n") and "#" * 30 in text


def test_all_commands_are_registered():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert set(sub.choices) == {"compare", "track", "openloop", "bench", "campaign"}
    assert set(CONTROLLERS) == {"open_loop", "nmpc", "lmpc", "mpcc"}


def test_runs_in_worker_processes_are_the_runs_in_this_one():
    """jobs = 2: the same records (states, inputs, estimates) in the same scenario-major order, on_run called
    once per run; a bad controller name raised by a worker is raised here."""
    scenarios = [SCENARIOS["mismatch"], SCENARIOS["saturation"]]
    names = ["open_loop", "nmpc", "lmpc"]
    seen: list[str] = []
    serial = run_comparison(scenarios, names, nmpc_solver="rti", duration=1.0)
    parallel = run_comparison(scenarios, names, nmpc_solver="rti", duration=1.0, jobs=2,
                              on_run=lambda run: seen.append(f"{run.record.scenario}/{run.record.controller}"))
    labels = [f"{r.record.scenario}/{r.record.controller}" for r in serial]
    assert labels == [f"{r.record.scenario}/{r.record.controller}" for r in parallel]
    assert {"mismatch/nmpc+ekf", "mismatch/lmpc+ekf"} < set(labels) and len(labels) == 8  # (mismatch: EKF too)
    assert sorted(seen) == sorted(labels)
    for a, b in zip(serial, parallel):
        np.testing.assert_array_equal(a.record.state, b.record.state)
        np.testing.assert_array_equal(a.record.u_command, b.record.u_command)
        assert a.metrics.rms_position_error_m == b.metrics.rms_position_error_m
    with pytest.raises(ValueError, match="fancy"):
        run_comparison(scenarios, ["open_loop", "fancy"], duration=1.0, jobs=2)
    for jobs in (0, 2.5, True):
        with pytest.raises(ValueError, match="jobs must be a positive"):
            run_comparison(scenarios, names, jobs=jobs)
    assert run_comparison([], names, jobs=2) == []
