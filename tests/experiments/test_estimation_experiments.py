"""Sensors and estimators in the experiments: scenarios, the runner, the comparison rows, files, the CLI."""

import csv
import json
import re
from dataclasses import replace

import numpy as np
import pytest

from experiments.cli.commands import main
from experiments.compare import run_comparison, trajectory_header, write_outputs
from experiments.errors import ConfigError
from experiments.metrics import compute_metrics
from experiments.runner import run_closed_loop, start_state
from experiments.scenario_files import load_scenarios
from experiments.scenarios import SCENARIOS, Scenario, run_scenario
from models import PoseSensor, diff_drive, figure_eight
from mpc import ExtendedKalmanFilter, NonlinearMPC, OpenLoop

MODEL, REF = diff_drive(), figure_eight()
SHORT = 6.0  # s: long enough for the offset-free action to settle after the 2 s transient


def test_a_pose_sensor_without_estimator_is_refused_with_a_clear_message():
    ctrl = NonlinearMPC(MODEL, REF, solver="rti")
    with pytest.raises(ValueError, match=r"measures only pose \(x, y, phi\).*needs the whole state.*estimator"):
        run_closed_loop(ctrl, MODEL, REF, 5, 0.033, sensor=PoseSensor(2e-3, 0.01))
    with pytest.raises(ValueError, match="needs the whole state"):
        run_scenario(SCENARIOS["pose_noise"], ctrl, estimator="none")


def test_open_loop_needs_no_state_and_runs_on_a_pose_sensor():
    record = run_scenario(SCENARIOS["pose_noise"], OpenLoop(MODEL, REF), duration=1.0)
    offset = run_scenario(SCENARIOS["offset"], OpenLoop(MODEL, REF), duration=1.0)
    np.testing.assert_array_equal(record.state, offset.state)  # the measurement changes nothing
    assert record.estimate_output is None and record.measurement.shape == (30, 3)


def test_the_runner_records_the_estimates_and_they_follow_the_truth():
    ctrl = NonlinearMPC(MODEL, REF, solver="rti")
    sensor = PoseSensor(2e-3, 0.01)
    ekf = ExtendedKalmanFilter.for_controller(ctrl, sensor, x0=np.zeros(5), disturbance=False)
    steps = 200
    record = run_closed_loop(ctrl, MODEL, REF, steps, 0.033, sensor=sensor, estimator=ekf, seed=3,
                             x0=start_state(MODEL, REF, (0.02, -0.01, 0.1)), plant_method="rk4", plant_steps=4)
    assert record.estimator == "ExtendedKalmanFilter"  # named by its class without estimator_label
    assert record.estimate_output.shape == (steps, 5) and record.disturbance_estimate.shape == (steps, 2)
    assert record.measurement.shape == (steps, 3) and record.measurement_labels == ("x", "y", "phi")
    assert not record.estimate_skipped.any() and np.all(record.estimator_time > 0)
    # the measured pose is the truth plus 2 mm noise; the estimate after 2 s is several times closer
    late = slice(60, steps)
    raw = np.hypot(*(record.measurement[late, :2] - record.output[:-1][late, :2]).T)
    est = np.hypot(*(record.estimate_output[late, :2] - record.output[:-1][late, :2]).T)
    assert np.sqrt(np.mean(raw**2)) == pytest.approx(2e-3 * np.sqrt(2), rel=0.2)
    assert np.sqrt(np.mean(est**2)) < 0.3 * np.sqrt(np.mean(raw**2))
    # the controller was given the estimate
    np.testing.assert_allclose(np.asarray(MODEL.output_from_state.map(steps)(record.measured.T)).T,
                               record.estimate_output, atol=1e-12)


@pytest.fixture(scope="module")
def mismatch_runs():
    scenario = replace(SCENARIOS["mismatch"], duration=SHORT)
    return run_comparison([scenario], ["open_loop", "lmpc"])


def test_the_default_comparison_adds_the_estimator_rows(mismatch_runs):
    assert [r.record.controller for r in mismatch_runs] == ["open_loop", "lmpc", "lmpc+ekf"]
    assert [r.record.estimator for r in mismatch_runs] == ["none", "none", "ekf"]


def test_offset_free_lmpc_removes_the_mismatch_offset(mismatch_runs):
    blind, ekf = (r.metrics.rms_position_error_after_2s_m for r in mismatch_runs[1:])
    assert blind > 5e-4          # about 0.9 mm: the steady error of a wrong mass and inertia
    assert ekf < 0.15 * blind     # the disturbance estimate takes it away
    assert mismatch_runs[2].metrics.estimator_time_median_ms < 1.0


def test_outputs_carry_the_estimates(mismatch_runs, tmp_path):
    files = write_outputs(mismatch_runs, tmp_path)
    assert tmp_path / "mismatch_estimates.png" in files
    with (tmp_path / "mismatch_lmpc+ekf.csv").open() as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert tuple(header) == trajectory_header(mismatch_runs[2].record)
    assert {"x_est", "omega_est", "dist_tau_r_est", "estimate_skipped", "estimator_time_ms"} <= set(header)
    record = mismatch_runs[2].record
    col = header.index("dist_tau_l_est")
    np.testing.assert_allclose([float(r[col]) for r in rows[1:-1]], record.disturbance_estimate[:, 1], rtol=1e-9)
    with (tmp_path / "mismatch_lmpc.csv").open() as fh:
        assert "x_est" not in next(csv.reader(fh))
    summary = {r["controller"]: r for r in json.loads((tmp_path / "summary.json").read_text())}
    assert summary["lmpc"]["estimator_time_median_ms"] is None  # NaN: no estimator
    assert summary["lmpc+ekf"]["rms_estimate_position_error_after_2s_m"] < 1e-3


def test_scenario_sensor_and_estimator_keys_from_toml(tmp_path):
    config = tmp_path / "est.toml"
    config.write_text('[enc]\nbase = "offset"\nsensor = "pose+encoders"\nencoder_counts = 1024\n'
                      'noise_position = 1e-3\nnoise_heading = 0.005\nestimator = "mhe"\n'
                      '[enc.estimator_options]\nhorizon = 10\ndisturbance = false\n')
    enc = load_scenarios(config)["enc"]
    assert enc.sensor == "pose+encoders" and enc.estimator == "mhe"
    mhe = enc.make_estimator()
    assert mhe.horizon == 10 and mhe.ny == 5 and mhe.nz == 5
    assert enc.make_estimator("ekf").nz == 5  # the MHE's horizon is not an EKF option
    for text, message in [('[x]\nsensor = "lidar"\n', "Scenario.sensor='lidar'"),
                          ('[x]\nestimator = "ukf"\n', "estimator 'ukf'"),
                          ('[x]\n[x.estimator_options]\nhorizn = 3\n', "unknown key(s) ['horizn']")]:
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_scenarios(bad)


def test_encoders_and_pose_close_the_loop():
    scenario = Scenario("enc", initial_offset=(0.02, 0.0, 0.1), sensor="pose+encoders", noise_position=2e-3,
                        noise_heading=0.01, estimator="ekf", estimator_options={"disturbance": False},
                        duration=4.0)
    record = run_scenario(scenario, "lmpc")
    assert record.measurement.shape[1] == 5 and record.failures == 0
    late = record.t[:-1] >= 2.0
    est = np.hypot(*(record.estimate_output[late, :2] - record.output[:-1][late, :2]).T)
    assert np.sqrt(np.mean(est**2)) < 1e-3


def test_cli_estimator_none_on_a_pose_scenario_exits_2_with_the_reason(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["compare", "--scenarios", "pose_noise", "--estimator", "none", "--out", str(tmp_path), "--quiet"])
    assert exc.value.code == 2
    assert "use --estimator ekf or mhe" in capsys.readouterr().err


def test_cli_estimator_flag_runs_every_row_with_it(tmp_path):
    assert main(["compare", "--scenarios", "noise", "--controllers", "lmpc", "--estimator", "mhe", "--duration",
                 "1", "--out", str(tmp_path), "--quiet"]) == 0
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert [r["controller"] for r in rows] == ["lmpc+mhe"]


def test_the_car_gets_its_offset_free_action_too():
    """Sizes from the model: a 6-state, 2-input car, its steering limit held, its mismatch removed."""
    scenario = replace(SCENARIOS["car_mismatch"], duration=SHORT)
    blind, ekf = (run_scenario(scenario, "lmpc", estimator=kind) for kind in ("none", "ekf"))
    assert ekf.estimate_output.shape[1] == 6 and ekf.disturbance_estimate.shape[1] == 2
    e_blind, e_ekf = (compute_metrics(r) for r in (blind, ekf))
    assert e_ekf.rms_position_error_after_2s_m < 0.3 * e_blind.rms_position_error_after_2s_m
    assert e_ekf.failures == 0 and e_ekf.state_limit_violations == 0


def test_exact_channels_get_an_assumed_noise_and_encoders_need_wheels():
    """A pose sensor without noise (or a full one with noise on positions only) broke make_estimator at run
    time; encoders on the car were accepted until the run."""
    for changes in ({"sensor": "pose"}, {"noise_position": 2e-3}, {"sensor": "pose+encoders"}):
        scenario = replace(SCENARIOS["offset"], estimator="ekf", **changes)
        R = np.asarray(scenario.make_estimator().measurement.covariance(np.array([1.1, 0.9, 0.3, 0.3, 0.1])))
        assert np.all(np.diag(R) > 0)
    with pytest.raises(ValueError, match="needs wheel speeds; robot 'car' declares none"):
        replace(SCENARIOS["car_offset"], sensor="encoders", estimator="ekf")
