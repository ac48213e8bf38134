"""Reliability issue 25, items 2 and 14: numpy scalars as parameters, and sampling far from t = 0.

Item 2: ``car_like(max_steer=np.float32(0.5))`` was refused as outside (0, pi/2); the parameter
checks of the models accept numpy numbers as ``CarParams`` does, and refuse booleans and strings
with a ValueError naming the argument.

Item 14: ``straight_line().sample([1e9])`` tried to allocate 745 GiB: the heading was unwrapped
along a 0.01 s grid over all of [0, t]. The number of evaluations no longer grows with t; the
headings are checked against the closed forms of a circle (tangent angle w t + pi/2).
"""

import math

import casadi as ca
import numpy as np
import pytest

from models import (
    CarParams,
    DiffDriveParams,
    Plant,
    Reference,
    car_like,
    circle,
    diff_drive,
    figure_eight,
    reference_from_expression,
    straight_line,
)

W = 2 * math.pi / 30  # the circle's angular rate


def ring(t):
    """The default circle without its period: the heading is unwrapped along time, not per period."""
    return ca.vertcat(1.1 + 0.5 * ca.cos(W * t), 0.9 + 0.5 * ca.sin(W * t))


class CountingFlat(ca.Callback):
    """A reference's ``flat`` Function that counts the instants it is evaluated at."""

    def __init__(self, flat: ca.Function) -> None:
        ca.Callback.__init__(self)
        self.flat, self.points = flat, 0
        self.construct("counting_flat", {})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(1, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(7, 1)

    def eval(self, arg):
        self.points += 1
        return [self.flat(arg[0])]


def counting(ref: Reference, period: float | None = None) -> tuple[Reference, CountingFlat]:
    flat = CountingFlat(ref.flat)
    return Reference(name=ref.name, position=ref.position, flat=flat, period=period), flat


# --- item 2: numpy numbers as parameters -------------------------------------------------------


@pytest.mark.parametrize("value", [np.float32(0.5), np.float16(0.5), np.float64(0.5), np.int64(1), 0.5, 1])
def test_car_steering_limit_accepts_numpy_numbers(value):
    car = car_like(max_steer=value)
    assert type(car.max_steer) is float and car.max_steer == float(value)
    assert car.state_upper[3] == float(value) and car.state_lower[3] == -float(value)
    assert np.isinf(car.state_upper[[0, 1, 2, 4, 5]]).all()


@pytest.mark.parametrize("value", [True, np.bool_(True), "0.5", None, np.float32(np.nan), np.float32(2.0), 0.0,
                                   -0.1, math.pi / 2, np.array([0.5])])
def test_car_steering_limit_refuses_what_is_not_an_angle_in_range(value):
    with pytest.raises(ValueError, match=r"max_steer must be an angle in \(0, pi/2\) rad; got"):
        car_like(max_steer=value)


def test_numpy_numbers_give_the_same_models_as_floats():
    """Parameters, plant and references built from numpy scalars equal those built from floats."""
    f32 = np.float32
    assert CarParams(m=f32(0.5), b=np.int64(0)) == CarParams(m=float(f32(0.5)), b=0.0)
    assert DiffDriveParams(L=f32(0.25), d=np.int32(0)) == DiffDriveParams(L=0.25, d=0.0)
    model = diff_drive(DiffDriveParams(L=f32(0.25)))
    x, u = np.array([0.1, 0.2, 0.3, 0.05, 0.1]), np.array([1e-3, -1e-3])
    np.testing.assert_array_equal(Plant(model, f32(0.5), method="rk4", steps=np.int64(2)).step(x, u),
                                  Plant(model, float(f32(0.5)), method="rk4", steps=2).step(x, u))
    t = np.linspace(0.0, 10.0, 11)
    np.testing.assert_array_equal(straight_line(np.array([1, 2], dtype=np.int32), f32(0.25), f32(0.5)).sample(t),
                                  straight_line((1.0, 2.0), 0.25, 0.5).sample(t))
    np.testing.assert_array_equal(circle(radius=f32(0.5), period=np.int64(30)).sample(t), circle().sample(t))
    np.testing.assert_array_equal(figure_eight().time_scaled(f32(2.0)).sample(t),
                                  figure_eight().time_scaled(2.0).sample(t))


@pytest.mark.parametrize("build, pattern", [
    (lambda: straight_line(heading="0.3"), "heading must be a finite number"),
    (lambda: straight_line(heading=True), "heading must be a finite number"),
    (lambda: straight_line(heading=np.nan), "heading must be a finite number"),
    (lambda: straight_line(speed=True), "speed must be a positive finite number"),
    (lambda: straight_line(start=(True, False)), "start must be two finite numbers"),
    (lambda: straight_line(start=("1", "2")), "start must be two finite numbers"),
    (lambda: circle(radius=np.bool_(True)), "radius must be a positive finite number"),
    (lambda: figure_eight(period=True), "period must be a positive finite number"),
    (lambda: figure_eight(center=[1.0, np.inf]), "center must be two finite numbers"),
    (lambda: figure_eight().time_scaled(True), "factor must be a positive finite number"),
    (lambda: reference_from_expression(ring, period=True), "period must be a positive finite number"),
])
def test_reference_numbers_refuse_booleans_and_strings_naming_the_argument(build, pattern):
    """A boolean is not a speed (True would have been 1 m/s); a string is not a heading (it was a TypeError)."""
    with pytest.raises(ValueError, match=pattern):
        build()


# --- item 14: the cost of sampling does not grow with t ---------------------------------------


def test_sampling_far_from_zero_costs_what_it_costs_near_zero():
    """Two instants 5 s apart cost the same evaluations at any distance from t = 0 (it was a grid over
    [0, t]: 745 GiB at t = 1e9). The 5 s between them are still unwrapped on the 0.01 s grid."""
    counts = {}
    for start in (1e12, 1e9, 1e6, 1e4, 0.0):  # the largest first: before the fix it fails at once
        ref, flat = counting(straight_line(heading=0.3))
        samples = ref.sample([start, start + 5.0])
        np.testing.assert_allclose(samples[:, 0], 0.1 * math.cos(0.3) * np.array([start, start + 5.0]), rtol=1e-15)
        np.testing.assert_allclose(samples[:, 2], 0.3, rtol=0, atol=1e-15)
        counts[start] = flat.points
    near = counts[0.0]
    assert 500 <= near <= 510, counts  # 501 grid points and the two instants (and t = 0)
    assert all(abs(c - near) <= 2 for c in counts.values()), counts
    # a periodic path of a huge period: no grid over a period of 1e9 s either
    ref, flat = counting(figure_eight(period=1e9), period=1e9)
    heading = ref.sample([2.5e8, 2.5e8 + 5.0])[:, 2]
    assert flat.points <= near + 1, flat.points  # (and t = 0, which the instants do not include)
    # a quarter period: p' = (a w cos(pi/2), 2 a w cos(pi)) points down, and turns little in 5 s
    np.testing.assert_allclose(np.angle(np.exp(1j * (heading + np.pi / 2))), 0, atol=1e-7)


def test_heading_far_from_zero_is_continuous_and_the_tangent():
    """A minute of samples at t = 1e9 on an unwrapped circle: successive headings differ by w dt
    (no 2 pi jumps, in any order of the times) and are the tangent angle w t + pi/2 modulo 2 pi."""
    plain = reference_from_expression(ring)
    times = 1e9 + np.arange(0.0, 60.0, 0.25)
    heading = plain.sample(times)[:, 2]
    np.testing.assert_allclose(np.diff(heading), W * np.diff(times), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.angle(np.exp(1j * (heading - W * times - np.pi / 2))), 0, atol=1e-6)
    order = np.random.default_rng(1).permutation(times.size)
    np.testing.assert_array_equal(plain.sample(times[order])[:, 2], heading[order])
    # the periodic circle counts every turn from t = 0; both agree modulo 2 pi
    periodic = circle().sample(times)[:, 2]
    np.testing.assert_allclose(np.angle(np.exp(1j * (periodic - heading))), 0, atol=1e-6)
    assert periodic[0] == pytest.approx(W * 1e9 + np.pi / 2, rel=1e-12)


def test_turns_are_counted_across_gaps_up_to_the_span_and_not_beyond():
    """Within HEADING_SPAN (1000 s) of each other the turns between requested instants are counted
    (900 s is 30 turns; ten gaps of 900 s, 300 turns); across a longer gap the heading is the branch
    nearest to the one before the gap (documented: the turns inside the gap are not counted)."""
    plain = reference_from_expression(ring)
    assert plain.sample([0.0, 900.0])[1, 2] == pytest.approx(np.pi / 2 + 30 * 2 * np.pi, abs=1e-9)
    times = np.arange(11) * 900.0
    np.testing.assert_allclose(plain.sample(times)[:, 2], np.pi / 2 + 2 * np.pi * times / 30, atol=1e-9)
    far = plain.sample([0.0, 5.0, 1e9, 1e9 + 5.0])[:, 2]
    assert far[1] - far[0] == pytest.approx(5 * W, abs=1e-12)  # counted from t = 0 as before
    assert abs(far[2] - far[1]) <= np.pi  # across the 1e9 s gap: the nearest branch
    assert far[3] - far[2] == pytest.approx(5 * W, abs=1e-6)  # continuous again after it
    np.testing.assert_allclose(np.angle(np.exp(1j * (far[2:] - W * np.array([1e9, 1e9 + 5]) - np.pi / 2))), 0,
                               atol=1e-6)
    # on both sides of t = 0: negative times are unwrapped towards the past the same way
    back = plain.sample([-900.0, 0.0])[:, 2]
    assert back[0] == pytest.approx(np.pi / 2 - 30 * 2 * np.pi, abs=1e-9) and back[1] == pytest.approx(np.pi / 2)
