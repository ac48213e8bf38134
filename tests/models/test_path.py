"""Geometric paths: arc-length parametrisation, rounded corners against independent quadrature, periodicity,
high-order AD through the spline, the CSV loader and every bad input."""

import io
import math
from importlib import resources

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import quad

from models import BUILTIN_PATHS, Path, builtin_path, path_from_curve, path_from_waypoints

# The corner transition as specified: curvature k = (dtheta / l) 630 u^4 (1 - u)^4, u = sigma / l,
# l = (630 / 256) |dtheta| R, typed in here (the test's oracle, not the module's polynomials).


def bump(u, order=0):
    """630 u^4 (1 - u)^4 and its first two derivatives in u, by hand."""
    if order == 0:
        return 630 * u**4 * (1 - u) ** 4
    if order == 1:
        return 630 * (4 * u**3 * (1 - u) ** 4 - 4 * u**4 * (1 - u) ** 3)
    return 630 * (12 * u**2 * (1 - u) ** 4 - 32 * u**3 * (1 - u) ** 3 + 12 * u**4 * (1 - u) ** 2)


def heading_fraction(u):
    """Integral of bump from 0 to u, by hand: 630 (u^5/5 - 2 u^6/3 + 6 u^7/7 - u^8/2 + u^9/9)."""
    return 630 * (u**5 / 5 - 2 * u**6 / 3 + 6 * u**7 / 7 - u**8 / 2 + u**9 / 9)


def corner_geometry(dtheta, radius):
    """(transition length, tangent length) of a corner by adaptive quadrature of the heading."""
    length = 630 / 256 * abs(dtheta) * radius
    y = quad(lambda u: math.sin(dtheta * heading_fraction(u)), 0, 1, epsabs=1e-14)[0] * length
    return length, y / math.sin(dtheta)


WAREHOUSE = np.loadtxt(io.StringIO(resources.files("models").joinpath("paths/warehouse_route.csv").read_text()),
                       delimiter=",", skiprows=1)


def test_warehouse_route_is_straight_aisles_joined_by_bounded_curvature_corners():
    closed, radius = BUILTIN_PATHS["warehouse_route"]
    path = builtin_path("warehouse_route")
    assert not closed and path.smoothing == radius and len(WAREHOUSE) == 10
    edges = np.diff(WAREHOUSE, axis=0)
    turns = np.angle(np.exp(1j * np.diff(np.arctan2(edges[:, 1], edges[:, 0]))))
    np.testing.assert_allclose(np.abs(turns), np.pi / 2, atol=1e-12)  # every corner a right angle
    transition, tangent = corner_geometry(np.pi / 2, radius)
    # Each corner cuts 2 tangent lengths of polyline and puts one transition in their place.
    expected = np.hypot(*edges.T).sum() - len(turns) * (2 * tangent - transition)
    assert path.length == pytest.approx(expected, rel=1e-12)
    s = np.linspace(0, path.length, 40001)
    geo = path.sample(s)
    assert np.abs(geo[:, 3]).max() == pytest.approx(1 / radius, rel=1e-6)  # the corner's peak, and no more
    np.testing.assert_allclose(geo[[0, -1], :2], WAREHOUSE[[0, -1]], atol=1e-12)
    # Away from the corners the path is on the aisles (the polyline's segments) and straight.
    cut = tangent + 0.01
    for i, (a, b) in enumerate(zip(WAREHOUSE[:-1], WAREHOUSE[1:])):
        direction = (b - a) / np.hypot(*(b - a))
        along = (geo[:, :2] - a) @ direction
        across = (geo[:, :2] - a) @ np.array([-direction[1], direction[0]])
        lo = 0 if i == 0 else cut
        hi = np.hypot(*(b - a)) - (0 if i == len(WAREHOUSE) - 2 else cut)
        inside = (along > lo) & (along < hi) & (np.abs(across) < 1e-3)
        assert inside.sum() > 50
        assert np.abs(across[inside]).max() < 1e-10
        assert np.abs(geo[inside, 3]).max() < 1e-6
    # Arc-length parametrisation: measured | |dp/ds| - 1 | = 1.6e-9 on this route.
    assert path.arc_length_error < 1e-8
    speed = np.hypot(*np.asarray(path.derivatives(1).map(s.size)(s.reshape(1, -1)))[:, 1::2])
    assert np.abs(speed - 1).max() < 1e-8


def test_corner_curvature_and_its_derivatives_by_ad_match_the_profile():
    """One right-angle corner: k, k', k'' from AD of the spline against the hand-written bump."""
    radius = 0.1
    path = path_from_waypoints([(0, 0), (1, 0), (1, 1)], smoothing=radius)
    length, tangent = corner_geometry(np.pi / 2, radius)
    start = 1 - tangent
    u = np.linspace(0, 1, 801)
    geo = path.sample(start + u * length)
    scale = np.pi / 2 / length
    np.testing.assert_allclose(geo[:, 3], scale * bump(u), atol=1e-6 * scale * 2.46)
    dk, ddk = scale / length * bump(u, 1), scale / length**2 * bump(u, 2)
    np.testing.assert_allclose(geo[:, 4], dk, atol=2e-5 * np.abs(dk).max())
    np.testing.assert_allclose(geo[:, 5], ddk, atol=3e-4 * np.abs(ddk).max())
    # The heading turns by exactly the corner's angle, the transition ends on the second segment.
    np.testing.assert_allclose(geo[-1, :3], [1, tangent, np.pi / 2], atol=1e-9)
    # AD to the 5th order through the spline: each column is the finite difference of the one before.
    D = path.derivatives(5)
    h = 1e-5
    for s0 in (start + 0.3 * length, 0.4, 1.6):
        centre, ahead, behind = (np.asarray(D(s0 + d)) for d in (0.0, h, -h))
        for j in range(1, 6):
            np.testing.assert_allclose(centre[:, j], (ahead[:, j - 1] - behind[:, j - 1]) / (2 * h),
                                       rtol=1e-5, atol=1e-6 * (1 + np.abs(centre[:, j]).max()))


def test_closed_path_is_periodic_in_every_derivative():
    path = builtin_path("race_loop")
    assert path.closed and len(path.waypoints) == 9  # the repeated first waypoint is not kept
    D = path.derivatives(5)
    at0, atL = np.asarray(D(0.0)), np.asarray(D(path.length))
    for j in range(6):
        assert np.abs(at0[:, j] - atL[:, j]).max() <= 1e-9 * (1 + np.abs(at0[:, j]).max())
    s = np.linspace(0.1, 3.0, 7)
    np.testing.assert_allclose(path.sample(s + 2 * path.length), path.sample(s), atol=1e-9)
    geo = path.sample(np.linspace(0, path.length, 20001))
    heading = np.unwrap(geo[:, 2])
    assert heading[-1] - heading[0] == pytest.approx(2 * np.pi, abs=1e-6)  # one counter-clockwise turn
    assert np.abs(geo[:, 3]).max() <= 1 / path.smoothing * (1 + 1e-6)
    assert path.arc_length_error < 1e-8  # measured 6.6e-10


def test_a_circle_from_a_curve_is_reparametrised_by_arc_length():
    radius = 0.5
    path = path_from_curve(lambda u: ca.vertcat(1 + radius * ca.cos(u ** 2), radius * ca.sin(u ** 2)),
                           0.5, math.sqrt(0.25 + 2 * math.pi), closed=True)  # not arc length in u
    assert path.length == pytest.approx(2 * math.pi * radius, rel=1e-12)
    geo = path.sample(np.linspace(0, 2 * path.length, 3001))
    np.testing.assert_allclose(np.hypot(geo[:, 0] - 1, geo[:, 1]), radius, atol=1e-12)
    np.testing.assert_allclose(geo[:, 3], 1 / radius, rtol=1e-7)
    np.testing.assert_allclose(geo[:, 4:], 0, atol=1e-4)
    assert path.arc_length_error < 1e-10
    # Equal steps in s are equal arcs of the circle.
    angles = np.unwrap(np.arctan2(geo[:, 1], geo[:, 0] - 1))
    np.testing.assert_allclose(np.diff(angles), np.diff(angles).mean(), rtol=1e-8)


def test_csv_files_and_builtin_paths(tmp_path):
    text = "x, y\n0, 0\n# aisle\n2, 0\n2, 1.5\n"
    file = tmp_path / "aisle.csv"
    file.write_text(text)
    from_file = Path.from_csv(file, smoothing=0.2)
    direct = path_from_waypoints([(0, 0), (2, 0), (2, 1.5)], smoothing=0.2)
    assert from_file.name == "aisle" and from_file.length == pytest.approx(direct.length, rel=1e-14)
    np.testing.assert_allclose(Path.from_csv(io.StringIO(text), smoothing=0.2).sample([0.7, 2.9]),
                               direct.sample([0.7, 2.9]), atol=1e-14)
    loop = builtin_path("race_loop", smoothing=0.1)
    assert loop.closed and loop.smoothing == 0.1 and loop.length > builtin_path("race_loop").length
    with pytest.raises(ValueError, match="header 'x,y'"):
        Path.from_csv(io.StringIO("a,b\n0,0\n1,0\n"))
    with pytest.raises(ValueError, match="line 3: expected two numbers"):
        Path.from_csv(io.StringIO("x,y\n0,0\n1,zero\n"))
    with pytest.raises(ValueError, match="line 2: expected two numbers"):
        Path.from_csv(io.StringIO("x,y\n0,0,1\n"))
    with pytest.raises(ValueError, match="empty"):
        Path.from_csv(io.StringIO("\n# nothing\n"))
    with pytest.raises(ValueError, match="expected one of"):
        builtin_path("parking_lot")


SQUARE = [(0, 0), (1, 0), (1, 1), (0, 1), (0, 0)]


@pytest.mark.parametrize(("points", "kwargs", "message"), [
    ([(0, 0)], {}, r"1 waypoint\(s\): an open path needs at least 2"),
    ([(0, 0), (1, 0), (0, 0)], {"closed": True}, r"3 waypoint\(s\): a closed path needs at least 3 distinct"),
    ([(0, 0), (1, 0), (1, 0), (2, 1)], {}, r"points\[2\] = \(1, 0\) repeats points\[1\]"),
    ([(0, 0), (1, np.nan), (2, 1)], {}, r"points\[1\] = \(1, nan\) is not finite"),
    ([(0, 0), (1, 0), (np.inf, 1)], {}, r"points\[2\] = \(inf, 1\) is not finite"),
    ([(0, 0), (1, 0), (1, 1), (0, 1), (0, 0.01)], {"closed": True},
     r"closed=True needs the last waypoint to repeat the first .* points\[4\] = \(0, 0.01\) is 0.01 m"),
    ([(0, 0), (1, 0), (0.5, 0)], {}, r"points\[1\] = \(1, 0\): the path reverses direction"),
    ([(0, 0), (1, 0), (1, 0.3), (2, 0.3)], {"smoothing": 0.1},
     r"corners at points\[1\] = \(1, 0\) and points\[2\] = \(1, 0.3\) need 0.4408 m of the 0.3 m"),
    ([(0, 0), (0.1, 0), (0.1, 1)], {"smoothing": 0.1},
     r"corner at points\[1\] = \(0.1, 0\) needs 0.2204 m of the 0.1 m to points\[0\] = \(0, 0\)"),
    (SQUARE, {"closed": True, "smoothing": 0.3}, r"corners at points\[0\] = \(0, 0\) and points\[1\] = \(1, 0\)"),
    (SQUARE, {"closed": True, "smoothing": 0.0}, "smoothing must be a positive finite number"),
    (SQUARE, {"closed": "yes"}, "closed must be True or False"),
    ([[0, 0, 0], [1, 1, 1]], {}, r"\(n, 2\) array"),
])
def test_bad_waypoints_are_refused_naming_the_point(points, kwargs, message):
    with pytest.raises(ValueError, match=message):
        path_from_waypoints(points, **kwargs)


def test_bad_curves_are_refused():
    with pytest.raises(ValueError, match=r"speed \|c'\(u\)\| vanishes .* near u = 0"):
        path_from_curve(lambda u: ca.vertcat(u**3, u**3), -1, 1)
    with pytest.raises(ValueError, match="c\\(stop\\) = .* is 0.5 m from c\\(start\\)"):
        path_from_curve(lambda u: ca.vertcat(u, 0), 0, 0.5, closed=True)
    with pytest.raises(ValueError, match="tangent turns by"):
        path_from_curve(lambda u: ca.vertcat(ca.sin(u / 2), ca.sin(u)), 0, 2 * math.pi, closed=True)
    with pytest.raises(ValueError, match="start must be below stop"):
        path_from_curve(lambda u: ca.vertcat(u, 0), 1, 0)
    with pytest.raises(ValueError, match="2 components"):
        path_from_curve(lambda u: ca.vertcat(u, u, u), 0, 1)
