"""Late measurements in the experiments: the runner's queue, the late_odometry scenario, its TOML key and rows."""

import math
from dataclasses import replace

import numpy as np
import pytest

from experiments.compare import run_comparison
from experiments.errors import ConfigError
from experiments.runner import run_closed_loop, start_state
from experiments.scenario_files import load_scenarios
from experiments.scenarios import SCENARIOS, UNCOMPENSATED, Scenario
from models import PoseSensor, diff_drive, figure_eight
from mpc import ExtendedKalmanFilter, LinearMPC, MPCConfig, OpenLoop

DT = 0.033
STD = (2e-3, 0.01)
MODEL, REFERENCE = diff_drive(), figure_eight()
OFFSET = (0.05, -0.05, 0.2)  # off the reference, where the estimators start: they have something to correct


def _run(sensor_delay, estimator_delay, steps=60):
    controller = OpenLoop(MODEL, REFERENCE, MPCConfig())
    ekf = ExtendedKalmanFilter(MODEL, PoseSensor(*STD, delay=estimator_delay), DT, x0=np.zeros(5), disturbance=False)
    return run_closed_loop(controller, MODEL, REFERENCE, steps, DT, x0=start_state(MODEL, REFERENCE, OFFSET),
                           plant_method="rk4",
                           sensor=PoseSensor(*STD, delay=sensor_delay), estimator=ekf, seed=4)


@pytest.mark.parametrize("delay, lag", [(DT, 1), (1.5 * DT, 2)])
def test_the_estimator_sees_each_reading_only_after_its_delay(delay, lag):
    """The run's estimates equal an offline replay that gives the EKF the reading of t_j (what the sensor
    measured then, in the record) at the first sample at or after t_j + delay, stamped t_j."""
    record = _run(delay, delay)
    replay = ExtendedKalmanFilter(MODEL, PoseSensor(*STD, delay=delay), DT, x0=np.zeros(5), disturbance=False)
    replay.reset(record.reference_state[0])
    for k in range(record.steps):
        u = record.u_applied[k - 1] if k else None
        if k >= lag:
            est = replay.update(record.measurement[k - lag], u, record.t[k], measured_at=record.t[k - lag])
        else:
            est = replay.update(np.full(3, np.nan), u, record.t[k])
        np.testing.assert_allclose(record.measured[k], est.x, rtol=0, atol=1e-12)
    assert list(record.estimate_skipped[:lag + 1]) == [True] * lag + [False]  # nothing arrives for lag samples


def test_an_estimator_without_the_delay_fuses_the_reading_as_of_now():
    """Uncompensated: the EKF that knows no delay gets the reading of t_{k-1} at t_k as a reading of t_k; its
    estimate is behind the robot, further from the true state than the compensated one's."""
    blind, knowing = _run(DT, 0.0), _run(DT, DT)
    replay = ExtendedKalmanFilter(MODEL, PoseSensor(*STD), DT, x0=np.zeros(5), disturbance=False)
    replay.reset(blind.reference_state[0])
    for k in range(blind.steps):
        est = replay.update(blind.measurement[k - 1] if k else np.full(3, np.nan),
                            blind.u_applied[k - 1] if k else None, blind.t[k])
        np.testing.assert_allclose(blind.measured[k], est.x, rtol=0, atol=1e-12)

    def error(record):
        return np.hypot(*(record.estimate_output[20:, :2] - record.output[20:-1, :2]).T).mean()

    assert error(knowing) < 0.2 * error(blind)  # 0.5 mm against 9.4 mm


def test_a_late_sensor_without_an_estimator_is_refused():
    controller = LinearMPC(MODEL, REFERENCE, MPCConfig(horizon=5, Q_terminal=np.diag([1e5, 1e5, 100.0, 10.0, 0.1])))
    with pytest.raises(ValueError, match="arrive 0.033 s late: give an estimator"):
        run_closed_loop(controller, MODEL, REFERENCE, 3, DT, sensor=PoseSensor(*STD, delay=DT))


def test_late_odometry_is_pose_noise_with_a_one_sample_delay():
    late, pose = SCENARIOS["late_odometry"], SCENARIOS["pose_noise"]
    assert late == replace(pose, name="late_odometry", description=late.description, measurement_delay=DT,
                           compare_estimators=())
    assert late.compensations == (True, False) and pose.compensations == (True,)
    assert late.sensor_spec().delay == DT and late.sensor_spec(assumed=True, compensated=False).delay == DT * 0
    assert late.make_estimator().delay_samples == 1 and late.make_estimator(compensated=False).delay_samples == 0
    assert late.sensor_spec(compensated=False).delay == DT  # the robot's sensor is late either way


@pytest.mark.parametrize("changes, words", [
    ({"measurement_delay": -0.01}, "Scenario.measurement_delay must be a non-negative finite number"),
    ({"measurement_delay": math.nan}, "Scenario.measurement_delay must be a non-negative finite number"),
    ({"measurement_delay": "0.03"}, "Scenario.measurement_delay must be a non-negative finite number"),
    ({"measurement_delay": DT, "sensor": "pose"}, "late readings need an estimator"),
    ({"measurement_delay": DT, "sensor": "pose", "estimator": "ekf", "compare_estimators": ("none",)},
     "late readings need an estimator"),
    ({"measurement_delay": 2 * DT, "sensor": "pose", "noise_position": 1e-3, "noise_heading": 1e-2,
      "estimator": "mhe", "estimator_options": {"horizon": 2}}, "more than the MHE's window of 2 samples"),
])
def test_scenario_refuses_bad_measurement_delays(changes, words):
    with pytest.raises(ValueError, match=words):
        Scenario("bad", **changes)


def test_toml_key_measurement_delay(tmp_path):
    path = tmp_path / "late.toml"
    path.write_text('[later_odometry]\nbase = "late_odometry"\nmeasurement_delay = 0.066\n')
    s = load_scenarios(path)["later_odometry"]
    assert s.measurement_delay == 0.066 and s.make_estimator().delay_samples == 2 and s.estimator == "ekf"
    path.write_text('[bad_odometry]\nbase = "pose_noise"\nmeasurement_delay = -1.0\n')
    with pytest.raises(ConfigError, match="Scenario.measurement_delay must be a non-negative"):
        load_scenarios(path)


def test_comparison_rows_with_and_without_the_estimators_compensation():
    scenario = replace(SCENARIOS["late_odometry"],
                       mpc=MPCConfig(dt=DT, horizon=5, Q_terminal=np.diag([1e5, 1e5, 100.0, 10.0, 0.1])))
    runs = run_comparison([scenario], ["open_loop", "lmpc"], duration=0.3)
    assert [run.record.controller for run in runs] == ["open_loop", "lmpc+ekf", f"lmpc{UNCOMPENSATED}+ekf"]
    assert all(run.metrics.failures == 0 for run in runs)
    assert [run.record.estimate_skipped[0] for run in runs[1:]] == [True, True]  # no reading at t = 0
