"""Scenarios on a path: the route's timing, the contouring and lap-time metrics against the timed reference's
own numbers, the TOML keys (path, timing, speed) and bad input."""

import numpy as np
import pytest

from experiments.errors import ConfigError
from experiments.metrics import LAP_TOLERANCE, compute_metrics
from experiments.scenario_files import load_scenarios
from experiments.scenarios import SCENARIOS, Scenario, run_scenario
from models import sample_reference

WAYPOINTS = "x,y\n0.0,0.0\n0.6,0.0\n0.6,0.5\n"


@pytest.fixture(scope="module")
def route_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("route")
    (folder / "short.csv").write_text(WAYPOINTS)
    return folder / "short.csv"


@pytest.fixture(scope="module")
def short(route_file):
    return Scenario("short", route=str(route_file), timing_options={"margin": 0.2}, torque_limit=5e-3,
                    duration=4.5)


def test_lap_time_is_when_the_timed_reference_itself_reaches_the_end(short):
    reference = short.path()
    record = run_scenario(short, "nmpc", nmpc_solver="rti")
    metrics = compute_metrics(record)
    # the independent answer: the reference's own first sample within LAP_TOLERANCE of the path's end
    t = np.arange(0, short.duration, 1e-3)
    end = np.asarray(reference.path.position(reference.path.length)).ravel()
    gap = np.hypot(*(np.asarray(reference.position.map(t.size)(t.reshape(1, -1))).T - end).T)
    t_end = t[np.flatnonzero(gap <= LAP_TOLERANCE)[0]]
    assert abs(metrics.lap_time_s - t_end) <= 2 * short.dt
    assert metrics.lap_time_over_optimal == pytest.approx(metrics.lap_time_s / reference.report.optimal_duration)
    assert metrics.failures == 0 and metrics.contour_error_max_m < 1e-3


def test_contour_error_is_the_distance_across_the_path_not_along_it(short):
    """A plant that lags its reference (20 % heavier, open loop) is off in position far more than across the
    path on the straight aisle."""
    from dataclasses import replace

    from models import DiffDriveParams

    heavy = replace(short, name="heavy", plant=DiffDriveParams(m=0.75 * 1.2, J=0.001 * 1.2), duration=1.5)
    metrics = compute_metrics(run_scenario(heavy, "open_loop"), settle_time=0.5)
    assert metrics.max_position_error_m > 5e-3  # behind its reference
    assert metrics.contour_error_max_m < 0.05 * metrics.max_position_error_m  # still on the first, straight aisle
    assert np.isnan(metrics.lap_time_s) and np.isnan(metrics.lap_time_over_optimal)  # the end not reached


def test_metrics_without_a_path_are_nan():
    metrics = compute_metrics(run_scenario(SCENARIOS["nominal"], "open_loop", duration=0.1))
    assert np.isnan(metrics.contour_error_rms_m) and np.isnan(metrics.lap_time_s)


def test_toml_names_a_waypoint_file_relative_to_itself_and_a_speed(route_file):
    config = route_file.parent / "scenarios.toml"
    config.write_text('[cruise]\npath = "short.csv"\nspeed = 0.2\nduration = 2.0\n'
                      '[fastest]\npath = "short.csv"\ntiming_options = {margin = 0.1}\n')
    scenarios = load_scenarios(config)
    cruise, fastest = scenarios["cruise"], scenarios["fastest"]
    assert cruise.timing == "speed" and cruise.route == str(route_file)
    assert cruise.path().report.peak_speed == pytest.approx(0.2, rel=1e-3)
    assert fastest.timing == "time_optimal" and fastest.path().report.duration < cruise.path().report.duration


@pytest.mark.parametrize("changes, message", [
    ({"route": "nowhere"}, r"Scenario.route='nowhere': expected one of \['race_loop', 'warehouse_route'\]"),
    ({"route": "missing.csv"}, "waypoint file 'missing.csv' not found"),
    ({"route": "warehouse_route", "speed": 0.2}, "Scenario.speed=0.2 goes with timing = 'speed'"),
    ({"route": "warehouse_route", "timing": "speed"}, "Scenario.speed must be a positive speed"),
    ({"route": "warehouse_route", "timing": "slow"}, r"Scenario.timing='slow': expected one of"),
    ({"route": "warehouse_route", "timing_options": {"margn": 0.1}}, r"unknown key\(s\) \['margn'\]; valid: margin"),
    ({"path_following": True}, "Scenario.path_following needs a route"),
    ({"timing_options": {"margin": 0.1}}, "need a route"),
])
def test_bad_route_settings_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        Scenario("bad", **changes)


def test_toml_path_must_be_a_string(tmp_path):
    config = tmp_path / "bad.toml"
    config.write_text("[x]\npath = 3\n")
    with pytest.raises(ConfigError, match="path must be a waypoint file name"):
        load_scenarios(config)


def test_the_car_route_is_one_lap_of_the_race_loop_within_the_steering_limit():
    scenario = SCENARIOS["car_route"]
    reference = scenario.path()
    assert reference.path.closed and reference.period == pytest.approx(reference.report.duration)
    assert scenario.duration >= reference.period  # one lap fits in the run
    model = scenario.controller_model()
    assert np.all(scenario.peak_feedforward() <= 0.8 * model.default_torque_limit * (1 + 1e-4))  # margin = 0.2
    steering = sample_reference(model, reference, np.arange(0.0, reference.period, 0.01)).state[:, 3]
    assert np.abs(steering).max() < model.max_steer  # the race loop's corners are within the steering limit


def test_the_path_follower_alone_on_a_scenario_without_a_path_is_a_usage_error(tmp_path, capsys):
    from experiments.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["track", "--controller", "mpcc", "--scenario", "offset", "--out", str(tmp_path), "--quiet"])
    assert exc.value.code == 2
    assert ("mpcc follow(s) a path: it runs on the scenarios with path_following (built in: route_follow, "
            "car_route_follow)") in capsys.readouterr().err


def test_a_campaign_names_a_waypoint_file_relative_to_itself_and_to_its_scenario_file(route_file, tmp_path):
    """The campaign's [scenario] path is relative to the campaign file, a scenario_file's to that file; both
    survive the trip to the workers (CampaignSpec.plain) from another working directory."""
    import os

    from experiments.campaign import load_campaign
    from experiments.campaign.spec import campaign_from_plain

    folder = route_file.parent
    (folder / "scenarios.toml").write_text('[cruise_file]\npath = "short.csv"\nspeed = 0.2\nduration = 2.0\n')
    campaign = folder / "c.toml"
    for scenario in ('[scenario]\nbase = "offset"\npath = "short.csv"\nspeed = 0.2\nduration = 2.0\n',
                     'scenario_file = "scenarios.toml"\nscenario = "cruise_file"\n'):
        campaign.write_text('name = "c"\nsamples = 2\ncontrollers = ["open_loop"]\n' + scenario +
                            '[parameters]\nseed = { dist = "integers", low = 0, high = 9 }\n')
        cwd = os.getcwd()
        os.chdir(tmp_path)  # not where the files are
        try:
            spec = load_campaign(campaign)
            again = campaign_from_plain(spec.plain())
        finally:
            os.chdir(cwd)
        for s in (spec, again):
            assert s.scenario.route == str(route_file.resolve())
            assert s.scenario.path().period is None  # an open path, timed at 0.2 m/s
