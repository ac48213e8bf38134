"""The differential drive against the seed's closed forms and physical invariants."""

import dataclasses

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from models import DiffDriveParams, Plant, diff_drive, simulate_continuous
from tests.closed_forms import forward_2_68, forward_2_70, inverse_2_69, inverse_example_2_11

P = DiffDriveParams()
MASS = diff_drive(P, "mass")
GEOM = diff_drive(P, "geometric")

state = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-10, 10), st.floats(-2, 2), st.floats(-20, 20))
torque = st.tuples(st.floats(-5e-3, 5e-3), st.floats(-5e-3, 5e-3))


def f(model, x, u):
    return np.asarray(model.forward(x, u)).ravel()


@settings(deadline=None, max_examples=100)
@given(state, torque)
def test_mass_centre_form_is_eq_2_70(x, u):
    np.testing.assert_allclose(f(MASS, x, u), forward_2_70(x, u, P.m, P.J, P.L, P.r, P.d), rtol=1e-10, atol=1e-10)


@settings(deadline=None, max_examples=100)
@given(state, torque)
def test_d_zero_is_eq_2_68_in_both_coordinates(x, u):
    p0 = dataclasses.replace(P, d=0.0)
    expected = forward_2_68(x, u, p0.m, p0.J, p0.L, p0.r)
    for coords in ("mass", "geometric"):
        np.testing.assert_allclose(f(diff_drive(p0, coords), x, u), expected, rtol=1e-10, atol=1e-10)


@settings(deadline=None, max_examples=50)
@given(state, st.floats(-1, 1), st.floats(-10, 10))
def test_inverse_is_eq_2_69_and_example_2_11(x, dv, dw):
    np.testing.assert_allclose(np.asarray(MASS.inverse(x, [dv, dw])).ravel(),
                               inverse_example_2_11(x[3], x[4], dv, dw, P.m, P.J, P.L, P.r, P.d),
                               rtol=1e-10, atol=1e-12)
    p0 = dataclasses.replace(P, d=0.0)
    np.testing.assert_allclose(np.asarray(diff_drive(p0).inverse(x, [dv, dw])).ravel(),
                               inverse_2_69(dv, dw, p0.m, p0.J, p0.L, p0.r), rtol=1e-10, atol=1e-12)


@settings(deadline=None, max_examples=50)
@given(state, torque)
def test_structure_A_S_zero_Mtilde_spd_inverse_of_forward(x, u):
    for model in (MASS, GEOM):
        q = np.array(x[:3])
        assert np.abs(np.asarray(model.constraints(q)) @ np.asarray(model.kinematics(q))).max() < 1e-14
        Mt = np.asarray(model.reduced_mass(q))
        np.testing.assert_allclose(Mt, Mt.T, atol=1e-15)
        assert np.linalg.eigvalsh(Mt).min() > 0
        vdot = f(model, x, u)[3:]
        np.testing.assert_allclose(f(model, x, np.asarray(model.inverse(x, vdot)).ravel())[3:], vdot,
                                   rtol=1e-10, atol=1e-12)


@settings(deadline=None, max_examples=50)
@given(state, torque, st.floats(-3, 3))
def test_geometric_form_is_heading_invariant_and_matches_mass_form(x, u, rot):
    """Derived eq. 2.71: v' and omega' are those of eq. 2.70 and do not depend on phi.

    The printed 2.71 has cos(2 phi) / sin(2 phi) terms in v' and omega', which
    break this invariance (see models/diffdrive.py); the derived form passes.
    """
    a = f(GEOM, x, u)[3:]
    b = f(GEOM, (x[0], x[1], x[2] + rot, x[3], x[4]), u)[3:]
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a, f(MASS, x, u)[3:], rtol=1e-10, atol=1e-12)


def test_printed_2_71_reading_is_heading_dependent():
    """One reading of the garbled 2.71: omega' = -d w m (x' cos + y' sin - v cos 2phi - d w sin 2phi)/(m d^2 + J).

    At phi = 0 and phi = pi/4 it gives different yaw accelerations for the same
    body-frame motion, which no model of a robot on a flat floor can do.
    """
    def printed_omega_dot(phi, v, w):
        dx, dy = v * np.cos(phi), v * np.sin(phi)
        return -P.d * w * P.m * (dx * np.cos(phi) + dy * np.sin(phi) - v * np.cos(2 * phi)
                                 - P.d * w * np.sin(2 * phi)) / (P.m * P.d**2 + P.J)
    assert abs(printed_omega_dot(0.0, 0.2, 1.0) - printed_omega_dot(np.pi / 4, 0.2, 1.0)) > 1e-3
    derived = [f(GEOM, [0, 0, phi, 0.2, 1.0], [0, 0])[4] for phi in (0.0, np.pi / 4)]
    assert derived[0] == pytest.approx(derived[1], rel=1e-12)


def test_same_torques_same_motion_in_both_coordinates():
    """30 s on CVODES: mass centre - axle midpoint = d (cos phi, sin phi) to 1e-8."""
    dt, steps = 0.033, 909
    t = np.arange(steps) * dt
    u = 1e-3 * np.c_[np.sin(0.7 * t) + 0.3, 0.8 * np.cos(0.5 * t) + 0.2]
    x_axle0 = np.array([0.3, -0.2, 0.4, 0.05, 0.1])
    xm = Plant(MASS, dt).simulate(np.asarray(MASS.state_from_axle(x_axle0)).ravel(), u)
    xg = Plant(GEOM, dt).simulate(np.asarray(GEOM.state_from_axle(x_axle0)).ravel(), u)
    np.testing.assert_allclose(xm[:, 2:], xg[:, 2:], atol=1e-8)
    offset = xm[:, :2] - xg[:, :2]
    expected = P.d * np.c_[np.cos(xg[:, 2]), np.sin(xg[:, 2])]
    assert np.abs(offset - expected).max() < 1e-8
    assert np.abs(xg[:, :2] - xg[0, :2]).max() > 0.1  # it really moved


@pytest.mark.parametrize("model,offset", [(MASS, P.d), (GEOM, 0.0)])
def test_simulated_paths_satisfy_the_nonholonomic_constraint(model, offset):
    """A(q) q' = 0 along a CVODES path, with q' by finite differences of the simulated positions.

    A is the seed's (eq. 2.60, Example 2.9), typed here: -x' sin + y' cos - d phi' = 0 for the mass
    centre, d = 0 for the axle midpoint. The other point's constraint is violated (the check bites).
    """
    t = ca.SX.sym("t")
    u = ca.Function("u", [t], [1e-3 * ca.vertcat(ca.sin(0.7 * t) + 0.3, 0.8 * ca.cos(0.5 * t) + 0.2)])
    h = 0.01
    times = np.arange(0.0, 3.0 + 1e-9, h)
    x0 = np.asarray(model.state_from_axle([0.3, -0.2, 0.4, 0.05, 0.1])).ravel()
    q = simulate_continuous(model, x0, u, times)[:, :3]
    dq = (q[:-4] - 8 * q[1:-3] + 8 * q[3:-1] - q[4:]) / (12 * h)  # 4th-order central differences
    phi = q[2:-2, 2]

    def residual(d):
        return -np.sin(phi) * dq[:, 0] + np.cos(phi) * dq[:, 1] - d * dq[:, 2]

    assert np.abs(residual(offset)).max() < 1e-9
    assert np.abs(residual(P.d - offset)).max() > 1e-4  # the constraint of the other point does not hold


def test_axle_maps_are_inverse_and_wheel_speeds():
    x = np.array([1.0, 2.0, 0.5, 0.1, 0.4])
    for model in (MASS, GEOM):
        back = model.axle_from_state(model.state_from_axle(x))
        np.testing.assert_allclose(np.asarray(back).ravel(), x, atol=1e-15)
    np.testing.assert_allclose(np.asarray(MASS.state_from_axle(x)).ravel()[:2],
                               x[:2] + P.d * np.array([np.cos(0.5), np.sin(0.5)]))
    wr, wl = np.asarray(MASS.wheel_speeds(x)).ravel()
    assert (wr + wl) * P.r / 2 == pytest.approx(0.1)
    assert (wr - wl) * P.r / P.L == pytest.approx(0.4)


@pytest.mark.parametrize("field", ["m", "J", "L", "r"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_bad_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=rf"DiffDriveParams\.{field}\b"):
        DiffDriveParams(**{field: value})


def test_bad_offset_and_coordinates():
    with pytest.raises(ValueError, match=r"DiffDriveParams\.d"):
        DiffDriveParams(d=float("inf"))
    with pytest.raises(ValueError, match=r"coordinates='body'.*'mass', 'geometric'"):
        diff_drive(P, coordinates="body")
    with pytest.raises(ValueError, match="params"):
        diff_drive({"m": 1.0})


def test_forward_is_symbolic_and_rejects_wrong_shapes():
    x = ca.SX.sym("x", 5)
    u = ca.SX.sym("u", 2)
    assert MASS.forward(x, u).shape == (5, 1)
    with pytest.raises(RuntimeError):
        MASS.forward(np.zeros(4), np.zeros(2))
