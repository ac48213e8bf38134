"""The car as a first-class robot of the experiments: scenarios, TOML, the CLI, and its targets."""

import json

import numpy as np
import pytest

from experiments.cli.commands import main
from experiments.metrics import compute_metrics
from experiments.scenario_files import load_scenarios
from experiments.scenarios import SCENARIOS, Scenario, run_scenario, scenarios_of
from models import CarParams, diff_drive, figure_eight
from mpc import LinearMPC, MPCConfig

CAR_SCENARIOS = ("car_nominal", "car_offset", "car_mismatch", "car_saturation", "car_route", "car_route_follow")


def test_the_built_in_scenarios_name_their_robot():
    assert tuple(scenarios_of("car")) == CAR_SCENARIOS
    assert set(scenarios_of("diff_drive")) == {"nominal", "offset", "mismatch", "disturbance", "noise", "pose_noise",
                                             "saturation", "obstacle", "delay", "actuator_lag", "rate_limit",
                                             "late_odometry", "route_timed", "route_follow"}
    for name in CAR_SCENARIOS:
        scenario = SCENARIOS[name]
        assert scenario.robot == "car" and isinstance(scenario.model, CarParams)
        model = scenario.controller_model()
        assert model.nx == 6 and model.max_steer == 0.6
    mismatch = SCENARIOS["car_mismatch"]
    assert mismatch.plant.m == pytest.approx(0.9) and mismatch.plant.J == pytest.approx(0.0012)
    assert mismatch.plant.b != mismatch.model.b
    saturation = SCENARIOS["car_saturation"]
    assert saturation.torque_limit[0] < saturation.peak_feedforward()[0]  # below what the reference needs


def test_a_scenario_refuses_parameters_of_another_robot():
    with pytest.raises(ValueError, match="must be a CarParams for robot 'car'"):
        Scenario("x", robot="car", plant=SCENARIOS["mismatch"].plant)
    with pytest.raises(ValueError, match="robot='tank'"):
        Scenario("x", robot="tank")


def test_run_scenario_checks_a_ready_made_controller_against_the_robot():
    diff_drive_controller = LinearMPC(diff_drive(), figure_eight(), MPCConfig())
    with pytest.raises(ValueError, match="scenario 'car_offset' runs the 'car' robot"):
        run_scenario(SCENARIOS["car_offset"], diff_drive_controller, duration=0.1)


def test_toml_scenario_of_the_car(tmp_path):
    config = tmp_path / "car.toml"
    config.write_text('[heavy_car]\nbase = "offset"\nrobot = "car"\nduration = 2.0\n'
                      '[heavy_car.plant]\nm = 1.0\nwheelbase = 0.05\n')
    scenario = load_scenarios(config)["heavy_car"]
    assert scenario.robot == "car" and scenario.plant.m == 1.0 and scenario.model == CarParams()
    assert scenario.initial_offset == SCENARIOS["offset"].initial_offset
    record = run_scenario(scenario, "lmpc")
    assert record.output.shape[1] == 6 and compute_metrics(record).failures == 0


def test_compare_robot_car_writes_the_same_files_plus_the_steering_angle(tmp_path):
    out = tmp_path / "car"
    assert main(["compare", "--robot", "car", "--duration", "2", "--scenarios", "car_offset", "--out", str(out),
                 "--quiet"]) == 0
    rows = json.loads((out / "summary.json").read_text())
    assert [r["controller"] for r in rows] == ["open_loop", "nmpc", "lmpc"]
    assert all(r["state_limit_violations"] == 0 for r in rows)
    for name in ("paths", "position_error", "torques", "limited_states"):
        assert (out / f"car_offset_{name}.png").stat().st_size > 20_000
    header = (out / "car_offset_nmpc.csv").read_text().splitlines()[0].split(",")
    assert "delta" in header and "tau_drive_cmd" in header and "dist_tau_steer" in header


def test_default_compare_stays_the_differential_drive(tmp_path):
    assert main(["compare", "--duration", "0.1", "--controllers", "open_loop", "--out", str(tmp_path),
                 "--quiet"]) == 0
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert [r["scenario"] for r in rows] == list(scenarios_of("diff_drive"))


@pytest.mark.slow
def test_car_offset_meets_its_targets():
    """Nominal plant, offset start: every MPC within 0.05 mm RMS after 2 s, open loop 100x worse,
    the steering limit on every sample, no failures."""
    scenario = SCENARIOS["car_offset"]
    results = {name: compute_metrics(run_scenario(scenario, name, nmpc_solver=solver, label=name))
               for name, solver in (("open_loop", "ipopt"), ("nmpc", "ipopt"), ("lmpc", "ipopt"))}
    results["rti"] = compute_metrics(run_scenario(scenario, "nmpc", nmpc_solver="rti"))
    for name in ("nmpc", "rti", "lmpc"):
        m = results[name]
        assert m.rms_position_error_after_2s_m <= 0.05e-3, name  # measured 0.007 (nmpc, rti), 0.013 mm (lmpc)
        assert m.failures == 0 and m.state_limit_violations == 0 and m.max_state_limit_ratio <= 1.0
        assert results["open_loop"].rms_position_error_after_2s_m >= 100 * m.rms_position_error_after_2s_m
    assert np.isfinite(results["open_loop"].max_state_limit_ratio)
