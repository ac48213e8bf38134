"""The path-following MPC (MPCC): its errors against closed forms on a straight aisle, a closed loop on a short
route against the time-optimal duration of the same limit, the RTI against IPOPT, and bad input."""

from dataclasses import replace

import numpy as np
import pytest

from experiments.compare import run_comparison
from experiments.metrics import compute_metrics
from experiments.scenarios import SCENARIOS, Scenario, run_scenario
from models import diff_drive, figure_eight, path_from_waypoints, time_optimal
from models.path_projection import project_on_path
from mpc import MPCConfig
from mpc.path_following import PathFollowingMPC
from mpc.registry import ControllerSpec, make_controller

LIMIT = 5e-3
CONFIG = MPCConfig(torque_limit=LIMIT)


@pytest.fixture(scope="module")
def route():
    path = path_from_waypoints([(0.0, 0.0), (0.8, 0.0), (0.8, 0.6)], smoothing=0.1, name="short")
    return time_optimal(path, diff_drive(), torque_limit=LIMIT)  # the full limit: the optimum to compare with


@pytest.fixture(scope="module")
def rti(route):
    return PathFollowingMPC(diff_drive(), route, CONFIG, solver="rti")


@pytest.fixture(scope="module")
def scenario(route):
    return Scenario("short_follow", route=route.path, torque_limit=LIMIT, initial_offset=(0.02, -0.02, 0.1),
                    duration=round(1.1 * route.report.optimal_duration, 2), path_following=True)


def test_contouring_and_lag_errors_on_the_straight_aisle_are_the_offsets(rti):
    model = diff_drive()
    for x, y, s in ((0.3, 0.01, 0.3), (0.3, -0.02, 0.25), (0.1, 0.0, 0.15)):
        state = np.asarray(model.state_from_output([x, y, 0.0, 0.1, 0.0])).ravel()
        contour, lag = rti.errors(state, s)
        assert contour == pytest.approx(y, abs=1e-9) and lag == pytest.approx(x - s, abs=1e-9)


def test_follows_the_route_near_its_time_optimal_duration_within_the_limits(route, rti, scenario):
    record = run_scenario(scenario, rti)
    metrics = compute_metrics(record, settle_time=1.0)
    optimum = route.report.optimal_duration  # time_optimal at the same (full) limit: a second method
    # (the start is 2 cm ahead along the path, and the lap ends 5 mm before the end: a little below the optimum)
    assert 0.9 * optimum <= metrics.lap_time_s <= 1.10 * optimum
    assert metrics.contour_error_max_m <= 5e-3
    assert metrics.failures == 0 and metrics.bound_violations == 0
    assert metrics.max_abs_torque_nm <= LIMIT * (1 + 1e-9)
    assert np.abs(record.u_command).max(axis=0).max() == pytest.approx(LIMIT, rel=1e-6)  # it uses the limit


def test_rti_and_ipopt_drive_the_same_closed_loop(route, scenario):
    """The same problem (the path's table by cubic B-splines for both): one QP per step against full solves."""
    rti = PathFollowingMPC(diff_drive(), route, CONFIG, solver="rti", options={"path_table": "bspline"})
    ipopt = PathFollowingMPC(diff_drive(), route, CONFIG, solver="ipopt")
    short = replace(scenario, duration=0.7, initial_offset=(0.0, 0.0, 0.0))  # from rest on the path
    a, b = (run_scenario(short, c) for c in (rti, ipopt))
    assert a.failures == b.failures == 0
    # across the path and along it they agree to a fraction of the distance driven
    across_a, across_b = (project_on_path(route.path, r.positions) for r in (a, b))
    assert np.abs(across_a.signed - across_b.signed).max() < 3e-4
    travelled = across_b.s[-1] - across_b.s[0]
    assert np.abs(across_a.s - across_b.s).max() < 0.01 * travelled


def test_the_progress_starts_at_the_projection_and_follows_the_plan(rti):
    model = diff_drive()
    state = np.asarray(model.state_from_output([0.2, 0.015, 0.0, 0.0, 0.0])).ravel()
    rti.reset()
    assert rti.progress is None
    first = rti.step(state, 0.0)
    assert first.u.shape == (2,) and first.x_pred.shape == (CONFIG.horizon + 1, model.nx)
    assert rti.progress[0] == pytest.approx(0.2, abs=2e-3)  # the projection, moved by at most one sample
    previous = rti.progress.copy()
    rti.step(state, CONFIG.dt)
    assert rti.progress[0] >= previous[0] - 1e-9  # not backwards
    rti.reset()


def test_the_compare_runs_path_following_only_where_the_scenario_asks_for_it():
    runs = run_comparison([SCENARIOS["offset"]], ["mpcc", "open_loop"], duration=0.1)
    assert [r.record.controller for r in runs] == ["open_loop"]
    assert ControllerSpec("mpcc").follows_path and not ControllerSpec("nmpc").follows_path


def test_bad_input_is_refused(route):
    model = diff_drive()
    with pytest.raises(TypeError, match="path must be a models.Path or a models.PathReference"):
        PathFollowingMPC(model, figure_eight(), CONFIG)
    with pytest.raises(ValueError, match=r"solver='fatrop': expected one of \('rti', 'ipopt'\)"):
        PathFollowingMPC(model, route, CONFIG, solver="fatrop")
    with pytest.raises(ValueError, match="speed must be a positive speed"):
        PathFollowingMPC(model, route, CONFIG, speed=-0.1)
    with pytest.raises(ValueError, match="option 'speed_fraction' must be in"):
        PathFollowingMPC(model, route, CONFIG, options={"speed_fraction": 1.5})
    with pytest.raises(ValueError, match="unknown option"):
        PathFollowingMPC(model, route, CONFIG, options={"contour_wieght": 1.0})
    with pytest.raises(ValueError, match="path following needs finite torque limits"):
        PathFollowingMPC(model, route, MPCConfig(torque_limit=np.inf))
    for drive in ({"input_delay": 0.066}, {"actuator_time_constant": 0.066}, {"torque_rate_limit": 0.02}):
        with pytest.raises(ValueError, match=f"does not model the drive yet: MPCConfig.{next(iter(drive))}"):
            PathFollowingMPC(model, route, replace(CONFIG, **drive))
    with pytest.raises(ValueError, match="mpcc follows a path: its reference must be a models.PathReference"):
        make_controller("mpcc", model, figure_eight(), CONFIG)


def test_the_path_table_carries_the_speed_target_in_its_one_lookup(route, rti):
    """The speed target is a column of the path table (one lookup per stage): at the table's grid points it is
    the speed target itself, between them within its linear interpolation, and the other columns do not move."""
    from mpc.path_problem import PATH_TABLE_OVERHANG, PATH_TABLE_STEP, path_table

    path, target = route.path, rti.speed_target
    plain, merged = path_table(path, diff_drive()), path_table(path, diff_drive(), speed_target=target)
    lo, hi = -PATH_TABLE_OVERHANG, path.length + PATH_TABLE_OVERHANG  # (the table's grid on an open path)
    grid = np.linspace(lo, hi, int(np.ceil((hi - lo) / PATH_TABLE_STEP)) + 1)
    on = grid[::37]
    between = 0.5 * (grid[:-1] + grid[1:])[::37]
    v = np.asarray(target.map(on.size)(on.reshape(1, -1))).ravel()
    assert np.abs(np.asarray(merged.map(on.size)(on.reshape(1, -1))[6]).ravel() - v).max() < 1e-12
    v_mid = np.asarray(merged.map(between.size)(between.reshape(1, -1))[6]).ravel()
    v_ends = [np.asarray(target.map(between.size)(ends[::37].reshape(1, -1))).ravel() for ends in (grid[:-1], grid[1:])]
    assert np.abs(v_mid - 0.5 * (v_ends[0] + v_ends[1])).max() < 1e-9
    for k in range(6):
        a = np.asarray(plain.map(between.size)(between.reshape(1, -1))[k])
        b = np.asarray(merged.map(between.size)(between.reshape(1, -1))[k])
        assert np.abs(a - b).max() == 0.0


def test_the_car_follows_the_race_loop_near_its_least_time_and_its_sparse_qps_solve():
    """car_route_follow (the full limits, offset start): the soft steering bound's rows keep the input-condensed
    QP out, so the steps whose active set does not settle go to the sparse QP, condensed onto the inputs and
    slacks with its path rows (DAQP; before, the sparse solver hpipm, slack penalty 1e6, run to its default
    complementarity 1e-8, out of reach at that scale, returned degraded iterates on 4 steps before main's
    8a6d027: failures); they solve, the lap within 10 % of the least time at the same limits, the contouring
    error within 5 mm, the steering within its bound."""
    scenario = SCENARIOS["car_route_follow"]
    reference, model = scenario.path(), scenario.controller_model()
    controller = ControllerSpec("mpcc", "rti").build(model, reference, scenario.mpc_config())
    messages, step = [], controller.step

    def recorded(x, t, disturbance=None):
        result = step(x, t, disturbance)
        messages.append(result.message)
        return result

    controller.step = recorded
    record = run_scenario(scenario, controller)
    metrics = compute_metrics(record)
    assert sum("sparse QP condensed" in m for m in messages) >= 2  # the sparse QP ran (the path that failed)
    assert metrics.failures == 0 and metrics.bound_violations == 0
    optimum = reference.report.optimal_duration  # time_optimal at the same limits (tests/models: second method)
    assert 0.95 * optimum <= metrics.lap_time_s <= 1.10 * optimum
    assert metrics.contour_error_max_m <= 5e-3
    steering = record.state[:, model.state_labels.index("delta")]
    assert np.abs(steering).max() <= model.max_steer


def test_the_rtis_structured_stage_dynamics_give_the_dense_ones_numbers(route, scenario):
    """The RTI reads the stage dynamics from its gains vector with the gap Jacobian's sparsity and constants
    (RiccatiAlgebra(structured=True)): on the MPCC's QP (its progress rows [1 dt; 0 1] constant) the forward
    sweep and the condensed QP equal the dense algebra's, with fewer instructions."""
    import casadi as ca

    from mpc.backends.rti import RiccatiAlgebra

    controller = PathFollowingMPC(diff_drive(), route, CONFIG, solver="rti")
    offset = np.asarray(diff_drive().state_from_output([0.02, -0.02, 0.1, 0.0, 0.0])).ravel()
    for k in range(3):  # a warm plan to linearise at
        controller.step(offset, k * CONFIG.dt)
    backend = controller.backend
    w_prev, t = backend._w_prev, 3 * CONFIG.dt
    prepared = backend._prep(w_prev, t, 0.0, backend.previous_reference(t))
    w_lin, H, q, _, _, _, _, gains, _ = (np.asarray(v).copy() for v in prepared)
    ms = backend.transcription
    G, x0, wl = ca.SX.sym("G", gains.size), ca.SX.sym("x", ms.layout.nx), ca.SX.sym("w", ms.layout.nw)
    Hs, qs = ca.SX.sym("H", backend._prep.f.sparsity_out(1)), ca.SX.sym("q", ms.layout.nw)
    x_meas = w_lin[:ms.layout.nx] + 1e-3
    outputs, sizes = [], []
    for structured in (False, True):
        algebra = RiccatiAlgebra(ms, controller.problem.s_bound, structured=structured)
        dw, _ = algebra.forward(G, x0, wl)
        Hc, gc, _, _ = algebra.condensed_qp(G, Hs, qs, x0, wl)
        f = ca.Function("f", [G, x0, wl, Hs, qs], [dw, Hc, gc])
        sizes.append(f.n_instructions())
        outputs.append([np.asarray(v) for v in f(gains, x_meas, w_lin, ca.DM(Hs.sparsity(), H), q)])
    for dense, structured in zip(*outputs):
        np.testing.assert_allclose(structured, dense, rtol=0, atol=1e-12 * max(1.0, np.abs(dense).max()))
    assert np.abs(outputs[0][0]).max() > 1e-6  # a step that moves
    assert sizes[1] < 0.6 * sizes[0]


def test_the_table_rows_and_their_slope_equal_the_interpolation_and_the_differentiated_residual(route, rti):
    """path_table_rows' row is linear between grid points (at a midpoint the mean of the ends) and its row_s a
    central difference; the residual written in the rows, at
    the looked-up rows, is the transcription's r, and the chain rule through the rows with their given Jacobian
    (what the RTI builds) equals CasADi's Jacobian of r through the lookup."""
    import casadi as ca

    from mpc.path_problem import path_table_rows
    from mpc.transcription import MultipleShooting

    path, model = route.path, diff_drive()
    rows = path_table_rows(path, model)

    def lookup(at: np.ndarray) -> list:
        return rows.map(at.size)(at.reshape(1, -1))

    s = np.linspace(0.01, path.length - 0.01, 97) + 0.37e-3  # between grid points
    value, slope = (np.asarray(v) for v in lookup(s))
    from mpc.path_problem import PATH_TABLE_OVERHANG, PATH_TABLE_STEP
    lo, hi = -PATH_TABLE_OVERHANG, path.length + PATH_TABLE_OVERHANG  # (the table's grid on an open path)
    grid = np.linspace(lo, hi, int(np.ceil((hi - lo) / PATH_TABLE_STEP)) + 1)[1000:-1000:41]
    step = (hi - lo) / (int(np.ceil((hi - lo) / PATH_TABLE_STEP)))
    at = [np.asarray(lookup(g)[0]) for g in (grid, grid + 0.5 * step, grid + step)]
    assert np.abs(at[1] - 0.5 * (at[0] + at[2])).max() < 1e-12 * max(1.0, np.abs(at[1]).max())
    h = 1e-7
    up, down = (np.asarray(lookup(s + d)[0]) for d in (h, -h))
    assert np.abs(slope - (up - down) / (2 * h)).max() < 1e-5 * max(1.0, np.abs(slope).max())
    ms = MultipleShooting(rti.problem)
    r_rows = ca.substitute(ms.r_rows, ms.rows, ms.row_values)
    chain = ca.substitute(ca.jacobian(ms.r_rows, ms.w) + ca.mtimes(ca.jacobian(ms.r_rows, ms.rows), ms.row_jacobian),
                          ms.rows, ms.row_values)
    check = ca.Function("check", [ms.w, ms.p], [ms.r, r_rows, ca.jacobian(ms.r, ms.w), chain])
    rng = np.random.default_rng(3)
    w0 = 0.1 * rng.standard_normal(ms.layout.nw)
    w0[ms.xi[:, rti.problem.progress_index]] = np.linspace(0.3, 0.6, ms.layout.N + 1)  # s along the route
    r, r2, J, J2 = (np.asarray(ca.densify(v)) for v in check(w0, np.zeros(ms.p.shape[0])))
    assert np.abs(r - r2).max() < 1e-12
    assert np.abs(J - J2).max() < 1e-9 * max(1.0, np.abs(J).max())
