"""Sensors (models.sensors): checked against the runner's noise, the model's own maps and the encoder's arithmetic."""

import math

import casadi as ca
import numpy as np
import pytest

from models import (
    CombinedSensor,
    FullStateSensor,
    PoseSensor,
    WheelEncoders,
    car_like,
    combine,
    diff_drive,
)


def measurement_noise_apply(output_state, standard_normal, model, position_std, heading_std, speed_relative_std):
    """``experiments.runner.MeasurementNoise.apply`` as it was before the runner switched to the sensors
    (commit cc0c695), copied here so that the comparison does not depend on the runner's current code."""
    scale = np.full(model.nx, heading_std)
    scale[list(model.position_indices)] = position_std
    scale[model.nq:] = speed_relative_std * np.abs(output_state[model.nq:])
    return output_state + scale * standard_normal


DIFF = diff_drive()
CAR = car_like()
RNG = np.random.default_rng(11)


def states(model, n=20):
    """Random states of ``model``, pseudo-velocities of both signs and near zero."""
    x = RNG.uniform(-2, 2, (n, model.nx))
    x[0, model.nq:] = 0.0
    x[1, model.nq:] = 1e-9
    return x


@pytest.mark.parametrize("model", [DIFF, CAR], ids=["diff_drive", "car"])
def test_full_state_equals_measurement_noise_bit_for_bit(model):
    stds = dict(position_std=2e-3, heading_std=0.01, speed_relative_std=0.05)
    measurement = FullStateSensor(**stds).on(model)
    for x in states(model):
        z = RNG.standard_normal(model.nx)
        expected = measurement_noise_apply(np.asarray(model.output_from_state(x)).ravel(), z, model, **stds)
        got = measurement.measure(x, z)
        assert got.dtype == expected.dtype and np.array_equal(got, expected)


def test_full_state_rows_and_covariance():
    sensor = FullStateSensor(position_std=2e-3, heading_std=0.01, speed_relative_std=0.05, speed_floor=0.02)
    m = sensor.on(DIFF)
    assert (m.ny, m.labels, m.angle_rows) == (5, DIFF.state_labels, (2,))
    x = np.array([0.3, -0.2, 0.7, 0.25, -0.001])
    out = np.asarray(DIFF.output_from_state(x)).ravel()
    np.testing.assert_array_equal(np.asarray(m.h(x)).ravel(), out)
    R = np.asarray(m.covariance(x))
    # independent: variances written out by hand; omega = -0.001 is below the floor 0.02
    expected = np.diag([2e-3**2, 2e-3**2, 0.01**2, (0.05 * 0.25) ** 2, (0.05 * 0.02) ** 2])
    np.testing.assert_allclose(R, expected, rtol=1e-14, atol=0)


@pytest.mark.parametrize("model", [DIFF, CAR], ids=["diff_drive", "car"])
def test_pose_rows_are_output_rows(model):
    m = PoseSensor(position_std=2e-3, heading_std=0.01).on(model)
    rows = [*model.position_indices, model.heading_index]
    assert m.ny == 3 and m.angle_rows == (2,)
    for x in states(model, 5):
        out = np.asarray(model.output_from_state(x)).ravel()
        np.testing.assert_array_equal(np.asarray(m.h(x)).ravel(), out[rows])
        z = RNG.standard_normal(3)
        np.testing.assert_allclose(m.measure(x, z), out[rows] + np.array([2e-3, 2e-3, 0.01]) * z, rtol=0,
                                   atol=1e-15)
    np.testing.assert_allclose(np.asarray(m.covariance(np.zeros(model.nx))), np.diag([4e-6, 4e-6, 1e-4]),
                               rtol=1e-14)


def test_pose_of_the_diff_drive_is_the_axle_midpoint():
    d = DIFF.params.d
    x = np.array([1.0, 2.0, 0.4, 0.1, 0.2])  # mass centre coordinates
    y = np.asarray(PoseSensor(0.0, 0.0).on(DIFF).h(x)).ravel()
    np.testing.assert_allclose(y, [1.0 - d * math.cos(0.4), 2.0 - d * math.sin(0.4), 0.4], atol=1e-15)


def test_pose_is_symbolic_and_differentiable():
    m = PoseSensor(1e-3, 1e-2).on(DIFF)
    x = ca.SX.sym("x", 5)
    H = ca.Function("H", [x], [ca.jacobian(m.h(x), x)])
    x0 = np.array([0.0, 0.0, 0.3, 0.0, 0.0])
    d = DIFF.params.d
    expected = np.array([[1, 0, d * math.sin(0.3), 0, 0], [0, 1, -d * math.cos(0.3), 0, 0], [0, 0, 1, 0, 0]])
    np.testing.assert_allclose(np.asarray(H(x0)), expected, atol=1e-15)


def test_encoder_quantisation():
    cpr, dt = 512, 0.033
    m = WheelEncoders(cpr, dt).on(DIFF)
    step = 2 * math.pi / cpr / dt
    assert WheelEncoders(cpr, dt).speed_resolution == pytest.approx(step, rel=1e-15)
    assert m.ny == 2 and m.angle_rows == ()
    L, r = DIFF.params.L, DIFF.params.r
    for x in states(DIFF, 50):
        y = m.measure(x, RNG.standard_normal(2))
        v, w = x[3], x[4]
        true = np.array([v + w * L / 2, v - w * L / 2]) / r  # the wheel speeds written out
        np.testing.assert_allclose(np.asarray(m.h(x)).ravel(), true, rtol=1e-14)
        counts = y / step
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)  # multiples of q / dt
        assert np.all(np.abs(y - true) <= step / 2 * (1 + 1e-12))
    np.testing.assert_allclose(np.asarray(m.covariance(np.zeros(5))), np.eye(2) * step**2 / 12, rtol=1e-14)


def test_encoder_measurement_ignores_the_draws():
    m = WheelEncoders(100, 0.05).on(DIFF)
    x = np.array([0, 0, 0, 0.2, 1.0])
    np.testing.assert_array_equal(m.measure(x, [0.0, 0.0]), m.measure(x, [5.0, -3.0]))


def test_combined_stacks():
    pose, enc = PoseSensor(2e-3, 0.01), WheelEncoders(256, 0.033)
    full = FullStateSensor(1e-3, 1e-2, 0.1)
    m = combine(enc, pose, full).on(DIFF)
    parts = [enc.on(DIFF), pose.on(DIFF), full.on(DIFF)]
    assert m.ny == 2 + 3 + 5
    assert m.labels == parts[0].labels + parts[1].labels + parts[2].labels
    assert m.angle_rows == (2 + 2, 2 + 3 + 2)
    x = np.array([0.5, 0.1, -2.0, 0.2, 0.7])
    z = RNG.standard_normal(10)
    np.testing.assert_array_equal(m.measure(x, z), np.concatenate(
        [parts[0].measure(x, z[:2]), parts[1].measure(x, z[2:5]), parts[2].measure(x, z[5:])]))
    R = np.asarray(m.covariance(x))
    expected = np.zeros((10, 10))
    expected[:2, :2] = np.asarray(parts[0].covariance(x))
    expected[2:5, 2:5] = np.asarray(parts[1].covariance(x))
    expected[5:, 5:] = np.asarray(parts[2].covariance(x))
    np.testing.assert_array_equal(R, expected)
    assert CombinedSensor([pose]).on(DIFF).ny == 3


@pytest.mark.parametrize("make,field", [
    (lambda: PoseSensor(-1e-3, 0.01), "position_std"),
    (lambda: PoseSensor(1e-3, float("nan")), "heading_std"),
    (lambda: FullStateSensor(speed_relative_std=-0.1), "speed_relative_std"),
    (lambda: FullStateSensor(speed_floor=0.0), "speed_floor"),
    (lambda: WheelEncoders(0, 0.033), "counts_per_revolution"),
    (lambda: WheelEncoders(-5, 0.033), "counts_per_revolution"),
    (lambda: WheelEncoders(512, float("nan")), "dt"),
    (lambda: CombinedSensor(()), "sensors"),
    (lambda: CombinedSensor((PoseSensor(1e-3, 1e-3), "gps")), "sensors"),
])
def test_bad_specs_name_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_bad_measure_sizes_and_models():
    m = PoseSensor(1e-3, 1e-3).on(DIFF)
    with pytest.raises(ValueError, match="x must have 5 entries"):
        m.measure(np.zeros(6), np.zeros(3))
    with pytest.raises(ValueError, match="x must be finite"):
        m.measure([0, 0, np.nan, 0, 0], np.zeros(3))
    with pytest.raises(ValueError, match="normals must have 3 entries"):
        m.measure(np.zeros(5), np.zeros(5))
    with pytest.raises(ValueError, match="wheel_speeds.*car"):
        WheelEncoders(512, 0.033).on(CAR)
    with pytest.raises(TypeError, match="models.Robot"):
        PoseSensor(1e-3, 1e-3).on("diff_drive")
