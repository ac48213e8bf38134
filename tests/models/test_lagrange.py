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

from models import DiffDriveParams, diff_drive, reduce_lagrangian
from models.car import car_like, car_mechanics
from models.integrate import rk4_step
from models.lagrange import constraint_block_condition, null_space_from_constraints, sample_configurations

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
    """S computed from A alone (other pseudo-velocities, chosen explicitly: x' is singular at
    theta = pi/2, so no automatic choice is valid everywhere) moves q exactly like the hand S."""
    by_s = knife_edge()
    by_a = knife_edge(with_s=False, with_a=True, velocity_indices=(0, 2))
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
    with pytest.raises(ValueError, match=r"velocity_indices=\[0, 5\]"):
        reduce_lagrangian(q, dq, S, lagrangian=lag, constraints=ca.horzcat(ca.sin(q[2]), -ca.cos(q[2]), 0),
                          velocity_indices=[0, 5])
    with pytest.raises(ValueError, match="only used with constraints= alone"):
        reduce_lagrangian(q, dq, S, lagrangian=lag, kinematics=S, velocity_indices=[0, 2])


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


# --- the automatic choice of pseudo-velocities -------------------------------------------------


def test_sample_configurations_cover_the_special_angles():
    points = sample_configurations(4)
    assert len(points) == 16
    for i in range(4):
        for angle in (0.0, np.pi / 2, np.pi, -np.pi / 2):
            assert sum(np.isclose(p[i], angle) for p in points) >= 2
    assert all(np.all(np.abs(p) <= np.pi) for p in points)


def test_block_condition_sees_a_vanishing_one_by_one_block():
    """cond() of a 1 x 1 block is always 1; the measure used scales by ||A|| and so is huge at cos(pi/2)."""
    a = np.array([[-1.0, np.cos(np.pi / 2), 0.0]])
    assert np.linalg.cond(a[:, [1]]) == 1.0
    assert constraint_block_condition(a, [1]) > 1e15
    assert constraint_block_condition(a, [0]) == pytest.approx(1.0)
    assert constraint_block_condition(np.array([[0.0, 0.0, 0.0]]), [0]) == np.inf


def test_automatic_choice_rejects_the_knife_edge_and_names_the_remedy():
    """Every pair of the knife edge's velocities is singular somewhere (x' at theta = pi/2, y' at 0, theta' always)."""
    with pytest.raises(ValueError, match=r"ill-conditioned.*q_0.*condition number 1\.\d+e\+16.*kinematics=S"
                                         r".*velocity_indices="):
        knife_edge(with_s=False, with_a=True)


def test_car_from_constraints_alone_raises_the_clear_error():
    """The car's automatic choice used to be (x', delta') from one random point: S reached 1.6e16 at phi = pi/2.
    Every choice is singular somewhere ((x', delta') at phi = pi/2, (y', delta') at phi = 0, (phi', delta') at
    delta = 0, any pair without delta' always), so the builder now asks for S."""
    mech = car_mechanics()
    with pytest.raises(ValueError) as err:
        reduce_lagrangian(mech.q, mech.dq, mech.input_map, lagrangian=mech.lagrangian,
                          dissipation=mech.dissipation, constraints=mech.constraints)
    message = str(err.value)
    assert "automatic choice of pseudo-velocities is ill-conditioned" in message
    assert "(x, y, phi, delta)" in message
    assert "kinematics=S" in message and "velocity_indices=" in message
    worst = float(message.split("condition number ")[1].split()[0])
    assert worst > 1e15
    # The old single-point choice, taken explicitly, indeed blows up at phi = pi/2.
    S = ca.Function("S", [mech.q], [null_space_from_constraints(mech.constraints, mech.q, (0, 3))])
    assert np.abs(np.asarray(S([0.0, 0.0, np.pi / 2, 0.2]))).max() > 1e15


def test_car_with_explicit_velocity_indices_moves_like_the_car_with_s():
    """Where (x', delta') are valid pseudo-velocities (|phi| < pi/2) the constraint-only car is the same car."""
    mech = car_mechanics()
    by_a = reduce_lagrangian(mech.q, mech.dq, mech.input_map, lagrangian=mech.lagrangian,
                             dissipation=mech.dissipation, constraints=mech.constraints, velocity_indices=(0, 3))
    car = car_like()
    x_s = np.array([0.1, 0.2, 0.3, 0.25, 0.1, 0.1])
    x_a = np.r_[x_s[:4], x_s[4] * np.cos(x_s[2]), x_s[5]]  # pseudo-velocities (x', delta')
    u = np.array([1e-3, 1e-5])
    for _ in range(200):
        x_s = np.asarray(rk4_step(car.forward, x_s, u, 0.005)).ravel()
        x_a = np.asarray(rk4_step(by_a.forward, x_a, u, 0.005)).ravel()
    np.testing.assert_allclose(x_a[:4], x_s[:4], atol=1e-9)
    assert 0.5 < x_s[2] < 1.2  # it turned, and stayed clear of phi = pi/2 where x' cannot be a pseudo-velocity


def diff_drive_from_constraints(params, coordinates):
    """The diff drive of models/diffdrive.py given A only (no S)."""
    m, J, L, r, d = params.m, params.J, params.L, params.r, params.d
    q = ca.SX.sym("q", 3)
    dq = ca.SX.sym("dq", 3)
    c, s = ca.cos(q[2]), ca.sin(q[2])
    if coordinates == "mass":
        vc, A = dq[:2], ca.horzcat(-s, c, -d)
    else:
        vc, A = dq[:2] + d * dq[2] * ca.vertcat(-s, c), ca.horzcat(-s, c, 0)
    lag = 0.5 * m * ca.sumsqr(vc) + 0.5 * J * dq[2] ** 2
    E = ca.vertcat(ca.horzcat(c, c), ca.horzcat(s, s), ca.horzcat(L / 2, -L / 2)) / r
    return reduce_lagrangian(q, dq, E, lagrangian=lag, constraints=A)


def test_diff_drive_from_constraints_alone():
    """Mass-centre coordinates (d != 0): the automatic choice is the mass centre's (x', y') (phi' = (-x' sin + y' cos)
    / d, well-conditioned everywhere), and the motion is that of models.diff_drive; axle-midpoint coordinates have no
    valid choice (x' fails at phi = pi/2, y' at phi = 0) and raise."""
    params = DiffDriveParams()
    by_a = diff_drive_from_constraints(params, "mass")
    ref = diff_drive(params, "mass")
    S = np.asarray(by_a.kinematics([0.0, 0.0, 0.4]))
    np.testing.assert_allclose(S[:2], np.eye(2), atol=0)
    d = params.d
    rng = np.random.default_rng(6)
    for _ in range(20):
        x, y, phi, v, w = rng.uniform(-2, 2, 5)
        u = rng.uniform(-5e-3, 5e-3, 2)
        dv, dw = np.asarray(ref.forward([x, y, phi, v, w], u)).ravel()[3:]
        c, s = np.cos(phi), np.sin(phi)
        xdot = np.asarray(by_a.forward([x, y, phi, v * c - d * w * s, v * s + d * w * c], u)).ravel()
        expected = [v * c - d * w * s, v * s + d * w * c, w,
                    dv * c - v * s * w - d * dw * s - d * w**2 * c,  # d/dt of the mass-centre velocity
                    dv * s + v * c * w + d * dw * c - d * w**2 * s]
        np.testing.assert_allclose(xdot, expected, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="ill-conditioned"):
        diff_drive_from_constraints(params, "geometric")


# --- ignorable coordinates per expression ---------------------------------------------------------


def diff_drive_on_incline(drop_ignorable, alpha=0.1):
    """Diff drive in mass-centre coordinates on a slope rising along x: L = T - m g sin(alpha) x_c."""
    p = DiffDriveParams()
    m, J, L, r, d = p.m, p.J, p.L, p.r, p.d
    q = ca.SX.sym("q", 3)
    dq = ca.SX.sym("dq", 3)
    c, s = ca.cos(q[2]), ca.sin(q[2])
    S = ca.vertcat(ca.horzcat(c, -d * s), ca.horzcat(s, d * c), ca.horzcat(0, 1))
    A = ca.horzcat(-s, c, -d)
    lag = 0.5 * m * ca.sumsqr(dq[:2]) + 0.5 * J * dq[2] ** 2 - m * 9.81 * np.sin(alpha) * q[0]
    E = ca.vertcat(ca.horzcat(c, c), ca.horzcat(s, s), ca.horzcat(L / 2, -L / 2)) / r
    return reduce_lagrangian(q, dq, E, lagrangian=lag, kinematics=S, constraints=A, drop_ignorable=drop_ignorable)


def test_incline_folds_the_heading_out_of_the_terms_that_ignore_it():
    """Gravity makes V~ depend on phi, M~ and E~ do not: phi is folded out of M~, E~ and V~'s velocity part.

    Same forward dynamics to 1e-12 and far fewer instructions (113 -> 49 when written; before, when a
    coordinate had to be ignorable in all of M~, V~, E~, both counts were 113)."""
    folded, raw = diff_drive_on_incline(True), diff_drive_on_incline(False)
    assert folded.ignorable_coordinates == (0, 1)  # phi enters V~, so it is not ignorable in all three
    assert raw.ignorable_coordinates == ()
    qs = ca.SX.sym("q", 3)
    assert not ca.depends_on(folded.reduced_mass(qs), qs) and not ca.depends_on(folded.reduced_input(qs), qs)
    xs = ca.SX.sym("x", 5)
    assert ca.depends_on(folded.reduced_bias(xs), xs[2])
    rng = np.random.default_rng(7)
    for _ in range(50):
        x, u = rng.uniform(-3, 3, 5), rng.uniform(-5e-3, 5e-3, 2)
        a = np.asarray(folded.forward(x, u)).ravel()
        b = np.asarray(raw.forward(x, u)).ravel()
        assert np.abs(a - b).max() <= 1e-12 * np.abs(b).max()
        assert np.abs(a[3:] - b[3:]).max() <= 1e-12 * np.abs(b[3:]).max()
        vdot = a[3:]
        np.testing.assert_allclose(np.asarray(folded.inverse(x, vdot)).ravel(), u, rtol=1e-9, atol=1e-14)
    n_folded, n_raw = folded.forward.n_instructions(), raw.forward.n_instructions()
    assert n_folded < 0.6 * n_raw, (n_folded, n_raw)
    # the heading's slope term is really there: turning the robot changes its acceleration
    x = np.array([0.0, 0.0, 0.0, 0.1, 0.2])
    assert abs(float(folded.forward(x, [0, 0])[3]) - float(folded.forward(x + [0, 0, 1.0, 0, 0], [0, 0])[3])) > 0.1
