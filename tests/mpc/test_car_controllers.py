"""The controller layer on a robot other than the differential drive: the car (nx = 6), every controller.

The car is built by ``reduce_lagrangian`` (tests/models/test_car.py checks it against an
independent derivation); here it goes through TrackingProblem, every NMPC
backend, the LMPC, the open loop and the closed-loop runner.
"""

import math

import casadi as ca
import numpy as np
import pytest

from experiments.bench.controllers import closed_loop_cost
from experiments.metrics import compute_metrics, position_error
from experiments.runner import run_closed_loop, start_state
from models import (
    Plant,
    car_like,
    diff_drive_flatness,
    figure_eight,
    make_robot,
    reduce_lagrangian,
    sample_reference,
    straight_line,
)
from mpc import LinearMPC, MPCConfig, NonlinearMPC, OpenLoop, TrackingProblem, make_controller
from mpc.problem import riccati_terminal_weight

CAR = car_like()
REF = figure_eight()
CFG = MPCConfig()


def test_tracking_problem_takes_its_sizes_from_the_model():
    pr = TrackingProblem(CAR, REF, CFG)
    assert (pr.nx, pr.nu) == (6, 2)
    X, U = (np.asarray(a) for a in pr.horizon_reference(3.0))
    assert X.shape == (6, CFG.horizon + 1) and U.shape == (2, CFG.horizon)
    ref = sample_reference(CAR, REF, 3.0 + CFG.dt * np.arange(CFG.horizon + 1), zoh_dt=CFG.dt)
    np.testing.assert_allclose(X.T, ref.state, atol=1e-12)  # same reference as the sampled one
    np.testing.assert_allclose(U.T, ref.torque[:-1], atol=1e-15)
    # the car's own weights and per-input limits (drive and steering torques differ 26-fold)
    np.testing.assert_array_equal(pr.Q, CAR.default_Q)
    np.testing.assert_array_equal(pr.torque_limit, CAR.default_torque_limit)
    assert pr.torque_limit[0] > 20 * pr.torque_limit[1]


@pytest.mark.parametrize("kwargs,match", [
    ({"Q": np.eye(5)}, r"MPCConfig.Q must be 6 x 6 for model 'car_like'"),
    ({"R": np.eye(3)}, r"MPCConfig.R must be 2 x 2"),
    ({"torque_limit": (1e-3, 1e-4, 1e-4)}, r"torque_limit must be one number or 2"),
    ({"state_upper": np.ones(5)}, r"state_upper must have 6 entries"),
    ({"wheel_speed_limit": 10.0}, r"declares no wheel_speeds"),
])
def test_weights_and_bounds_are_checked_against_the_model(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NonlinearMPC(CAR, REF, MPCConfig(**kwargs), solver="rti")


def test_a_reduced_model_without_robot_knowledge_is_refused_with_a_hint():
    with pytest.raises(TypeError, match="make_robot"):
        TrackingProblem(incline_model(alpha=0.1), REF, CFG)


def test_open_loop_feedforward_follows_the_reference_on_the_nominal_car():
    """The car's flatness map and inverse dynamics, held over samples: drift over one lap of 30 s."""
    rec = run_closed_loop(OpenLoop(CAR, REF, CFG), CAR, REF, 909, CFG.dt)
    drift = position_error(rec)
    assert drift.max() < 3e-4  # measured 1.1e-4 m (the diff drive's: 7.5e-5 m); a wrong map gives metres
    assert drift[0] < 1e-12


@pytest.mark.parametrize("name,solver", [("nmpc", "ipopt"), ("nmpc", "fatrop"), ("nmpc", "sqp"),
                                         ("nmpc", "rti"), ("lmpc", None)])
def test_every_mpc_brings_the_car_back_to_its_reference(name, solver):
    ctrl = make_controller(name, CAR, REF, CFG, solver=solver)
    x0 = start_state(CAR, REF, (0.02, -0.02, 0.1))
    rec = run_closed_loop(ctrl, CAR, REF, 150, CFG.dt, x0=x0, torque_limit=ctrl.problem.torque_limit)
    m = compute_metrics(rec)
    assert m.failures == 0
    assert m.max_position_error_m > 0.02  # it did start off the reference
    assert m.final_position_error_m < 1e-4  # measured 1e-7 m after 5 s
    assert m.bound_violations == 0
    assert np.abs(rec.u_command).max(axis=0)[1] <= CAR.default_torque_limit[1] * (1 + 1e-6)
    result = ctrl.step(rec.measured[-1], rec.t[-2])
    assert result.x_pred.shape == (CFG.horizon + 1, 6) and result.u_pred.shape == (CFG.horizon, 2)


def test_rti_on_the_car_costs_what_the_full_solve_costs():
    """Closed loop from an offset start: the real-time iteration's cost within 1 % of IPOPT's."""
    x0 = start_state(CAR, REF, (0.02, -0.02, 0.1))
    costs = {}
    for solver in ("ipopt", "rti"):
        ctrl = NonlinearMPC(CAR, REF, CFG, solver=solver)
        rec = run_closed_loop(ctrl, CAR, REF, 90, CFG.dt, x0=x0, torque_limit=ctrl.problem.torque_limit)
        costs[solver] = closed_loop_cost(rec, ctrl.problem)
    assert abs(costs["rti"] - costs["ipopt"]) <= 0.01 * costs["ipopt"]


def test_heading_branch_does_not_change_the_car_input():
    x = start_state(CAR, REF, (0.01, 0.0, 0.05), t0=2.0)
    ctrl = NonlinearMPC(CAR, REF, CFG, solver="rti")
    a = ctrl.step(x, 2.0)
    ctrl.reset()
    x2 = x.copy()
    x2[2] += 6 * np.pi
    b = ctrl.step(x2, 2.0)
    np.testing.assert_allclose(b.u, a.u, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(b.x_pred[:, 2] - 6 * np.pi, a.x_pred[:, 2], atol=1e-9)


def test_terminal_weight_is_rotated_only_for_rotation_invariant_models():
    """A line reference (non-periodic): the car's rotated t = 0 solution is the DARE at the end heading;
    a model that does not declare rotation invariance gets the DARE of the linearisation at t_end itself."""
    line = straight_line(start=(0.0, 0.0), heading=0.7, speed=0.1)
    pr = TrackingProblem(CAR, line, CFG)
    X, U = (np.asarray(a) for a in pr.horizon_reference(5.0))
    direct = riccati_terminal_weight(pr.jacobians, X[:, 0], U[:, 0], pr.Q, pr.R)
    np.testing.assert_allclose(pr.terminal_matrix(5.0, X[2, 0]), direct, rtol=1e-6, atol=1e-8 * np.abs(direct).max())

    incline = incline_robot(alpha=0.2)
    assert not incline.rotation_invariant
    pr = TrackingProblem(incline, line, MPCConfig(Q=np.diag([1e4, 1e4, 10, 1, 0.01]), R=np.diag([1e5, 1e5])))
    for t_end in (2.0, 7.25):  # grid points of the table (0.25 s spacing)
        X, U = (np.asarray(a) for a in pr.horizon_reference(t_end))
        direct = riccati_terminal_weight(pr.jacobians, X[:, 0], U[:, 0], pr.Q, pr.R)
        np.testing.assert_allclose(pr.terminal_matrix(t_end, X[2, 0]), direct, rtol=1e-9,
                                   atol=1e-9 * np.abs(direct).max())


def incline_model(alpha: float, friction: float = 0.0):
    """A differential drive (axle-midpoint coordinates, d = 0) on a slope of angle alpha along x (a ReducedModel)."""
    m, J, L, r, g = 0.75, 0.001, 0.075, 0.024, 9.81
    q, dq = ca.SX.sym("q", 3), ca.SX.sym("dq", 3)
    c, s = ca.cos(q[2]), ca.sin(q[2])
    lagrangian = 0.5 * m * ca.sumsqr(dq[:2]) + 0.5 * J * dq[2] ** 2 - m * g * ca.sin(alpha) * q[0]
    E = ca.vertcat(ca.horzcat(c, c), ca.horzcat(s, s), ca.horzcat(L / 2, -L / 2)) / r
    S = ca.vertcat(ca.horzcat(c, 0), ca.horzcat(s, 0), ca.horzcat(0, 1))
    wheels = ca.vertcat(c * dq[0] + s * dq[1] + L / 2 * dq[2], c * dq[0] + s * dq[1] - L / 2 * dq[2]) / r
    return reduce_lagrangian(q, dq, E, lagrangian=lagrangian, kinematics=S, constraints=ca.horzcat(-s, c, 0),
                             dissipation=0.5 * friction * ca.sumsqr(wheels), name="incline",
                             state_labels=("x", "y", "phi", "v", "omega"), input_labels=("tau_r", "tau_l"))


def incline_robot(alpha: float, friction: float = 0.0):
    """The incline model made controllable: the diff drive's flatness map, heading the only angle."""
    return make_robot(incline_model(alpha, friction), flatness=diff_drive_flatness, flat_order=3,
                      angle_indices=(2,))


def test_a_model_of_your_own_is_controlled_on_its_plant():
    """The incline with viscous wheel friction: gravity and friction enter only through the inverse model."""
    robot = incline_robot(alpha=0.1, friction=1e-5)
    cfg = MPCConfig(Q=np.diag([1e4, 1e4, 10, 1, 0.01]), R=np.diag([1e5, 1e5]), torque_limit=0.1)
    ctrl = NonlinearMPC(robot, REF, cfg, solver="rti")
    x = start_state(robot, REF, (0.02, 0.0, 0.0))
    plant = Plant(robot, cfg.dt)
    for k in range(100):
        x = plant.step(x, ctrl.step(x, k * cfg.dt).u)
    ref = sample_reference(robot, REF, [100 * cfg.dt]).state[0]
    assert np.hypot(*(x[:2] - ref[:2])) < 1e-4


def test_one_controller_stepped_from_two_threads_serialises_its_steps():
    """Each thread gets whole steps: the same inputs as the same calls made one after the other
    (to OSQP's tolerance for the LMPC, whose ADMM step size adapts with the history of its solves)."""
    import pickle
    import threading

    # (the LMPC's inputs differ by up to 1.03e-5 N m between interleavings: 1e-4 N m is 1.5 % of its limit,
    # far below what a step torn between two threads gives)
    for make, atol in ((lambda: NonlinearMPC(CAR, REF, CFG, solver="ipopt"), 1e-5),
                       (lambda: LinearMPC(CAR, REF, CFG), 1e-4)):
        shared, alone = make(), make()
        states = [start_state(CAR, REF, (0.01 * k, 0.0, 0.0), t0=0.1 * k) for k in range(40)]
        expected = {}
        for k in range(40):  # cold steps (times jump): each depends on its own (x, t) only
            expected[k] = alone.step(states[k], 0.1 * k + 10 * (k % 2)).u
        results: dict[int, np.ndarray] = {}
        threads = [threading.Thread(target=_step_all, args=(shared, states, range(i, 40, 2), results))
                   for i in (0, 1)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        for k in range(40):
            np.testing.assert_allclose(results[k], expected[k], rtol=0, atol=atol)  # limits 6.5, 0.25 mN m
        with pytest.raises(TypeError, match="cannot be pickled"):
            pickle.dumps(shared)


def _step_all(ctrl, states, ks, results):
    for k in ks:
        results[k] = ctrl.step(states[k], 0.1 * k + 10 * (k % 2)).u


@pytest.mark.parametrize("make", [lambda m, r: NonlinearMPC(m, r, solver="rti"),
                                  lambda m, r: NonlinearMPC(m, r, solver="ipopt"), lambda m, r: LinearMPC(m, r)],
                         ids=["rti", "ipopt", "lmpc"])
def test_a_reference_beyond_the_steering_limit_is_refused_at_construction(make):
    """A 5 cm circle needs delta = atan(L / R) = atan(0.05 / 0.05) = pi / 4 > max_steer = 0.6: the RTI failed
    all 300 steps and its fallback held the steering 31 % over the limit. Refused, naming the bound; a 20 cm
    circle (delta = 0.245) builds."""
    from models import car_like, circle

    car = car_like()
    wheelbase = car.params.wheelbase
    with pytest.raises(ValueError, match=r"needs delta = 0\.7854 .* delta <= 0\.6 \(e\.g\. the car's max_steer\)"):
        make(car, circle(radius=0.05, period=10.0))
    assert math.isclose(math.atan(wheelbase / 0.05), math.pi / 4)
    make(car, circle(radius=0.2, period=10.0))


@pytest.mark.parametrize("solver", ["rti", "ipopt"])
def test_the_car_with_its_soft_steering_bound_and_a_torque_rate_limit_holds_the_limit(solver):
    """One soft state (the steering angle) and the hard rate rows: the multiple-shooting transcription sliced
    the single slack past its end (a 1x0 SX, 5 rows against 4) and every NLP controller of the car failed at
    construction. From the offset start the applied torque changes stay within the limit, no failure."""
    from experiments.scenarios import OFFSET

    reference, rate, dt = figure_eight(), 0.05, 0.033
    controller = NonlinearMPC(CAR, reference, MPCConfig(torque_rate_limit=rate), solver=solver)
    record = run_closed_loop(controller, CAR, reference, 60, dt, x0=start_state(CAR, reference, OFFSET),
                             plant_method="rk4", torque_rate_bound=rate)
    assert record.failures == 0 and compute_metrics(record).rate_violations == 0
    first = np.asarray(controller.problem.horizon_reference(0.0)[1])[:, 0]  # the last command of a cold start
    steps = np.abs(np.diff(np.vstack([first, record.u_applied]), axis=0))
    assert steps.max() <= rate * dt + 1e-9 and steps.max() > 0.5 * rate * dt  # held, and active
