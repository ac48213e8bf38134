"""Projection on a path against closed forms: distances to a straight segment, to an end, to a circle."""

import casadi as ca
import numpy as np
import pytest

from models import path_from_curve, path_from_waypoints
from models.path_projection import project_on_path


@pytest.fixture(scope="module")
def corner():
    # (0, 0) -> (1, 0) -> (1, 1): straight on y = 0 for x below 1 - tangent length
    return path_from_waypoints([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)], smoothing=0.1)


def test_points_beside_a_straight_segment_project_at_their_x_and_their_offset(corner):
    x = np.linspace(0.05, 0.6, 12)
    y = np.linspace(-0.04, 0.04, 12)
    out = project_on_path(corner, np.column_stack([x, y]))
    np.testing.assert_allclose(out.s, x, atol=1e-7)  # s = x along the first aisle
    np.testing.assert_allclose(out.distance, np.abs(y), atol=1e-7)
    np.testing.assert_allclose(out.signed, y, atol=1e-7)  # left of the tangent (+x) is +y


def test_points_beside_the_second_segment_and_beyond_the_ends(corner):
    L = corner.length
    out = project_on_path(corner, [(1.03, 0.7), (0.98, 0.9), (1.0, 1.5), (-0.3, -0.4)])
    np.testing.assert_allclose(out.s[:2], [L - 0.3, L - 0.1], atol=1e-7)
    np.testing.assert_allclose(out.distance, [0.03, 0.02, 0.5, 0.5], atol=1e-7)
    np.testing.assert_allclose(out.s[2:], [L, 0.0], atol=1e-12)  # clamped to the ends


def test_distance_to_a_closed_circle_is_the_radial_offset():
    R = 0.5
    circle = path_from_curve(lambda u: ca.vertcat(R * ca.cos(u), R * ca.sin(u)), 0.0, 2 * np.pi, closed=True)
    angle = np.linspace(-3.0, 3.0, 25)
    radius = R + np.linspace(-0.05, 0.05, 25)
    out = project_on_path(circle, np.column_stack([radius * np.cos(angle), radius * np.sin(angle)]))
    np.testing.assert_allclose(out.distance, np.abs(radius - R), atol=1e-6)
    np.testing.assert_allclose(out.s, np.mod(angle, 2 * np.pi) * R, atol=1e-5)
    np.testing.assert_allclose(out.signed, R - radius, atol=1e-6)  # inside a counter-clockwise loop is left


@pytest.mark.parametrize("points", [np.zeros((3, 3)), [[0.0, np.nan]], np.zeros((0, 2))])
def test_bad_points_are_refused(corner, points):
    with pytest.raises(ValueError, match=r"points must be an \(n, 2\) array of finite x, y"):
        project_on_path(corner, points)


def test_a_path_is_needed():
    with pytest.raises(TypeError, match="path must be a models.Path"):
        project_on_path("warehouse_route", [(0.0, 0.0)])
