"""The rear-wheel-drive car against an independent numpy derivation, its constraints and its flatness map.

Hand derivation (numpy only, no CasADi, no builder). q = [x, y, phi, delta],
mass centre pc = (x + b cos phi, y + b sin phi), so T = q'^T M(q) q' / 2 with

    M = [[m, 0, -m b sin phi, 0],
         [0, m,  m b cos phi, 0],
         [-m b sin phi, m b cos phi, m b^2 + J + Js, Js],
         [0, 0, Js, Js]],

Coriolis C_i = sum_jk (dM_ij/dq_k - 1/2 dM_jk/dq_i) q'_j q'_k, damping
F = [0, 0, 0, c delta'], E u = [cos phi tau_d / r, sin phi tau_d / r, 0, tau_s],
constraints A q' = 0 with

    A = [[-sin phi, cos phi, 0, 0],
         [-sin(phi + delta), cos(phi + delta), l cos delta, 0]],

and the Lagrange equations with multipliers solved as the KKT system
[M A^T; A 0] [q''; lambda] = [E u - C - F; -A' q'].
"""

import dataclasses

import casadi as ca
import numpy as np
import pytest

from models import Plant, figure_eight, simulate_continuous
from models.car import DEFAULT_MAX_STEER, CarLike, CarParams, car_flatness, car_like, time_derivative
from models.feedforward import feedforward_function, sample_reference
from models.robot import Robot, check_controlled

DEFAULT = CarParams()
#: Exaggerated parameters, so that every term (offset b, steering inertia, damping) weighs.
HEAVY = CarParams(m=1.3, J=0.02, Js=0.004, wheelbase=0.3, b=0.1, r=0.05, steering_damping=0.02)
CAR = car_like()


def hand_mass_matrix(q, p):
    _, _, phi, _ = q
    s, c = np.sin(phi), np.cos(phi)
    mb = p.m * p.b
    return np.array([[p.m, 0, -mb * s, 0],
                     [0, p.m, mb * c, 0],
                     [-mb * s, mb * c, p.m * p.b**2 + p.J + p.Js, p.Js],
                     [0, 0, p.Js, p.Js]])


def hand_mass_matrix_derivatives(q, p):
    """dM/dq_k (k = 0..3) by hand: only the phi column/row entries depend on phi."""
    _, _, phi, _ = q
    dM = np.zeros((4, 4, 4))
    mb = p.m * p.b
    dM[2][0, 2] = dM[2][2, 0] = -mb * np.cos(phi)
    dM[2][1, 2] = dM[2][2, 1] = -mb * np.sin(phi)
    return dM


def hand_constraints(q, p):
    _, _, phi, delta = q
    return np.array([[-np.sin(phi), np.cos(phi), 0, 0],
                     [-np.sin(phi + delta), np.cos(phi + delta), p.wheelbase * np.cos(delta), 0]])


def hand_constraints_rate(q, dq, p):
    _, _, phi, delta = q
    dphi, ddelta = dq[2], dq[3]
    return np.array([[-np.cos(phi) * dphi, -np.sin(phi) * dphi, 0, 0],
                     [-np.cos(phi + delta) * (dphi + ddelta), -np.sin(phi + delta) * (dphi + ddelta),
                      -p.wheelbase * np.sin(delta) * ddelta, 0]])


def hand_kinematics(q, p):
    _, _, phi, delta = q
    return np.array([[np.cos(phi), 0], [np.sin(phi), 0], [np.tan(delta) / p.wheelbase, 0], [0, 1]])


def hand_pseudo_accelerations(x, u, p):
    """[v', delta''] from the KKT system of the Lagrange equations with multipliers."""
    q, v = np.asarray(x[:4]), np.asarray(x[4:])
    dq = hand_kinematics(q, p) @ v
    M = hand_mass_matrix(q, p)
    dM = hand_mass_matrix_derivatives(q, p)
    coriolis = np.array([sum((dM[k][i, j] - 0.5 * dM[i][j, k]) * dq[j] * dq[k]
                             for j in range(4) for k in range(4)) for i in range(4)])
    damping = np.array([0, 0, 0, p.steering_damping * dq[3]])
    phi = q[2]
    forces = np.array([np.cos(phi) * u[0] / p.r, np.sin(phi) * u[0] / p.r, 0, u[1]])
    A = hand_constraints(q, p)
    kkt = np.block([[M, A.T], [A, np.zeros((2, 2))]])
    rhs = np.concatenate([forces - coriolis - damping, -hand_constraints_rate(q, dq, p) @ dq])
    ddq = np.linalg.solve(kkt, rhs)[:4]
    # v = cos phi x' + sin phi y' (the rear axle's speed along its heading)
    v_dot = np.cos(phi) * ddq[0] + np.sin(phi) * ddq[1] + dq[2] * (-np.sin(phi) * dq[0] + np.cos(phi) * dq[1])
    return np.array([v_dot, ddq[3]]), dq


def random_states(rng, count, speed=1.0):
    return [np.array([*rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi), rng.uniform(-1.2, 1.2),
                      rng.uniform(-speed, speed), rng.uniform(-3, 3)]) for _ in range(count)]


def forward(model, x, u):
    return np.asarray(model.forward(x, u)).ravel()


def test_hand_mass_matrix_derivatives_match_finite_differences():
    """Guards the reference derivation itself."""
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-3, 3, 4)
        for k in range(4):
            e = np.zeros(4)
            e[k] = 1e-6
            fd = (hand_mass_matrix(q + e, HEAVY) - hand_mass_matrix(q - e, HEAVY)) / 2e-6
            np.testing.assert_allclose(hand_mass_matrix_derivatives(q, HEAVY)[k], fd, atol=1e-8)


@pytest.mark.parametrize("params", [DEFAULT, HEAVY], ids=["default", "heavy"])
def test_forward_matches_lagrange_multiplier_derivation(params):
    model = car_like(params)
    rng = np.random.default_rng(1)
    limit = np.asarray(CAR.default_torque_limit) * (1 if params is DEFAULT else 100)
    for x in random_states(rng, 40):
        u = rng.uniform(-1, 1, 2) * limit
        vdot, dq = hand_pseudo_accelerations(x, u, params)
        xdot = forward(model, x, u)
        np.testing.assert_allclose(xdot[:4], dq, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(xdot[4:], vdot, rtol=1e-9, atol=1e-9 * np.abs(vdot).max())


def test_inverse_undoes_forward():
    rng = np.random.default_rng(2)
    for params, scale in ((DEFAULT, 1), (HEAVY, 100)):
        model = car_like(params)
        limit = np.asarray(CAR.default_torque_limit) * scale
        for x in random_states(rng, 30):
            u = rng.uniform(-1, 1, 2) * limit
            back = np.asarray(model.inverse(x, forward(model, x, u)[4:])).ravel()
            assert np.all(np.abs(back - u) <= 1e-10 * limit), (back, u)


def test_reduced_dynamics_are_heading_and_position_invariant():
    """On a flat floor v' and delta'' cannot depend on where the car is or where it points."""
    rng = np.random.default_rng(3)
    for x in random_states(rng, 10):
        u = rng.uniform(-1e-3, 1e-3, 2)
        moved = x + np.array([0.7, -1.3, 2.1, 0, 0, 0])
        np.testing.assert_allclose(forward(CAR, moved, u)[4:], forward(CAR, x, u)[4:], rtol=1e-12, atol=1e-15)
    assert CAR.ignorable_coordinates == (0, 1, 2)


def test_constraints_annihilate_the_kinematics():
    """A(q) q' = 0 for q' = S v: the model's own A and S, and the hand A against the model's q'."""
    rng = np.random.default_rng(4)
    for x in random_states(rng, 20):
        q = x[:4]
        A, S = np.asarray(CAR.constraints(q)), np.asarray(CAR.kinematics(q))
        assert np.abs(A @ S).max() < 1e-12
        np.testing.assert_allclose(A, hand_constraints(q, DEFAULT), atol=1e-15)
        dq = forward(CAR, x, [1e-3, 1e-5])[:4]
        assert np.abs(hand_constraints(q, DEFAULT) @ dq).max() < 1e-12


def test_simulated_path_has_no_lateral_slip():
    """After CVODES integration the wheels' lateral velocities (q' by finite differences of the path) vanish;
    the mass centre's does not (b phi' != 0), so the check bites."""
    t = ca.SX.sym("t")
    u = ca.Function("u", [t], [ca.vertcat(1e-3 * (ca.sin(0.7 * t) + 0.5), 3e-5 * ca.sin(2.0 * t))])
    h = 0.01
    times = np.arange(0.0, 4.0 + 1e-9, h)
    xs = simulate_continuous(CAR, np.array([0.2, -0.1, 0.4, 0.3, 0.05, 0.0]), u, times)
    q = xs[:, :4]
    dq = (q[:-4] - 8 * q[1:-3] + 8 * q[3:-1] - q[4:]) / (12 * h)  # 4th-order central differences
    phi, delta = q[2:-2, 2], q[2:-2, 3]
    rear = -np.sin(phi) * dq[:, 0] + np.cos(phi) * dq[:, 1]
    front = (-np.sin(phi + delta) * dq[:, 0] + np.cos(phi + delta) * dq[:, 1]
             + DEFAULT.wheelbase * np.cos(delta) * dq[:, 2])
    mass_centre = rear + DEFAULT.b * dq[:, 2]
    assert np.abs(rear).max() < 1e-8
    assert np.abs(front).max() < 1e-8
    assert np.abs(mass_centre).max() > 1e-3
    assert np.ptp(phi) > 0.5 and np.ptp(delta) > 0.01  # it really turned and steered
    # The held-input plant (Plant) keeps the same constraint: v and the heading move together.
    xp = Plant(CAR, 0.033).simulate(xs[0], np.tile([1e-3, 2e-5], (60, 1)))
    x_dot = np.array([forward(CAR, x, [1e-3, 2e-5]) for x in xp])
    assert np.abs(-np.sin(xp[:, 2]) * x_dot[:, 0] + np.cos(xp[:, 2]) * x_dot[:, 1]).max() < 1e-15


def test_feedforward_reproduces_the_figure_eight_open_loop():
    """The flatness map's torques drive the nominal car along the reference: < 1e-6 m after one lap (30 s)."""
    ref = figure_eight()
    ff = feedforward_function(CAR, ref)
    t = ca.SX.sym("t")
    torque = ca.Function("u_ff", [t], [ff(t)[2]])
    times = np.linspace(0.0, 30.0, 301)
    xs = simulate_continuous(CAR, np.asarray(ff(0.0)[0]).ravel(), torque, times)
    p_ref = np.array([np.asarray(ref.position(s)).ravel() for s in times])
    assert np.abs(xs[:, :2] - p_ref).max() < 1e-6
    x_ref = sample_reference(CAR, ref, times).state
    np.testing.assert_allclose(xs[:, 2:], x_ref[:, 2:], atol=1e-6)


def figure_eight_by_hand(t, a=0.7, T=30.0):
    w = 2 * np.pi / T
    d1 = np.array([a * w * np.cos(w * t), 2 * a * w * np.cos(2 * w * t)])
    d2 = np.array([-a * w**2 * np.sin(w * t), -4 * a * w**2 * np.sin(2 * w * t)])
    return d1, d2


def hand_steering(t, wheelbase):
    d1, d2 = figure_eight_by_hand(t)
    speed = np.hypot(*d1)
    return np.arctan(wheelbase * (d1[0] * d2[1] - d1[1] * d2[0]) / speed**3)


@pytest.mark.parametrize("t", [0.0, 3.1, 7.5, 11.0, 18.2, 26.9])
def test_flatness_state_matches_hand_figure_eight(t):
    ref = figure_eight()
    state, vdot = (np.asarray(a).ravel() for a in CAR.flat_output(ref.derivatives(4)(t)))
    d1, d2 = figure_eight_by_hand(t)
    speed = np.hypot(*d1)
    l = DEFAULT.wheelbase
    assert state[2] == pytest.approx(np.arctan2(d1[1], d1[0]), abs=1e-13)
    assert state[3] == pytest.approx(hand_steering(t, l), abs=1e-13)
    assert state[4] == pytest.approx(speed, rel=1e-13)
    assert vdot[0] == pytest.approx(d1 @ d2 / speed, abs=1e-13)
    h = 1e-4  # delta' and delta'' by central differences of the hand delta(t)
    d_delta = (hand_steering(t + h, l) - hand_steering(t - h, l)) / (2 * h)
    dd_delta = (hand_steering(t + h, l) - 2 * hand_steering(t, l) + hand_steering(t - h, l)) / h**2
    assert state[5] == pytest.approx(d_delta, abs=1e-7)
    assert vdot[1] == pytest.approx(dd_delta, abs=1e-5)


def test_time_derivative_is_the_chain_rule():
    D = ca.SX.sym("D", 2, 3)
    expr = D[0, 0] ** 2 * D[1, 1]  # d/dt (x^2 y') = 2 x x' y' + x^2 y''
    expected = 2 * D[0, 0] * D[0, 1] * D[1, 1] + D[0, 0] ** 2 * D[1, 2]
    f = ca.Function("f", [D], [time_derivative(expr, D) - expected])
    assert float(f(np.random.default_rng(5).uniform(-2, 2, (2, 3)))) == pytest.approx(0, abs=1e-14)
    with pytest.raises(ValueError, match="highest derivative"):
        time_derivative(D[0, 2], D)
    with pytest.raises(ValueError, match="2 x 5"):
        car_flatness(ca.SX.sym("D", 2, 4), 0.05)


def test_figure_eight_fits_the_steering_limit_and_the_torque_limits():
    """Peak |delta| 0.539 rad <= 0.6 rad; the default torque limits are about 4 x the peak feedforward."""
    ref = figure_eight()
    samples = sample_reference(CAR, ref, np.arange(910) * 0.033, zoh_dt=0.033)
    dense = sample_reference(CAR, ref, np.linspace(0.0, 30.0, 30001))
    peak_delta = np.abs(dense.state[:, 3]).max()
    assert peak_delta <= CAR.max_steer == DEFAULT_MAX_STEER == 0.6
    assert peak_delta == pytest.approx(0.539, abs=1e-3)
    ratio = np.asarray(CAR.default_torque_limit) / np.abs(samples.torque).max(axis=0)
    assert np.all((3.5 < ratio) & (ratio < 4.5)), ratio
    np.testing.assert_allclose(np.diag(CAR.default_R) * np.asarray(CAR.default_torque_limit) ** 2, 2.5)


def test_is_a_controllable_robot():
    assert isinstance(CAR, CarLike) and isinstance(CAR, Robot)
    assert check_controlled(CAR) is CAR
    assert (CAR.nx, CAR.nu, CAR.nq, CAR.nv, CAR.flat_order) == (6, 2, 4, 2, 4)
    assert CAR.state_labels == ("x", "y", "phi", "delta", "v", "delta_dot")
    assert CAR.input_labels == ("tau_drive", "tau_steer")
    assert CAR.angle_indices == (2,) and CAR.rotation_invariant and CAR.output_name == "rear-axle midpoint"
    assert CAR.params == DEFAULT
    x = np.arange(6.0)
    np.testing.assert_array_equal(np.asarray(CAR.output_from_state(x)).ravel(), x)
    np.testing.assert_array_equal(np.asarray(CAR.state_from_output(x)).ravel(), x)
    assert np.diag(CAR.default_Q).tolist() == [1e4, 1e4, 10, 1, 1, 0.01]


@pytest.mark.parametrize("field", ["m", "J", "Js", "wheelbase", "r"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf"), "1", None, True])
def test_bad_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=rf"CarParams\.{field}\b"):
        CarParams(**{field: value})


def test_offset_and_damping_ranges():
    assert CarParams(b=-0.01).b == -0.01  # the mass centre may sit behind the rear axle
    assert CarParams(steering_damping=0).steering_damping == 0.0
    for field, value in (("b", float("nan")), ("b", "x"), ("steering_damping", -1e-6),
                         ("steering_damping", float("inf"))):
        with pytest.raises(ValueError, match=rf"CarParams\.{field}\b"):
            CarParams(**{field: value})
    with pytest.raises(TypeError, match="params must be a CarParams"):
        car_like({"m": 1.0})
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULT.m = 2.0
