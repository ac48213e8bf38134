"""The drive in the experiments: scenario fields, TOML keys, the plant's drive in the runner, rate_violations,
and the compensated / uncompensated rows of the comparison."""

import math
from dataclasses import replace

import numpy as np
import pytest

from experiments.compare import run_comparison
from experiments.errors import ConfigError
from experiments.metrics import RATE_TOLERANCE, compute_metrics
from experiments.runner import run_closed_loop
from experiments.scenario_files import load_scenarios
from experiments.scenarios import SCENARIOS, UNCOMPENSATED, Scenario
from models import diff_drive, figure_eight
from mpc import MPCConfig, OpenLoop

DT = 0.033
P = np.diag([1e5, 1e5, 100.0, 10.0, 0.1])  # a fixed terminal weight: cheap builds


@pytest.mark.parametrize("changes, words", [
    ({"input_delay": -0.01}, "Scenario.input_delay must be a non-negative finite number"),
    ({"input_delay": math.nan}, "Scenario.input_delay must be a non-negative finite number"),
    ({"actuator_time_constant": 0.0}, "Scenario.actuator_time_constant must be None, one positive"),
    ({"torque_rate_limit": [0.1, math.nan]}, "Scenario.torque_rate_limit must be None, one positive"),
    ({"torque_rate_limit": (0.1, 0.2, 0.3)}, "Scenario.torque_rate_limit must be None, one positive"),
    ({"drive_slews": True}, "Scenario.drive_slews needs a torque_rate_limit"),
    ({"drive_slews": 1, "torque_rate_limit": 0.1}, "Scenario.drive_slews must be true or false"),
    ({"input_delay": 21 * DT}, "MPCConfig.input_delay=.* longer than the horizon"),
])
def test_scenario_refuses_bad_drive_values(changes, words):
    with pytest.raises(ValueError, match=words):
        Scenario("bad", **changes)


def test_built_in_drive_scenarios_and_their_configurations():
    delay, lag, rate = SCENARIOS["delay"], SCENARIOS["actuator_lag"], SCENARIOS["rate_limit"]
    assert delay.input_delay == pytest.approx(2 * DT) and lag.actuator_time_constant == pytest.approx(2 * DT)
    assert rate.torque_rate_limit * DT < 2.4e-3  # below the first samples' steps from the offset start
    for s in (delay, lag, rate):
        assert s.compensations == (True, False) and s.initial_offset == SCENARIOS["offset"].initial_offset
    assert SCENARIOS["offset"].compensations == (True,)
    assert delay.mpc_config().input_delay == pytest.approx(2 * DT) and delay.mpc_config(False).input_delay == 0
    assert rate.mpc_config().torque_rate_limit == 0.02 and rate.mpc_config(False).torque_rate_limit is None
    assert rate.plant_drive()["torque_rate_limit"] is None and rate.plant_drive()["torque_rate_bound"] == 0.02


def test_toml_keys_of_the_drive(tmp_path):
    path = tmp_path / "drive.toml"
    path.write_text('[slow_drive]\nbase = "offset"\ninput_delay = 0.05\nactuator_time_constant = [0.05, 0.06]\n'
                    'torque_rate_limit = 0.1\ndrive_slews = true\n[slow_drive.mpc]\ntorque_rate_limit = 0.05\n')
    s = load_scenarios(path)["slow_drive"]
    assert (s.input_delay, s.actuator_time_constant, s.torque_rate_limit, s.drive_slews) == \
        (0.05, (0.05, 0.06), 0.1, True)
    assert s.mpc_config().torque_rate_limit == 0.1 and s.mpc_config(False).torque_rate_limit == 0.05
    path.write_text('[bad_drive]\ninput_delay = -1.0\n')
    with pytest.raises(ConfigError, match="Scenario.input_delay must be a non-negative"):
        load_scenarios(path)


def test_runner_passes_the_drive_and_rate_violations_count_the_applied_changes():
    model, reference = diff_drive(), figure_eight()
    controller = OpenLoop(model, reference, MPCConfig())
    ideal = run_closed_loop(controller, model, reference, 30, DT, plant_method="rk4", torque_rate_bound=4.2e-4)
    assert np.array_equal(ideal.u_drive, ideal.u_applied)
    by_hand = int(np.count_nonzero(np.abs(np.diff(ideal.u_applied, axis=0)) > 4.2e-4 * DT + RATE_TOLERANCE))
    # the right wheel's feedforward changes faster than 4.2e-4 N m / s over the first second, the left one's slower
    assert compute_metrics(ideal).rate_violations == by_hand == 29
    delayed = run_closed_loop(controller, model, reference, 30, DT, plant_method="rk4", input_delay=2 * DT)
    assert np.array_equal(delayed.u_drive[2:], delayed.u_applied[:-2])  # the command of two samples before
    assert compute_metrics(delayed).rate_violations == 0  # no bound: not counted


def test_comparison_rows_with_and_without_compensation():
    scenario = replace(SCENARIOS["delay"], mpc=MPCConfig(dt=DT, horizon=5, Q_terminal=P))
    runs = run_comparison([scenario], ["open_loop", "lmpc"], duration=0.2)
    assert [run.record.controller for run in runs] == ["open_loop", "lmpc", f"lmpc{UNCOMPENSATED}"]
    assert all(run.metrics.failures == 0 for run in runs)
