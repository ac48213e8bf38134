"""MPCConfig's input_delay, actuator_time_constant and torque_rate_limit: bad values refused with clear errors."""

import math

import numpy as np
import pytest

from models import diff_drive
from mpc import MPCConfig


@pytest.mark.parametrize("value, words", [
    (-0.01, "non-negative finite number of seconds"),
    (math.nan, "non-negative finite number of seconds"),
    (math.inf, "non-negative finite number of seconds"),
    (True, "non-negative finite number of seconds"),
    ("0.1", "non-negative finite number of seconds"),
    (21 * 0.033, "longer than the horizon"),
])
def test_input_delay_refuses_bad_values(value, words):
    with pytest.raises(ValueError, match=f"MPCConfig.input_delay.*{words}"):
        MPCConfig(horizon=20, dt=0.033, input_delay=value)


def test_input_delay_accepts_fractions_and_the_whole_horizon():
    assert MPCConfig(input_delay=1.5 * 0.033).input_delay == pytest.approx(0.0495)
    assert MPCConfig(horizon=5, input_delay=5 * 0.033).input_delay == pytest.approx(0.165)


@pytest.mark.parametrize("name", ["actuator_time_constant", "torque_rate_limit"])
@pytest.mark.parametrize("value", [-1.0, 0.0, math.nan, math.inf, True, "1", [1.0, math.nan], [], np.ones((2, 2))])
def test_per_input_options_refuse_bad_values(name, value):
    with pytest.raises(ValueError, match=f"MPCConfig.{name} must be None, one positive finite number"):
        MPCConfig(**{name: value})


@pytest.mark.parametrize("name", ["actuator_time_constant", "torque_rate_limit"])
def test_per_input_options_resolve_to_one_per_input(name):
    model = diff_drive()
    assert np.array_equal(getattr(MPCConfig(**{name: 0.5}).resolved(model), name), [0.5, 0.5])
    assert np.array_equal(getattr(MPCConfig(**{name: (0.5, 0.25)}).resolved(model), name), [0.5, 0.25])
    with pytest.raises(ValueError, match=f"MPCConfig.{name} must be one number or 2 .* got 3"):
        MPCConfig(**{name: (0.5, 0.25, 1.0)}).resolved(model)


def test_configs_with_the_new_fields_compare_by_value():
    assert MPCConfig(torque_rate_limit=(1.0, 2.0)) == MPCConfig(torque_rate_limit=[1.0, 2.0])
    assert MPCConfig(input_delay=0.066) != MPCConfig()
    assert hash(MPCConfig(actuator_time_constant=0.066)) == hash(MPCConfig(actuator_time_constant=0.066))
