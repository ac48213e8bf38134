"""General constraints h(x, u, t) <= 0: the specs against closed forms, and every MPC going around a disc."""

import casadi as ca
import numpy as np
import pytest

from experiments.runner import run_closed_loop
from models import diff_drive, figure_eight
from mpc import LinearMPC, MPCConfig, NonlinearMPC, Status
from mpc.constraints import CircleObstacle, HalfPlane, PathConstraint

MODEL, REF = diff_drive(), figure_eight()
DT = 0.033


def axle(x):
    return np.asarray(MODEL.axle_from_state(x)).ravel()[:2]


def test_circle_obstacle_is_its_radius_minus_the_distance_of_the_output_point():
    obstacle = CircleObstacle(center=(1.0, 0.5), radius=0.05, robot_radius=0.02)
    x = np.array([1.1, 0.6, 0.7, 0.2, 0.1])  # mass-centre coordinates: the axle midpoint is elsewhere
    h = float(obstacle.on(MODEL)(x, np.zeros(2), 0.0))
    # (the distance is smoothed, sqrt(d^2 + 1e-12): 1e-11 at d = 6 cm)
    assert h == pytest.approx(0.07 - np.hypot(*(axle(x) - [1.0, 0.5])), abs=1e-10)
    assert obstacle.clearance(axle(x)[None, :], [0.0])[0] == pytest.approx(-h, abs=1e-10)


def test_a_moving_obstacle_follows_its_centre_function():
    obstacle = CircleObstacle(center=lambda t: (1.0 + 0.1 * t, 0.5), radius=0.05)
    x = np.array([1.3, 0.5, 0.0, 0.0, 0.0])
    for t in (0.0, 2.0, 3.0):
        h = float(obstacle.on(MODEL)(x, np.zeros(2), t))
        assert h == pytest.approx(0.05 - np.hypot(*(axle(x) - [1.0 + 0.1 * t, 0.5])), abs=1e-10)
    np.testing.assert_allclose(obstacle.center_at([0.0, 2.0]), [[1.0, 0.5], [1.2, 0.5]])


def test_half_plane_is_the_signed_distance_to_the_wall():
    wall = HalfPlane(normal=(0.0, 2.0), offset=3.0, robot_radius=0.1)  # y <= 1.5 - 0.1
    x = np.array([1.0, 1.2, 0.0, 0.0, 0.0])
    h = float(wall.on(MODEL)(x, np.zeros(2), 0.0))
    assert h == pytest.approx(axle(x)[1] - 1.5 + 0.1, abs=1e-12)
    assert wall.clearance(axle(x)[None, :], [0.0])[0] == pytest.approx(-h, abs=1e-12)


def test_a_path_constraint_takes_any_expression_and_bad_specs_are_refused():
    fast = PathConstraint(lambda x, u, t: ca.vertcat(x[3] - 0.25, u[0] - u[1]), name="speed")
    assert fast.on(MODEL).numel_out(0) == 2
    with pytest.raises(ValueError, match="no rows"):
        PathConstraint(lambda x, u, t: ca.SX(0, 1)).on(MODEL)
    with pytest.raises(ValueError, match="other than"):
        PathConstraint(lambda x, u, t: x[0] - ca.SX.sym("q")).on(MODEL)
    with pytest.raises(TypeError, match="callable"):
        PathConstraint(3.0)
    with pytest.raises(ValueError, match="radius must be a positive"):
        CircleObstacle((0.0, 0.0), radius=0.0)
    with pytest.raises(ValueError, match="center must be two finite"):
        CircleObstacle((0.0, np.nan), radius=0.1)
    with pytest.raises(ValueError, match="not both zero"):
        HalfPlane((0.0, 0.0), 1.0)
    with pytest.raises(ValueError, match="is not a PathConstraint"):
        MPCConfig(constraints=("wall",))
    assert MPCConfig(constraints=CircleObstacle((0.0, 0.0), 0.1)).constraints[0].radius == 0.1


def disc_on_the_path(t=8.0, lateral=0.03):
    """A disc of 5 cm plus a robot radius of 5 cm, its centre 3 cm beside the path at t."""
    s = REF.sample([t])[0]
    centre = s[:2] + lateral * np.array([-np.sin(s[2]), np.cos(s[2])])
    return CircleObstacle(center=tuple(centre), radius=0.05, robot_radius=0.05)


@pytest.mark.parametrize("make, collision_tol", [
    (lambda c: NonlinearMPC(MODEL, REF, c, solver="ipopt"), 1e-6),
    (lambda c: NonlinearMPC(MODEL, REF, c, solver="fatrop"), 1e-6),
    (lambda c: NonlinearMPC(MODEL, REF, c, solver="rti"), 1e-6),
    (lambda c: LinearMPC(MODEL, REF, c), 1e-5),
], ids=["ipopt", "fatrop", "rti", "lmpc"])
def test_every_mpc_goes_around_a_disc_on_the_path_and_rejoins(make, collision_tol):
    obstacle = disc_on_the_path()
    steps = int(11.0 / DT)
    blind = run_closed_loop(make(MPCConfig()), MODEL, REF, steps, DT, plant_method="rk4", plant_steps=4)
    record = run_closed_loop(make(MPCConfig(constraints=(obstacle,))), MODEL, REF, steps, DT,
                             plant_method="rk4", plant_steps=4)
    assert obstacle.clearance(blind.positions, blind.t).min() < -0.05  # without it: straight through
    clearance = obstacle.clearance(record.positions, record.t)
    assert clearance.min() > -collision_tol and record.failures == 0
    error = np.hypot(*(record.positions - record.reference_positions).T)
    assert error.max() > 0.03           # it went around
    assert error[-1] < 1e-4             # and is back on the path 2 s after the disc


def test_the_obstacle_scenario_scores_clearance_and_collisions(tmp_path):
    """The built-in scenario through the comparison: metrics, and the obstacle drawn in the paths figure."""
    from dataclasses import replace

    from experiments.compare import run_comparison, write_outputs
    from experiments.metrics import clearance
    from experiments.scenarios import SCENARIOS

    scenario = replace(SCENARIOS["obstacle"], duration=12.0)
    runs = {r.record.controller: r for r in run_comparison([scenario], ["open_loop", "nmpc"], nmpc_solver="rti")}
    blind, rti = runs["open_loop"].metrics, runs["nmpc"].metrics
    assert blind.collisions > 0 and blind.min_clearance_m < 0  # open loop (from the offset) hits it
    assert rti.collisions == 0 and rti.failures == 0 and rti.min_clearance_m > -1e-6
    assert rti.min_clearance_m == pytest.approx(clearance(runs["nmpc"].record).min())
    assert rti.rms_position_error_outside_obstacles_m < 5e-5  # back on the path outside the obstacle's window
    assert np.isnan(runs["nmpc"].metrics.rms_estimate_position_error_after_2s_m)
    files = write_outputs(list(runs.values()), tmp_path)
    assert tmp_path / "obstacle_paths.png" in files


def test_obstacles_from_a_scenario_file(tmp_path):
    from experiments.errors import ConfigError
    from experiments.scenario_files import load_scenarios

    path = tmp_path / "obs.toml"
    path.write_text('[slalom]\nbase = "offset"\nobstacles = [{center = [1.8, 0.75], radius = 0.04}, '
                    '{normal = [0.0, 1.0], offset = 1.7, robot_radius = 0.02}]\n')
    scenario = load_scenarios(path)["slalom"]
    disc, wall = scenario.mpc_config().constraints
    assert isinstance(disc, CircleObstacle) and disc.center == (1.8, 0.75) and disc.robot_radius == 0.0
    assert isinstance(wall, HalfPlane) and wall.offset == 1.7
    path.write_text('[bad]\nobstacles = [{radius = 0.04}]\n')
    with pytest.raises(ConfigError, match="neither a disc"):
        load_scenarios(path)


@pytest.mark.parametrize("solver", ["rti", "lmpc"])
def test_a_disc_and_a_wall_together(solver):
    """Two constraint objects (two rows per stage): both respected; the wall cuts the top of the figure-eight."""
    from experiments.metrics import compute_metrics

    wall = HalfPlane(normal=(0.0, 1.0), offset=1.58)  # the path peaks at y = 1.6 m
    config = MPCConfig(constraints=(disc_on_the_path(), wall))
    ctrl = LinearMPC(MODEL, REF, config) if solver == "lmpc" else NonlinearMPC(MODEL, REF, config, solver=solver)
    record = run_closed_loop(ctrl, MODEL, REF, 400, DT, plant_method="rk4", plant_steps=4)
    metrics = compute_metrics(record)
    assert metrics.collisions == 0 and metrics.failures == 0
    assert record.positions[:, 1].max() <= 1.58 + 1e-5 < REF.sample(np.linspace(0, 30, 601))[:, 1].max()


@pytest.mark.parametrize("solver", ["rti", "lmpc"])
def test_a_disc_moving_across_the_path_is_avoided(solver):
    """Centre moving at 5 cm/s across the path: the MPCs see where it will be along their horizon."""
    from experiments.metrics import compute_metrics

    p = REF.sample([8.0])[0, :2]
    moving = CircleObstacle(center=lambda t: (p[0] + 0.02, p[1] - 0.05 * (t - 8.0)), radius=0.04, robot_radius=0.04)
    static_at_8s = CircleObstacle(center=(p[0] + 0.02, p[1]), radius=0.04, robot_radius=0.04)
    config = MPCConfig(constraints=(moving,))
    ctrl = LinearMPC(MODEL, REF, config) if solver == "lmpc" else NonlinearMPC(MODEL, REF, config, solver=solver)
    record = run_closed_loop(ctrl, MODEL, REF, 450, DT, plant_method="rk4", plant_steps=4)
    metrics = compute_metrics(record)
    assert metrics.collisions == 0 and metrics.failures == 0 and metrics.min_clearance_m > -1e-5
    # the reference itself runs into the moving disc, and the robot avoided it where it was, not where it is at 8 s
    assert moving.clearance(record.reference_positions, record.t).min() < -0.03
    assert metrics.max_position_error_m > 0.03
    assert not np.allclose(moving.clearance(record.positions, record.t),
                           static_at_8s.clearance(record.positions, record.t))


@pytest.mark.parametrize("solver", ["ipopt", "rti", "lmpc"])
def test_an_input_constraint_bounds_the_input_that_is_applied(solver):
    """u_r <= cap as a PathConstraint: the rows started at stage 1, so the applied u_0 was twice the cap."""
    from experiments.runner import start_state

    x = start_state(MODEL, REF, (0.01, -0.01, 0.05))
    free = NonlinearMPC(MODEL, REF, MPCConfig(torque_limit=np.inf), solver="ipopt").step(x, 0.0)
    cap = 0.5 * free.u[0]
    config = MPCConfig(torque_limit=np.inf, constraints=(PathConstraint(lambda x, u, t: u[0] - cap),))
    ctrl = LinearMPC(MODEL, REF, config) if solver == "lmpc" else NonlinearMPC(MODEL, REF, config, solver=solver)
    result = ctrl.step(x, 0.0)
    assert result.status.ok
    assert result.u[0] <= cap * (1 + 1e-4) and result.u_pred[:, 0].max() <= cap * (1 + 1e-4)
    assert result.u[0] >= cap * (1 - 1e-3)  # the bound is active on the applied input


def test_a_scenario_file_does_not_double_its_obstacles(tmp_path):
    """An [x.mpc] table stored the obstacles in the config, and mpc_config() added them again."""
    from experiments.scenario_files import load_scenarios

    path = tmp_path / "obs.toml"
    path.write_text('[a]\nbase = "obstacle"\n[a.mpc]\nhorizon = 10\n\n[b]\nbase = "a"\nobstacles = []\n')
    scenarios = load_scenarios(path)
    assert len(scenarios["a"].mpc_config().constraints) == 1 and scenarios["a"].mpc_config().horizon == 10
    assert scenarios["b"].mpc_config().constraints == () and scenarios["b"].mpc_config().horizon == 10


def test_the_obstacle_window_is_one_window_per_pass():
    """A wall the reference touches twice: the samples between the two passes are scored, not excluded."""
    from experiments.metrics import OBSTACLE_RECOVERY, obstacle_window

    wall = HalfPlane(normal=(0.0, 1.0), offset=1.58)
    record = run_closed_loop(NonlinearMPC(MODEL, REF, MPCConfig(constraints=(wall,)), solver="rti"), MODEL, REF,
                             int(30.0 / DT), DT, plant_method="rk4", plant_steps=2)
    window = obstacle_window(record)
    edges = np.flatnonzero(np.diff(window.astype(int)))
    assert edges.size == 4  # two passes (the figure-eight's two tops), two windows
    between = record.t[edges[1] + 1:edges[2] + 1]
    assert between.size > 0 and between[-1] - between[0] > OBSTACLE_RECOVERY


@pytest.mark.parametrize("solver", ["ipopt", "rti", "rti-prepared", "lmpc"])
def test_a_constraint_that_is_not_finite_fails_the_step(solver):
    """h = sqrt(v - 10) is NaN everywhere: the RTI reported SOLVED ("inequalities inactive"; its largest-violation
    check skipped the NaN row), the constraint silently ignored. Every solver must fail the step."""
    from experiments.runner import start_state

    config = MPCConfig(constraints=(PathConstraint(lambda x, u, t: ca.sqrt(x[3] - 10.0), name="nan"),))
    if solver == "lmpc":
        ctrl = LinearMPC(MODEL, REF, config)
    else:
        ctrl = NonlinearMPC(MODEL, REF, config, solver=solver.split("-")[0])
    x = start_state(MODEL, REF)
    if solver == "rti-prepared":  # the prepared path: preparation, then the sweep with its gains
        ctrl.step(x, 0.0)
        ctrl.prepare(DT)
        result = ctrl.step(x, DT)
    else:
        result = ctrl.step(x, 0.0)
    assert not result.status.ok, result.message
    assert np.all(np.isfinite(result.u))  # the fallback input


def test_soft_state_bounds_are_the_tighter_of_the_config_and_the_robot_on_the_robots_states():
    from models import car_like
    from mpc.constraints import soft_state_bounds

    car = car_like()  # its own bound: the steering angle delta (index 3) within +-max_steer
    n, steer = car.nx, car.state_labels.index("delta")
    lower, upper = np.full(n, -np.inf), np.full(n, np.inf)
    lower[steer], upper[steer], upper[0] = -2.0, 0.1, 5.0  # looser below, tighter above; a bound on x
    lo, hi, idx = soft_state_bounds(car, MPCConfig(state_lower=lower, state_upper=upper), n + 2)
    assert lo.shape == hi.shape == (n + 2,) and np.all(np.isinf(lo[n:])) and np.all(np.isinf(hi[n:]))
    assert lo[steer] == car.state_lower[steer] and hi[steer] == 0.1 and hi[0] == 5.0
    assert idx == [0, steer]
    lower[steer], upper[steer] = 0.7, 0.8  # feasible alone, beyond the robot's max_steer
    with pytest.raises(ValueError, match="leave no feasible state"):
        soft_state_bounds(car, MPCConfig(state_lower=lower, state_upper=upper), n)


def test_rti_beside_many_small_discs_solves_each_step_without_running_to_its_iteration_cap():
    """Issue 25 item 4: ten 1 cm discs 2 cm beside the path (every 0.1 s) and a robot radius of 1.5 cm, so the
    reference itself runs 5 mm inside them. hpipm on that QP stopped only at its iteration cap (its default
    complementarity tolerance was out of reach at the soft rows' scale), its iterates degraded meanwhile, and
    the first step failed the KKT check (dual residual 6e2) after 1000 iterations. Now every step solves, also
    with the cap at 40 iterations (each step's QP bounded by that count), the robot stays out of the discs
    (to 0.1 mm, the linearisation's) and a QP cut off too early is a reported failure."""
    from experiments.obstacles import disc_beside_the_path
    from experiments.runner import start_state
    from experiments.scenarios import OFFSET
    from models import Plant

    model, reference = diff_drive(), figure_eight()
    discs = tuple(disc_beside_the_path(reference, t, 0.02, 0.01, 0.015) for t in 0.1 * np.arange(1, 11))
    config = MPCConfig(horizon=20, constraints=discs)
    x0 = start_state(model, reference, OFFSET)
    default = NonlinearMPC(model, reference, config, solver="rti")
    assert default.backend.qp_solver == "hpipm"  # (daqp, dense, took seconds per step on this QP)
    for options in ({}, {"max_qp_iter": 40}):
        ctrl = NonlinearMPC(model, reference, config, solver="rti", options=options)
        plant, x, positions = Plant(model, 0.033, "rk4"), x0, []
        for k in range(30):
            result = ctrl.step(x, k * 0.033)
            assert result.status is Status.SOLVED, (options, k, result.message)
            x = plant.step(x, result.u)
            positions.append(x[:2])
        times = 0.033 * np.arange(1, 31)
        clearance = np.min([d.clearance(np.array(positions), times) for d in discs])
        assert clearance > -1e-4, (options, clearance)
        assert ctrl.failures == 0
    cut = NonlinearMPC(model, reference, config, solver="rti", options={"max_qp_iter": 2})
    result = cut.step(x0, 0.0)
    assert result.status is Status.FAILED_FALLBACK and "QP KKT residuals" in result.message and cut.failures == 1
