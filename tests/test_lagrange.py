"""The general builder on a second system: a knife edge (skate) on an inclined plane.

Hand derivation. q = [x, y, theta], the blade slides along its heading only:
A = [sin theta, -cos theta, 0], S = [[cos, 0], [sin, 0], [0, 1]], v = [s, w]
(speed along the blade, turn rate). L = m/2 (x'^2 + y'^2) + J/2 theta'^2
+ m g sin(alpha) x (gravity pulls along +x), dissipation P = c/2 (x'^2 + y'^2),
inputs u = [F, tau] (push along the blade, steering torque), E = S. Then

    m s' = F + m g sin(alpha) cos(theta) - c s,      J w' = tau.
"""

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from models import reduce_lagrangian
from models.integrate import rk4_step

M_, J_, G_SIN_ALPHA, C_ = 2.0, 0.3, 9.81 * np.sin(0.2), 0.4


def knife_edge(with_s=True, with_a=False, velocity_indices=None):
    q = ca.SX.sym("q", 3)
    dq = ca.SX.sym("dq", 3)
    th = q[2]
    lag = 0.5 * M_ * (dq[0] ** 2 + dq[1] ** 2) + 0.5 * J_ * dq[2] ** 2 + M_ * G_SIN_ALPHA * q[0]
    S = ca.vertcat(ca.horzcat(ca.cos(th), 0), ca.horzcat(ca.sin(th), 0), ca.horzcat(0, 1))
    A = ca.horzcat(ca.sin(th), -ca.cos(th), 0)
    return reduce_lagrangian(
        q, dq, S, lagrangian=lag,
        kinematics=S if with_s else None,
        constraints=A if with_a else None,
        dissipation=0.5 * C_ * (dq[0] ** 2 + dq[1] ** 2),
        velocity_indices=velocity_indices,
    )


def hand_forward(x, u):
    _, _, th, s, w = x
    F, tau = u
    return np.array([s * np.cos(th), s * np.sin(th), w,
                     F / M_ + G_SIN_ALPHA * np.cos(th) - C_ * s / M_, tau / J_])


finite = st.floats(-3, 3, allow_nan=False)


@settings(deadline=None, max_examples=50)
@given(st.lists(finite, min_size=5, max_size=5), st.lists(finite, min_size=2, max_size=2))
def test_forward_matches_hand_derivation(x, u):
    model = knife_edge()
    np.testing.assert_allclose(np.asarray(model.forward(x, u)).ravel(), hand_forward(x, u), rtol=1e-12, atol=1e-12)


@settings(deadline=None, max_examples=30)
@given(st.lists(finite, min_size=5, max_size=5), st.lists(finite, min_size=2, max_size=2))
def test_inverse_undoes_forward(x, u):
    model = knife_edge()
    vdot = np.asarray(model.forward(x, u)).ravel()[3:]
    np.testing.assert_allclose(np.asarray(model.inverse(x, vdot)).ravel(), u, rtol=1e-10, atol=1e-12)


def test_reduced_matrices_and_partial_linearisation():
    model = knife_edge()
    q = np.array([0.1, -0.4, 0.7])
    np.testing.assert_allclose(np.asarray(model.reduced_mass(q)), np.diag([M_, J_]), atol=1e-14)
    np.testing.assert_allclose(np.asarray(model.constraints(q)) @ np.asarray(model.kinematics(q)), 0, atol=1e-14)
    x = np.r_[q, 0.5, -0.2]
    # V~ = -m g sin(alpha) cos(theta) + c s, 0 (eq. 2.54 by hand)
    np.testing.assert_allclose(np.asarray(model.reduced_bias(x)).ravel(),
                               [-M_ * G_SIN_ALPHA * np.cos(0.7) + C_ * 0.5, 0], atol=1e-14)
    # eq. 2.58: feeding the inverse model's torque makes v' = uz exactly.
    uz = np.array([0.3, -1.1])
    u = np.asarray(model.inverse(x, uz)).ravel()
    np.testing.assert_allclose(np.asarray(model.forward(x, u)).ravel(),
                               np.asarray(model.linearised(x, uz)).ravel(), atol=1e-13)


def test_null_space_from_constraints_gives_same_motion():
    """S computed from A alone (other pseudo-velocities) moves q exactly like the hand S."""
    by_s = knife_edge()
    by_a = knife_edge(with_s=False, with_a=True)
    assert by_a.nv == 2
    q = by_a.kinematics(np.array([0.0, 0.0, 0.3]))
    np.testing.assert_allclose(np.asarray(by_a.constraints([0, 0, 0.3])) @ np.asarray(q), 0, atol=1e-14)
    # same physical initial velocity: blade speed 0.5, turn rate 0.2
    th0, s0, w0 = 0.3, 0.5, 0.2
    x_s = np.array([0.0, 0.0, th0, s0, w0])
    x_a = np.array([0.0, 0.0, th0, s0 * np.cos(th0), w0])  # pseudo-velocities (x', theta')
    # inputs in generalised-force terms are the same E = S (hand); by_a has E = S too.
    u = np.array([0.2, 0.01])
    for _ in range(200):
        x_s = np.asarray(rk4_step(by_s.forward, x_s, u, 0.005)).ravel()
        x_a = np.asarray(rk4_step(by_a.forward, x_a, u, 0.005)).ravel()
    np.testing.assert_allclose(x_a[:3], x_s[:3], atol=1e-9)


def test_mass_matrix_form_equals_lagrangian_form():
    q = ca.SX.sym("q", 3)
    dq = ca.SX.sym("dq", 3)
    S = ca.vertcat(ca.horzcat(ca.cos(q[2]), 0), ca.horzcat(ca.sin(q[2]), 0), ca.horzcat(0, 1))
    by_m = reduce_lagrangian(q, dq, S, mass_matrix=ca.diag(ca.vertcat(M_, M_, J_)), kinematics=S,
                             gravity=ca.vertcat(-M_ * G_SIN_ALPHA, 0, 0),
                             dissipation=0.5 * C_ * (dq[0] ** 2 + dq[1] ** 2))
    x, u = [0.2, 0.1, -1.0, 0.3, 0.4], [0.5, -0.2]
    np.testing.assert_allclose(np.asarray(by_m.forward(x, u)).ravel(), hand_forward(x, u), atol=1e-13)


def test_builder_rejects_bad_arguments():
    q = ca.SX.sym("q", 3)
    dq = ca.SX.sym("dq", 3)
    S = ca.vertcat(ca.horzcat(ca.cos(q[2]), 0), ca.horzcat(ca.sin(q[2]), 0), ca.horzcat(0, 1))
    lag = ca.sumsqr(dq)
    with pytest.raises(ValueError, match="exactly one of lagrangian"):
        reduce_lagrangian(q, dq, S, kinematics=S)
    with pytest.raises(ValueError, match="kinematics"):
        reduce_lagrangian(q, dq, S, lagrangian=lag)
    with pytest.raises(ValueError, match="A S = 0"):
        reduce_lagrangian(q, dq, S, lagrangian=lag, kinematics=S, constraints=ca.horzcat(1, 0, 0))
    with pytest.raises(ValueError, match="quadratic"):
        reduce_lagrangian(q, dq, S, lagrangian=ca.sumsqr(dq) ** 2, kinematics=S)
    with pytest.raises(ValueError, match="velocity_indices"):
        reduce_lagrangian(q, dq, S, lagrangian=lag, constraints=ca.horzcat(ca.sin(q[2]), -ca.cos(q[2]), 0),
                          velocity_indices=[0])


def test_ignorable_coordinates_are_reported_and_optional():
    """The knife edge's x, y do not enter M~, V~, E~ (theta does, through gravity); folding them
    out changes no value; drop_ignorable=False keeps the raw expressions."""
    model = knife_edge()
    assert model.ignorable_coordinates == (0, 1)
    q = ca.SX.sym("q", 3)
    dq = ca.SX.sym("dq", 3)
    S = ca.vertcat(ca.horzcat(ca.cos(q[2]), 0), ca.horzcat(ca.sin(q[2]), 0), ca.horzcat(0, 1))
    lag = 0.5 * M_ * (dq[0] ** 2 + dq[1] ** 2) + 0.5 * J_ * dq[2] ** 2 + M_ * G_SIN_ALPHA * q[0]
    raw = reduce_lagrangian(q, dq, S, lagrangian=lag, kinematics=S, drop_ignorable=False,
                            dissipation=0.5 * C_ * (dq[0] ** 2 + dq[1] ** 2))
    assert raw.ignorable_coordinates == ()
    rng = np.random.default_rng(5)
    for _ in range(20):
        x, u = rng.uniform(-3, 3, 5), rng.uniform(-3, 3, 2)
        np.testing.assert_allclose(np.asarray(model.forward(x, u)), np.asarray(raw.forward(x, u)), atol=1e-13)
