"""References and feedforward against closed-form derivatives and the nominal model."""

import casadi as ca
import numpy as np
import pytest

from models import (
    DiffDriveParams,
    Plant,
    circle,
    diff_drive,
    feedforward_function,
    figure_eight,
    lemniscate_bernoulli,
    reference_from_expression,
    sample_reference,
    simulate_continuous,
    straight_line,
    zoh_feedforward,
)

MASS = diff_drive(DiffDriveParams(), "mass")
GEOM = diff_drive(DiffDriveParams(), "geometric")
T = np.arange(910) * 0.033


def test_figure_eight_flat_outputs_match_listing_2_3():
    """Listing 2.3 lines 5-14 with hand-written derivatives (independent of AD)."""
    fr = 2 * np.pi / 30
    dx, dy = fr * 0.7 * np.cos(fr * T), 2 * fr * 0.7 * np.cos(2 * fr * T)
    ddx, ddy = -fr**2 * 0.7 * np.sin(fr * T), -4 * fr**2 * 0.7 * np.sin(2 * fr * T)
    dddx, dddy = -fr**3 * 0.7 * np.cos(fr * T), -8 * fr**3 * 0.7 * np.cos(2 * fr * T)
    v = np.sqrt(dx**2 + dy**2)
    w = (dx * ddy - dy * ddx) / (dx**2 + dy**2)
    dv = (dx * ddx + dy * ddy) / v
    dw = (dx * dddy - dy * dddx) / v**2 - 2 * w * dv / v
    flat = figure_eight().sample(T)
    np.testing.assert_allclose(flat[:, 0], 1.1 + 0.7 * np.sin(fr * T), atol=1e-14)
    np.testing.assert_allclose(flat[:, 1], 0.9 + 0.7 * np.sin(2 * fr * T), atol=1e-14)
    np.testing.assert_allclose(np.angle(np.exp(1j * (flat[:, 2] - np.arctan2(dy, dx)))), 0, atol=1e-12)
    np.testing.assert_allclose(flat[:, 3:], np.c_[v, w, dv, dw], rtol=1e-10, atol=1e-12)


def test_heading_is_continuous_for_any_order_of_times():
    ref = figure_eight()
    flat = ref.sample(T)
    assert np.abs(np.diff(flat[:, 2])).max() < 0.1  # unwrapped (the wrapped one jumps by 2 pi)
    assert flat[:, 2].min() < -np.pi  # it does cross -pi on the figure-eight
    shuffled = np.random.default_rng(0).permutation(T.size)
    np.testing.assert_allclose(ref.sample(T[shuffled])[:, 2], flat[shuffled, 2], atol=1e-12)
    assert ref.sample(20.0)[0, 2] == pytest.approx(flat[np.argmin(abs(T - 20.0)), 2], abs=0.1)


def test_other_references_have_the_expected_geometry():
    t = np.linspace(0, 30, 301)
    c = circle(center=(0, 0), radius=0.5, period=30).sample(t)
    np.testing.assert_allclose(np.hypot(c[:, 0], c[:, 1]), 0.5, atol=1e-14)
    np.testing.assert_allclose(c[:, 3], 0.5 * 2 * np.pi / 30, rtol=1e-12)
    np.testing.assert_allclose(c[:, 4], 2 * np.pi / 30, rtol=1e-12)  # omega = v / R
    line = straight_line(start=(1, 2), heading=0.3, speed=0.2).sample(t)
    np.testing.assert_allclose(line[:, 2], 0.3, atol=1e-14)
    np.testing.assert_allclose(line[:, 3:], np.c_[0.2 + 0 * t, 0 * t, 0 * t, 0 * t], atol=1e-14)
    b = lemniscate_bernoulli(center=(0, 0), half_width=1.0).sample(t)
    r2 = b[:, 0] ** 2 + b[:, 1] ** 2
    np.testing.assert_allclose(r2**2, r2 - 2 * b[:, 1] ** 2, atol=1e-12)  # (x^2+y^2)^2 = a^2 (x^2 - y^2)
    assert b[:, 3].min() > 0


def test_custom_expression_and_time_scaling():
    ref = reference_from_expression(lambda t: ca.vertcat(t, 0.1 * t**2), name="parabola")
    flat = ref.sample([0.0, 1.0])
    np.testing.assert_allclose(flat[1, 3], np.sqrt(1 + 0.04), rtol=1e-14)  # |p'| = |(1, 0.2 t)|
    fast = figure_eight().time_scaled(2.0)
    np.testing.assert_allclose(fast.sample([3.0])[0, :2], figure_eight().sample([6.0])[0, :2], atol=1e-14)
    np.testing.assert_allclose(fast.sample([3.0])[0, 3], 2 * figure_eight().sample([6.0])[0, 3], rtol=1e-12)
    assert fast.period == 15.0
    with pytest.raises(ValueError, match="2 components"):
        reference_from_expression(lambda t: ca.vertcat(t, t, t))


def test_exact_feedforward_reproduces_reference_on_accurate_plant():
    """Continuous torques: < 1e-8 m over 30 s; held midpoint torques at Ts: < 1e-4 m."""
    for model in (MASS, GEOM):
        s = sample_reference(model, figure_eight(), T, mode="exact")
        tau = ca.SX.sym("t")
        u_of_t = ca.Function("u", [tau], [feedforward_function(model, figure_eight(), "exact")(tau)[2]])
        xs = simulate_continuous(model, s.state[0], u_of_t, T)
        assert np.hypot(*(xs[:, :2] - s.state[:, :2]).T).max() < 1e-8
        held = sample_reference(model, figure_eight(), T, mode="exact", zoh_dt=0.033).torque
        xz = Plant(model, 0.033).simulate(s.state[0], held[:-1])
        err = np.hypot(*(xz[:, :2] - s.state[:, :2]).T).max()
        assert err < 1e-4
        plain = Plant(model, 0.033).simulate(s.state[0], s.torque[:-1])
        assert np.hypot(*(plain[:, :2] - s.state[:, :2]).T).max() > 10 * err  # the ZOH rule matters


def test_exact_reference_offsets_mass_centre_and_book_does_not():
    exact = sample_reference(MASS, figure_eight(), T, mode="exact")
    book = sample_reference(MASS, figure_eight(), T, mode="book")
    d = DiffDriveParams().d
    offset = exact.state[:, :2] - exact.axle[:, :2]
    np.testing.assert_allclose(offset, d * np.c_[np.cos(exact.axle[:, 2]), np.sin(exact.axle[:, 2])], atol=1e-15)
    np.testing.assert_allclose(book.state, book.axle, atol=1e-15)
    geo = sample_reference(GEOM, figure_eight(), T, mode="exact")
    np.testing.assert_allclose(geo.state, geo.axle, atol=1e-15)
    # torques: inverse model only sees velocities, so modes agree; peak of Example 2.11
    np.testing.assert_allclose(exact.torque, book.torque, atol=1e-16)
    assert np.abs(exact.torque).max() == pytest.approx(1.2596e-3, rel=1e-4)


def test_zoh_average_rule_is_the_interval_mean():
    ff = feedforward_function(MASS, figure_eight())
    avg = float(zoh_feedforward(MASS, figure_eight(), 0.5, rule="average")(3.0)[0])
    fine = np.linspace(3.0, 3.5, 20001)
    mean = np.trapezoid([float(ff(t)[2][0]) for t in fine], fine) / 0.5
    assert avg == pytest.approx(mean, rel=1e-7)


def test_bad_reference_arguments():
    with pytest.raises(ValueError, match=r"mode='fancy'.*'book', 'exact'"):
        sample_reference(MASS, figure_eight(), T, mode="fancy")
    with pytest.raises(ValueError, match="times must be finite"):
        sample_reference(MASS, figure_eight(), [0.0, np.nan])
    with pytest.raises(ValueError, match="times must be a scalar or a non-empty 1-D"):
        figure_eight().sample(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"rule='end'"):
        zoh_feedforward(MASS, figure_eight(), 0.033, rule="end")
    with pytest.raises(ValueError, match="amplitude"):
        figure_eight(amplitude=-1)
    with pytest.raises(ValueError, match="center"):
        circle(center=(0, 0, 0))


def test_reference_whose_speed_vanishes_is_rejected():
    stop_and_go = reference_from_expression(lambda t: ca.vertcat(0.05 * t**2, 0), name="stop_and_go")
    with pytest.raises(ValueError, match="stop_and_go.*t=0.0.*speed must not vanish"):
        sample_reference(MASS, stop_and_go, [0.0, 1.0])
    with pytest.raises(ValueError, match="non-empty"):
        sample_reference(MASS, figure_eight(), [])


def test_periodic_unwrap_equals_the_long_unwrap():
    """A periodic path unwraps over one period plus its winding; the same path without a period
    unwraps along the whole time axis: the headings agree, including many periods later."""
    import math

    w = 2 * math.pi / 30
    def eight(t):
        return ca.vertcat(1.1 + 0.7 * ca.sin(w * t), 0.9 + 0.7 * ca.sin(2 * w * t))

    def ring(t):
        return ca.vertcat(1.1 + 0.5 * ca.cos(w * t), 0.9 + 0.5 * ca.sin(w * t))

    for periodic, shape in ((figure_eight(), eight), (circle(), ring)):
        plain = reference_from_expression(shape)
        times = np.array([-12.0, 0.0, 7.3, 29.99, 30.0, 31.0, 95.2, 600.5])
        np.testing.assert_allclose(periodic.sample(times)[:, 2], plain.sample(times)[:, 2], atol=1e-12)
    assert circle().sample([600.0])[0, 2] == pytest.approx(np.pi / 2 + 20 * 2 * np.pi)  # 20 turns

    with pytest.raises(ValueError, match="is not a period of the path"):
        reference_from_expression(ring, period=20.0)
