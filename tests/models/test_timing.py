"""Time-optimal timing against closed forms (bang-bang line, inner-wheel circle), a second method
(forward/backward integration of the extreme accelerations), the limits at every millisecond of the
returned reference, the robots' physics (open-loop feedforward on the plant), and every bad input."""

import math
import re

import casadi as ca
import numpy as np
import pytest

from models import (
    DiffDriveParams,
    PathReference,
    Plant,
    builtin_path,
    car_like,
    check_drivable,
    diff_drive,
    diff_drive_flatness,
    feedforward_function,
    make_robot,
    optimal_speed_profile,
    path_from_curve,
    path_from_waypoints,
    reduce_lagrangian,
    sample_reference,
    time_optimal,
    torque_coefficients,
    zoh_feedforward,
)
from tests.closed_forms import inverse_example_2_11

P = DiffDriveParams()
DD = diff_drive(P)
CAR = car_like()
TAU = 1e-3  # N m: the saturation scenario's limit
CAR_LIMIT = (1.4e-3, 2.5e-4)  # the car_saturation scenario's


@pytest.fixture(scope="module")
def warehouse():
    return builtin_path("warehouse_route")


@pytest.fixture(scope="module")
def warehouse_reference(warehouse):
    return time_optimal(warehouse, DD, torque_limit=TAU, wheel_speed_limit=14.0, margin=0.1)


def diff_drive_torques(geo, a, b):
    """Wheel torques along a path from Example 2.11's formula with v = s', w = k s', v' = s'', w' = k' b + k a."""
    v = np.sqrt(b)
    k, dk = geo[:, 3], geo[:, 4]
    return np.array([inverse_example_2_11(vi, ki * vi, ai, dki * bi + ki * ai, P.m, P.J, P.L, P.r, P.d)
                     for vi, ki, dki, ai, bi in zip(v, k, dk, a, b)])


def test_straight_line_from_rest_to_rest_is_bang_bang():
    length = 1.2
    path = path_from_waypoints([(0.3, 0.2), (0.3 + length, 0.2)])
    a_max = 2 * TAU / (P.r * P.m)
    profile = optimal_speed_profile(path, DD, torque_limit=TAU)
    assert profile.duration == pytest.approx(2 * math.sqrt(length / a_max), rel=1e-6)
    half = profile.s[1:] <= length / 2 + 1e-12
    np.testing.assert_allclose(profile.a[half], a_max, rtol=1e-4)  # full torque forward, then back
    np.testing.assert_allclose(profile.a[~half], -a_max, rtol=1e-4)
    reference = time_optimal(path, DD, torque_limit=TAU, smoothing_time=0.1)
    report = reference.report
    # The kernel averages the acceleration (never above a_max) and spreads start and stop over
    # 0.05 s each: the smoothing costs its width, and whatever the fit's overshoot (below 1e-5 of
    # a_max) costs as T / sqrt(scale) with the torque limit scaled by `scale`.
    scale = float(report.torque_scale[0])
    assert 1 - 1e-4 < scale <= 1
    assert report.smoothing_cost == pytest.approx(0.1 + report.optimal_duration * (1 / math.sqrt(scale) - 1),
                                                  rel=1e-6)
    t = np.arange(0, report.duration + 0.5, 1e-3)
    samples = sample_reference(DD, reference, t)
    assert np.abs(samples.torque).max() <= TAU * (1 + 1e-9)
    assert np.abs(samples.torque).max() == pytest.approx(TAU, rel=1e-3)
    # At rest (t = 0 and after the end) finite, along the path's tangent, at the speed floor.
    np.testing.assert_allclose(samples.output[0], [0.3, 0.2, 0.0, reference.rest_speed, 0.0], atol=1e-10)
    np.testing.assert_allclose(samples.output[-1], [0.3 + length, 0.2, 0.0, reference.rest_speed, 0.0],
                               atol=1e-10)
    np.testing.assert_allclose(samples.torque[[0, -1]], 0.0, atol=1e-12)


def test_torque_coefficients_from_the_inverse_dynamics_match_example_2_11(warehouse):
    s = np.linspace(0, warehouse.length, 301)
    coefficients = torque_coefficients(warehouse, DD, s)
    geo = warehouse.sample(s)
    rng = np.random.default_rng(3)
    a, b = rng.uniform(-0.3, 0.3, s.size), rng.uniform(0.01, 0.3, s.size)
    # Up to the spline's departure from arc length (|p'| - 1 ~ 1e-9 and its slope): 1e-5 of the 1 mN m limit.
    np.testing.assert_allclose(coefficients.torque(a, b), diff_drive_torques(geo, a, b), rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(coefficients.C, 0, atol=1e-15)  # no s' term: no friction
    np.testing.assert_allclose(coefficients.D, 0, atol=1e-15)
    # The car's steering damping c delta' = c wheelbase k' s' / (1 + (wheelbase k)^2) is its C term.
    car = torque_coefficients(warehouse, CAR, s)
    l, c = CAR.params.wheelbase, CAR.params.steering_damping
    np.testing.assert_allclose(car.C[:, 1], c * l * geo[:, 4] / (1 + (l * geo[:, 3]) ** 2), rtol=1e-8, atol=1e-15)


def test_circle_speed_is_set_by_the_inner_wheel():
    radius = 0.5
    path = path_from_curve(lambda u: ca.vertcat(1.1 + radius * ca.cos(u), 0.9 + radius * ca.sin(u)), 0,
                           2 * math.pi, closed=True)
    # At constant speed (a = 0) the inner (left) wheel needs r m d b (1 / (2 R^2) + 1 / (L R)).
    b = TAU / (P.r * P.m * P.d * (1 / (2 * radius**2) + 1 / (P.L * radius)))
    assert math.sqrt(b) == pytest.approx(0.44, abs=0.005)  # DESIGN section 6
    reference = time_optimal(path, DD, torque_limit=TAU)
    report = reference.report
    assert report.optimal_duration == pytest.approx(2 * math.pi * radius / math.sqrt(b), rel=1e-6)
    assert report.duration == pytest.approx(report.optimal_duration, rel=1e-9)  # nothing to smooth
    assert reference.period == report.duration
    t = np.arange(0, 2 * report.duration, 1e-3)
    samples = sample_reference(DD, reference, t)
    np.testing.assert_allclose(samples.output[:, 3], math.sqrt(b), rtol=1e-6)
    np.testing.assert_allclose(samples.torque[:, 1], -TAU, rtol=1e-5)  # the inner wheel at its limit
    assert np.abs(samples.torque[:, 0]).max() < 0.9 * TAU


def forward_backward_duration(path, tau, wheel_speed, step=0.002):
    """Second method: the least time by integrating the extreme accelerations forwards from rest and
    backwards from rest under the maximum-velocity curve (TOPP-RA-like), with Example 2.11's torques
    and the wheel speeds (v +- w L / 2) / r."""
    s = np.linspace(0, path.length, int(math.ceil(path.length / step)) + 1)
    ds = s[1] - s[0]
    geo = path.sample(s)
    # tau_j = alpha_j a + beta_j b for the two wheels (from the formula at (a, b) = (1, 1) and (0, 1)).
    zero, one = np.zeros(s.size), np.ones(s.size)
    beta = diff_drive_torques(geo, zero, one)
    alpha = diff_drive_torques(geo, one, one) - beta
    assert np.all(alpha > 0)

    def accel_range(i, b):
        lower = ((-tau - beta[i] * b) / alpha[i]).max()
        upper = ((tau - beta[i] * b) / alpha[i]).min()
        return lower, upper

    # Maximum-velocity curve: the largest b with lower <= upper, pairwise over the wheels, and the wheel speeds.
    mvc = (wheel_speed * P.r / (1 + np.abs(geo[:, 3]) * P.L / 2)) ** 2
    for j in range(2):
        for k in range(2):
            slope = beta[:, k] / alpha[:, k] - beta[:, j] / alpha[:, j]
            room = tau / alpha[:, j] + tau / alpha[:, k]
            mvc = np.where(slope > 0, np.minimum(mvc, room / np.where(slope > 0, slope, 1)), mvc)
    b = np.zeros(s.size)
    for i in range(s.size - 1):  # forward: full acceleration, under the curve
        b[i + 1] = min(mvc[i + 1], b[i] + 2 * ds * max(accel_range(i, b[i])[1], 0.0))
    b[-1] = 0.0
    for i in range(s.size - 1, 0, -1):  # backward from rest: full deceleration
        b[i - 1] = min(b[i - 1], b[i] - 2 * ds * min(accel_range(i, b[i])[0], 0.0))
    return float(np.sum(2 * ds / (np.sqrt(b[:-1]) + np.sqrt(b[1:]))))


def test_warehouse_duration_agrees_with_a_second_method(warehouse, warehouse_reference):
    report = warehouse_reference.report  # 0.9 mN m and 12.6 rad/s (margin 0.1)
    second = forward_backward_duration(warehouse, 0.9 * TAU, 0.9 * 14.0)
    # Measured: 45.480 s (convex problem, 5 mm grid) and 45.478 s (forward/backward, 2 mm grid).
    assert report.optimal_duration == pytest.approx(second, rel=0.03)
    assert report.optimal_duration == pytest.approx(second, rel=0.005)
    assert report.duration >= report.optimal_duration + 0.1 - 1e-9  # at least the kernel's width
    assert report.smoothing_cost == pytest.approx(report.duration - report.optimal_duration)
    assert report.smoothing_cost < 0.01 * report.optimal_duration
    # Without the wheel-speed limit the robot is faster, and the second method agrees again.
    plain = optimal_speed_profile(warehouse, DD, torque_limit=TAU)
    assert plain.duration < report.optimal_duration
    assert plain.duration == pytest.approx(forward_backward_duration(warehouse, TAU, np.inf), rel=0.005)


def test_warehouse_reference_keeps_every_limit_at_every_millisecond(warehouse, warehouse_reference):
    reference = warehouse_reference
    assert isinstance(reference, PathReference) and reference.period is None
    duration = reference.report.duration
    t = np.arange(0, duration + 2.0, 1e-3)
    samples = sample_reference(DD, reference, t)
    assert np.all(np.isfinite(samples.torque)) and np.all(np.isfinite(samples.state))
    limit = 0.9 * TAU  # margin 0.1
    assert np.abs(samples.torque).max() <= limit * (1 + 1e-9)
    assert np.abs(samples.torque).max() > 0.99 * limit  # and it uses them
    wheels = np.asarray(DD.wheel_speeds.map(t.size)(samples.state.T))
    assert np.abs(wheels).max() <= 0.9 * 14.0 * (1 + 1e-9)
    np.testing.assert_allclose(reference.report.peak_torque_ratio, np.abs(samples.torque).max(axis=0) / limit,
                               rtol=1e-6)
    # From rest at the first waypoint, heading along the first aisle, to rest at the last.
    first, last = warehouse.waypoints[0], warehouse.waypoints[-1]
    np.testing.assert_allclose(samples.output[0, :3], [*first, 0.0], atol=1e-12)
    after = t > duration
    np.testing.assert_allclose(samples.output[after, :2], np.tile(last, (after.sum(), 1)), atol=1e-12)
    np.testing.assert_allclose(samples.output[after, 2], np.pi, atol=1e-9)  # along the last aisle (-x)
    assert np.abs(samples.output[:, 3]).max() <= reference.report.peak_speed * (1 + 1e-12)


def test_feedforward_of_the_timed_path_drives_the_plant_along_it(warehouse_reference):
    """Physics: the inverse-dynamics torques, held over samples (midpoint rule), drive the nominal plant
    from rest along the path."""
    dt, seconds = 0.01, 12.0
    torque = zoh_feedforward(DD, warehouse_reference, dt)
    plant = Plant(DD, dt)
    start = sample_reference(DD, warehouse_reference, [0.0])
    # The reference state at t = 0 has the speed floor (rest_speed) and the turn rate of that creep ...
    np.testing.assert_allclose(start.output[0, 3:], [warehouse_reference.rest_speed, 0.0], atol=1e-12)
    x = start.state[0].copy()
    x[3:] = 0.0  # ... the plant starts truly at rest
    errors = []
    for k in range(int(seconds / dt)):
        x = plant.step(x, np.asarray(torque(k * dt)).ravel())
        axle = np.asarray(DD.axle_from_state(x)).ravel()
        errors.append(np.hypot(*(axle[:2] - np.asarray(warehouse_reference.position((k + 1) * dt)).ravel())))
    travelled = np.hypot(*(axle[:2] - start.output[0, :2]))
    assert travelled > 1.0
    assert max(errors) < 1e-4


def test_car_laps_the_race_loop_within_its_limits():
    path = builtin_path("race_loop")
    reference = time_optimal(path, CAR, torque_limit=CAR_LIMIT)
    report = reference.report
    assert reference.period == report.duration and report.duration >= report.optimal_duration
    t = np.arange(0, 2 * report.duration, 1e-3)  # two laps: the join included
    samples = sample_reference(CAR, reference, t)
    assert np.all(np.abs(samples.torque) <= np.array(CAR_LIMIT) * (1 + 1e-9))
    assert np.abs(samples.state[:, 3]).max() <= CAR.max_steer
    # The lap join: every derivative the car's flatness map uses repeats after a lap.
    D = reference.derivatives(4)
    for t0 in (0.0, 0.37 * report.duration):
        np.testing.assert_allclose(np.asarray(D(t0 + report.duration)), np.asarray(D(t0)), rtol=1e-9, atol=1e-9)
    feedforward = feedforward_function(CAR, reference)
    for t0 in (0.0, 0.01, 0.5 * report.duration):
        np.testing.assert_allclose(np.asarray(feedforward(t0 + report.duration)[2]),
                                   np.asarray(feedforward(t0)[2]), rtol=1e-9, atol=1e-15)


def test_car_cannot_drive_corners_tighter_than_its_steering():
    path = builtin_path("warehouse_route", smoothing=0.05)  # curvature 20 1/m: atan(0.05 * 20) = 0.785 rad
    with pytest.raises(ValueError, match=r"not drivable by 'car_like': at s = [\d.]+ m, point \([\d.]+, [\d.]+\), "
                                         r"curvature [\d.]+ 1/m, it needs delta = [\d.]+ outside the robot's limits "
                                         r"\[-0\.6, 0\.6\]") as error:
        check_drivable(path, CAR)
    found = re.search(r"at s = ([\d.]+) m, point \(([\d.]+), ([\d.]+)\), curvature ([\d.]+) 1/m, it needs delta = "
                      r"([\d.]+)", str(error.value))
    assert found is not None
    s_bad, x, y, k, delta = map(float, found.groups())
    assert delta == pytest.approx(math.atan(CAR.params.wheelbase * k), rel=1e-3) and delta > CAR.max_steer
    np.testing.assert_allclose(np.asarray(path.position(s_bad)).ravel(), [x, y], atol=1e-3)
    with pytest.raises(ValueError, match="not drivable by 'car_like'"):
        time_optimal(path, CAR, torque_limit=CAR_LIMIT)
    check_drivable(builtin_path("warehouse_route"), CAR)  # 0.15 m corners: delta = 0.32 rad
    check_drivable(path, DD)  # the diff drive turns on the spot


def cubic_drag_robot():
    """A diff drive with air-drag-like damping (force -c |v|^2 v): torques not affine in (s'', s'^2)."""
    q, dq = ca.SX.sym("q", 3), ca.SX.sym("dq", 3)
    c, s = ca.cos(q[2]), ca.sin(q[2])
    S = ca.vertcat(ca.horzcat(c, 0), ca.horzcat(s, 0), ca.horzcat(0, 1))
    E = ca.vertcat(ca.horzcat(c, c), ca.horzcat(s, s), ca.horzcat(P.L / 2, -P.L / 2)) / P.r
    base = reduce_lagrangian(q, dq, E, lagrangian=0.5 * P.m * ca.sumsqr(dq[:2]) + 0.5 * P.J * dq[2] ** 2,
                             kinematics=S, constraints=ca.horzcat(-s, c, 0),
                             dissipation=0.25 * 0.1 * ca.sumsqr(dq[:2]) ** 2, name="drag")
    return make_robot(base, flatness=diff_drive_flatness, flat_order=3, angle_indices=(2,),
                      default_torque_limit=TAU)


@pytest.mark.parametrize(("robot", "kwargs", "message"), [
    (DD, {"margin": 1.0}, r"margin must be a number in \[0, 1\)"),
    (DD, {"torque_limit": -1e-3}, "torque_limit must be positive"),
    (DD, {"torque_limit": math.inf}, "nothing bounds the speed"),
    (CAR, {"wheel_speed_limit": 10.0}, "robot 'car_like' declares no wheel_speeds"),
    (DD, {"speed_limit": 0.0}, "speed_limit must be a positive finite number"),
    (DD, {"smoothing_time": -0.1}, "smoothing_time must be a positive finite number"),
    (DD, {"rest_speed": math.nan}, "rest_speed must be a positive finite number"),
    (DD, {"grid_step": 0}, "grid_step must be a positive finite number"),
])
def test_bad_limits_are_refused(warehouse, robot, kwargs, message):
    with pytest.raises(ValueError, match=message):
        time_optimal(warehouse, robot, **kwargs)


def test_torques_not_affine_along_the_path_are_refused():
    path = path_from_waypoints([(0, 0), (1, 0), (1, 1)])
    with pytest.raises(ValueError, match=r"robot 'drag': its torques along path 'waypoints' are not of the form "
                                         r"A s'' \+ B s'\^2 \+ C s' \+ D at s = "):
        time_optimal(path, cubic_drag_robot())


def test_speed_limit_caps_the_speed_and_time_scaling_keeps_the_path():
    path = path_from_waypoints([(0, 0), (1.5, 0), (1.5, 1.0)], smoothing=0.15)
    reference = time_optimal(path, DD, torque_limit=TAU, speed_limit=0.3)
    assert reference.report.peak_speed <= 0.3 * (1 + 1e-9)
    assert reference.report.peak_speed > 0.299
    faster = reference.time_scaled(2.0)
    assert isinstance(faster, PathReference) and faster.report is None
    t = np.linspace(0, reference.report.duration / 2, 7)
    np.testing.assert_allclose(np.asarray(faster.position.map(7)(t)), np.asarray(reference.position.map(7)(2 * t)),
                               atol=1e-15)
    moving = reference.sample(2 * t)[:, 3] > 2 * reference.rest_speed
    np.testing.assert_allclose(faster.sample(t)[moving, 3], 2 * reference.sample(2 * t)[moving, 3], rtol=1e-12)
