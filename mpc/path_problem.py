"""The path-following (MPCC) problem: the progress along the path as a virtual state, for the shared backends.

:class:`PathFollowingProblem` has the interface of :class:`mpc.problem.TrackingProblem`
(sizes, discrete map, residuals, bounds, constraints), so the multiple
shooting (:mod:`mpc.transcription`), the real-time iteration with its Riccati
and active-set passes (:mod:`mpc.backends.rti`) and the NLP solvers
(:mod:`mpc.backends.nlp`) solve it unchanged. Its sizes are the robot's plus
the progress:

- state z = [x; s; v_s]: the robot's state, the progress s along the path
  (arc length, m) and its speed v_s = s' (m/s);
- input [u; a_s]: the robot's torques and the progress acceleration
  a_s = s'' (hard bounds |a_s| <= ``progress_accel_limit``);
- dynamics: x+ = F(x, u) (the robot's discrete map) and the exact double
  integrator s+ = s + dt v_s + dt^2 a_s / 2, v_s+ = v_s + dt a_s;
- the point the robot should be at is the path's at s, driven with s' = v_s
  and s'' = a_s: its output state x_p(s, v_s) and inverse-dynamics torques
  u_p(s, v_s, a_s), tabulated along s (:func:`path_table`: the flatness map
  and the inverse model, affine in s'' and v_s^2 for these robots). The
  reference thus moves with the plan, not with the clock, and the RTI
  linearises it with everything else;
- cost, as least squares (so the Gauss-Newton Hessian is exact for it): the
  output point's position error split into the contouring error e_c (across
  the path, weight ``contour_weight``) and the lag error e_l (along it,
  ``lag_weight``), the other output states' errors (the heading's wrapped)
  with the diagonal of Q, u - u_p with R, the speed error v_s - v*(s) with
  ``speed_weight`` and a_s with ``accel_weight``; the terminal stage's state
  terms ``terminal_factor`` times heavier;
- v*(s) is the speed target: the speed profile of a timing of the path (the
  time-optimal one at the controller's limits by default: as fast as the
  limits allow), optionally capped; from the start of an open path up to where
  the profile first reaches ``start_speed`` it is at least that (the profile
  rises as sqrt(s) from rest, and s' = v*(s) would let the robot stand still).

The torque limits are hard, the robot's state limits and the configured
constraints soft, as in the tracking problem.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from models.integrate import discrete_map
from models.path import Path
from models.path_dynamics import speed_proportional_states, torque_coefficients
from models.robot import Robot, check_controlled

from .actuation import ActuatorModel
from .config import MPCConfig
from .constraints import WheelSpeedLimit, soft_state_bounds, stacked

#: Spacing in m of the table of the path's derivatives (:func:`path_table`).
PATH_TABLE_STEP = 1e-3
#: How far in m beyond an open path's ends its table reaches.
PATH_TABLE_OVERHANG = 0.5


def speed_target_function(path: Path, s_grid: np.ndarray, speeds: np.ndarray, cap: float | None,
                          start_speed: float, method: str = "linear") -> ca.Function:
    """``s -> v*(s)``: ``speeds`` on ``s_grid`` resampled every 2 mm and interpolated (``method``, as in
    :func:`path_table`; periodic on a closed path, held beyond an open one's ends), capped at ``cap``, at least
    ``start_speed`` on an open path from its start up to where the profile first reaches that speed."""
    s = ca.SX.sym("s")
    L = path.length
    grid = np.linspace(s_grid[0], s_grid[-1], max(int((s_grid[-1] - s_grid[0]) / 2e-3), 2) + 1)  # uniform 2 mm
    table = ca.interpolant("speed_profile", method, [grid], np.interp(grid, s_grid, speeds))
    arg = s - L * ca.floor(s / L) if path.closed else ca.fmin(ca.fmax(s, 0.0), L)
    v = table(arg)
    if cap is not None:
        v = ca.fmin(v, cap)
    if not path.closed:  # the floor from the start up to where the profile first reaches it
        above = np.flatnonzero(np.asarray(speeds) >= start_speed)
        reach = float(s_grid[above[0]]) if above.size else 0.5 * L
        v = ca.if_else(s < min(reach, 0.5 * L), ca.fmax(v, start_speed), v)
    return ca.Function("speed_target", [s], [v], ["s"], ["v"])


class PathFollowingProblem:
    """Discretisation, cost and constraints of the path-following MPC (see the module docstring).

    Parameters
    ----------
    model : Robot
    path : Path
    config : MPCConfig
        Resolved against the model; its torque limits must be finite.
    speed_target : casadi.Function
        ``s -> v*(s)`` (:func:`speed_target_function`).
    contour_weight, lag_weight, speed_weight, accel_weight, terminal_factor : float
    progress_accel_limit : float
        Bound on |a_s| in m/s^2.
    table_method : {"linear", "bspline"}
        Interpolation of the path's table (:func:`path_table`).

    Attributes
    ----------
    nx, nu : int
        Sizes of the augmented problem (the robot's + 2, + 1).
    robot_nx, robot_nu : int
        The robot's.
    progress_index : int
        The progress s's place in the state.
    table_rows : casadi.Function or None
        ``s -> (row, row_s)`` (:func:`path_table_rows`) with the linear table, else None; with it
        ``stage_residual_rows`` ``(x, s, row) -> r`` and ``terminal_residual_rows`` ``(x, row) -> r`` are the
        residuals with the row an input (``stage_residual`` and the terminal residual are them at the row of s).
    """

    def __init__(self, model: Robot, path: Path, config: MPCConfig, speed_target: ca.Function,
                 contour_weight: float, lag_weight: float, speed_weight: float, accel_weight: float,
                 terminal_factor: float, progress_accel_limit: float, table_method: str = "linear") -> None:
        model = check_controlled(model)
        if not isinstance(path, Path):
            raise TypeError(f"path must be a models.Path; got {type(path).__name__}")
        config = config.resolved(model)
        limit = np.asarray(config.torque_limit, dtype=float)
        if not np.all(np.isfinite(limit)):
            raise ValueError(f"path following needs finite torque limits (MPCConfig.torque_limit); got {limit}")
        drive = [name for name, on in (("input_delay", config.input_delay > 0),
                                       ("actuator_time_constant", config.actuator_time_constant is not None),
                                       ("torque_rate_limit", config.torque_rate_limit is not None)) if on]
        if drive:
            raise ValueError(f"path following does not model the drive yet: MPCConfig.{', '.join(drive)} must be "
                             "unset (the tracking MPCs take it)")
        self.model, self.path, self.config = model, path, config
        #: The drive of the prediction model: none (refused above), so the skeleton and the RTI take the plain path.
        self.actuator = ActuatorModel(model, config, np.asarray(limit, dtype=float))
        self.reference = None
        n, m = self.robot_nx, self.robot_nu = model.nx, model.nu
        nx, nu = self.nx, self.nu = n + 2, m + 1
        self.nx_robot = nx  # the state a step of the skeleton takes: the robot's and the progress (no drive states)
        self.n_rate_rows = 0  # no torque-rate rows (the drive is refused above)
        N, dt = config.horizon, config.dt
        self.angle_indices = np.zeros(0, dtype=int)  # the heading is aligned by the controller (its plan's branch)
        F_robot = discrete_map(model, dt, config.integrator, config.integrator_steps)
        z, w = ca.SX.sym("z", nx), ca.SX.sym("u", nu)
        x, s, v = z[:n], z[n], z[n + 1]
        a = w[m]
        z_next = ca.vertcat(F_robot(x, w[:m]), s + dt * v + 0.5 * dt**2 * a, v + dt * a)
        self.F = ca.Function("F", [z, w], [z_next], ["x", "u"], ["x_next"])
        self.jacobians = ca.Function("jacobians", [z, w], [ca.jacobian(z_next, z), ca.jacobian(z_next, w)],
                                     ["x", "u"], ["A", "B"])
        self.torque_limit = np.r_[limit, progress_accel_limit]
        self.u_scale = self.torque_limit.copy()
        self.s_bound = np.ones(nu)
        self.bounded_inputs = True

        # The robot on the path at (s, v_s, a_s): output state and inverse-dynamics torques.
        # one lookup per stage for the path and the speed target (each lookup and its derivative is a call
        # of about 1 us inside the step's Function: the speed target's own table doubled them). With the linear
        # table the stage's terms are written in a symbol of the table's row, and the row is that of
        # ``table_rows`` at s: the RTI gives their Jacobian the row's slope (mpc.transcription.MultipleShooting),
        # so that the lookup is not differentiated.
        self.progress_index = n
        self.table_rows: ca.Function | None = None
        if table_method == "linear":
            self.table_rows = path_table_rows(path, model, speed_target=speed_target)
            row = ca.SX.sym("row", self.table_rows.numel_out(0))
            g0, g1, A, B, C, D, v_target = _row_parts(row, model, True)
        else:
            g0, g1, A, B, C, D, v_target = path_table(path, model, method=table_method, speed_target=speed_target)(s)
        out_p = g0 + g1 * v
        torque_p = A * a + B * v**2 + C * v + D
        out = model.output_from_state(x)
        error = out - out_p
        h = model.heading_index
        i, j = model.position_indices
        theta = out_p[h]
        lag = ca.cos(theta) * error[i] + ca.sin(theta) * error[j]
        contour = -ca.sin(theta) * error[i] + ca.cos(theta) * error[j]
        q_diag = np.clip(np.diag(np.asarray(config.Q)), 0.0, None)
        rest = [k for k in range(n) if k not in (i, j) and q_diag[k] > 0]  # (rows of zero weight left out)
        # the heading's error as 2 sin(e / 2): e near 0, its square 2 pi periodic (no branch to align)
        rest_errors = ca.vertcat(*[2 * ca.sin(0.5 * error[k]) if k == h else error[k] for k in rest])
        state_terms = ca.vertcat(math.sqrt(contour_weight) * contour, math.sqrt(lag_weight) * lag,
                                 ca.DM(np.sqrt(q_diag[rest])) * rest_errors,
                                 math.sqrt(speed_weight) * (v - v_target))
        R_half = _sqrt_psd(np.asarray(config.R))
        scaled = ca.SX.sym("s", nu)  # scaled inputs (the transcription's decision variables)
        u_full = ca.DM(self.u_scale) * scaled
        stage = ca.vertcat(state_terms, ca.mtimes(R_half, u_full[:m] - torque_p),
                           math.sqrt(accel_weight) * scaled[m])
        stage = ca.substitute(stage, w, u_full)
        x_ref, u_ff = ca.SX.sym("x_ref", nx), ca.SX.sym("u_ff", nu)  # unused: the reference moves with the plan
        terminal = ca.substitute(state_terms, w, ca.SX.zeros(nu)) * math.sqrt(terminal_factor)
        contouring = ca.vertcat(contour, lag)
        if self.table_rows is not None:
            # the stage's and the terminal residual with the row an input
            self.stage_residual_rows = ca.Function("stage_residual_rows", [z, scaled, row], [stage],
                                                   ["x", "s", "row"], ["r"])
            self.terminal_residual_rows = ca.Function("terminal_residual_rows", [z, row], [terminal],
                                                      ["x", "row"], ["r"])
            stage, terminal, contouring = ca.substitute([stage, terminal, contouring], [row],
                                                        [self.table_rows(s)[0]])
        self.stage_residual = ca.Function("stage_residual", [z, scaled, x_ref, u_ff], [stage],
                                          ["x", "s", "x_ref", "u_ff"], ["r"])
        self._terminal = ca.Function("terminal_residual", [z], [terminal])
        self.contouring = ca.Function("contouring", [z], [contouring], ["x"], ["e"])

        t = ca.SX.sym("t")
        self.horizon_reference = ca.Function("horizon_reference", [t], [ca.SX.zeros(nx, N + 1), ca.SX.zeros(nu, N)],
                                             ["t"], ["X_ref", "U_ff"])
        X_prev, U_prev = ca.SX.sym("X_prev", nx, N + 1), ca.SX.sym("U_prev", nu, N)
        self.next_horizon_reference = ca.Function("next_horizon_reference", [t, X_prev, U_prev],
                                                  [ca.SX.zeros(nx, N + 1), ca.SX.zeros(nu, N)],
                                                  ["t", "X_prev", "U_prev"], ["X_ref", "U_ff"])

        # Bounds and constraints: the robot's and the configuration's, on the robot's part of the state.
        self.soft_lower, self.soft_upper, self.soft_indices = soft_state_bounds(model, config, nx)
        self.wheel_matrix = None
        if model.wheel_speeds is not None:
            W = np.asarray(ca.Function("W", [x], [ca.jacobian(model.wheel_speeds(x), x)])(np.zeros(n)))
            self.wheel_matrix = np.hstack([W, np.zeros((W.shape[0], 2))])
        wheel_limit = (WheelSpeedLimit(config.wheel_speed_limit),) if math.isfinite(config.wheel_speed_limit) else ()
        rows, self.n_constraints = stacked((*config.constraints, *wheel_limit), model)
        self.path_constraints = None
        self.input_rows = np.zeros(0, dtype=int)
        if rows is not None:
            hz = rows(x, w[:m], t)
            self.path_constraints = ca.Function("path_constraints", [z, w, t], [hz], ["x", "u", "t"], ["h"])
            self.input_rows = np.array([k for k in range(hz.numel()) if ca.depends_on(hz[k], w)], dtype=int)

    def terminal_residual(self, x: ca.SX, x_ref: ca.SX, t_end: ca.SX) -> ca.SX:
        """Residual of the terminal stage (its state terms, ``terminal_factor`` times heavier)."""
        return self._terminal(x)

    def align_angles(self, x: np.ndarray, reference_angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """No angle is aligned here (the controller aligns the heading to its plan's branch)."""
        return x.copy(), np.zeros(0)

    def branch_shift(self, reference_angles: ca.SX, angles: ca.SX) -> ca.SX:
        """No angle states: a zero shift."""
        return ca.SX.zeros(self.nx)


def path_table(path: Path, model: Robot, step: float = PATH_TABLE_STEP, method: str = "linear",
               speed_target: ca.Function | None = None) -> ca.Function:
    """``s -> (g0, g1, A, B, C, D)``: the robot on the path at progress s, tabulated every ``step`` m and
    interpolated (``method``: "linear", or CasADi's "bspline", cubic and smooth for an NLP solver's Hessian; one
    lookup per stage instead of the B-spline's derivatives, the flatness map and the inverse model in every
    stage of the QP).

    The output state at s' = v (s'' = 0) is g0(s) + g1(s) v (the pose and e.g. a car's steering angle are
    geometric, the speeds proportional to v; :func:`models.path_dynamics.speed_proportional_states`), its heading
    unwrapped along the table; the torques are A(s) s'' + B(s) v^2 + C(s) v + D(s)
    (:func:`models.path_dynamics.torque_coefficients`, which checks that form). A closed path's s is taken
    modulo its length, an open one's held within PATH_TABLE_OVERHANG of its ends (the path continues along
    its end tangents). The position's interpolation error is below step^2 |p''| / 8 (6e-7 m on corners of
    0.15 m radius at 1 mm). With ``speed_target`` (``s -> v*(s)``) its values on the grid are a last column and
    a last output ``v_target``: one lookup for both. The linear table is :func:`path_table_rows`' row.
    """
    if method == "linear":
        rows = path_table_rows(path, model, step, speed_target)
        s = ca.SX.sym("s")
        return _split_row(rows(s)[0], s, model, speed_target is not None)
    lo, hi, grid, table = _tabulate(path, model, step, speed_target)
    # per sample, outputs fastest; the uniform grid looked up by bisection (faster than the default here)
    lookup = ca.interpolant("path_table", method, [grid], table.ravel(), {"lookup_mode": ["binary"]})
    s = ca.SX.sym("s")
    return _split_row(lookup(_table_argument(path, s, lo, hi)), s, model, speed_target is not None)


def path_table_rows(path: Path, model: Robot, step: float = PATH_TABLE_STEP,
                    speed_target: ca.Function | None = None) -> ca.Function:
    """``s -> (row, row_s)``: :func:`path_table`'s linear table, its outputs stacked in one row, and the row's
    derivative in s, from one lookup.

    The row is the linear interpolation written out, row_k + slope_k (s - s_k), with the sample k = floor((s -
    s_0) / step) and (row_k, slope_k) looked up at the integer k: its derivative is slope_k times that of the
    table's argument (1 on the path, 0 where an open path's table is held), with no derivative of the lookup.
    (CasADi's Jacobian of an interpolant of s calls the interpolant's forward derivative once per colour of its
    columns; the RTI gets the rows' Jacobian from ``row_s`` instead, :class:`mpc.transcription.MultipleShooting`.)
    """
    lo, hi, grid, table = _tabulate(path, model, step, speed_target)
    spacing = np.diff(grid)
    slopes = np.vstack([np.diff(table, axis=0) / spacing[:, None], np.zeros((1, table.shape[1]))])
    lookup = ca.interpolant("path_table", "linear", [np.arange(grid.size, dtype=float)],
                            np.hstack([table, slopes]).ravel(), {"lookup_mode": ["exact"]})
    s = ca.SX.sym("s")
    arg = _table_argument(path, s, lo, hi)
    h = (hi - lo) / (grid.size - 1)
    k = ca.fmin(ca.fmax(ca.floor((arg - lo) / h), 0), grid.size - 2)
    sample = lookup(k)
    m = table.shape[1]
    row_k, slope_k = sample[:m], sample[m:]
    row = row_k + slope_k * (arg - (lo + h * k))
    return ca.Function("path_table_rows", [s], [row, slope_k * ca.jacobian(arg, s)], ["s"], ["row", "row_s"])


def _tabulate(path: Path, model: Robot, step: float,
              speed_target: ca.Function | None) -> tuple[float, float, np.ndarray, np.ndarray]:
    """The table's range, its uniform grid and its rows (g0, g1, A, B, C, D[, v_target]) on the grid."""
    L = path.length
    lo, hi = (0.0, L) if path.closed else (-PATH_TABLE_OVERHANG, L + PATH_TABLE_OVERHANG)
    grid = np.linspace(lo, hi, int(np.ceil((hi - lo) / step)) + 1)
    one, two = speed_proportional_states(path, model, grid)
    to_output = model.output_from_state.map(grid.size)
    one, two = (np.asarray(to_output(x.T)).T for x in (one, two))
    g1 = two - one
    g0 = 2 * one - two
    h = model.heading_index
    g0[:, h] = np.unwrap(one[:, h])
    g1[:, h] = 0.0
    torque = torque_coefficients(path, model, grid)
    columns = [g0, g1, torque.A, torque.B, torque.C, torque.D]
    if speed_target is not None:
        columns.append(np.asarray(speed_target.map(grid.size)(grid.reshape(1, -1))).reshape(-1, 1))
    return lo, hi, grid, np.hstack(columns)


def _table_argument(path: Path, s: ca.SX, lo: float, hi: float) -> ca.SX:
    """The table's argument at progress s: modulo a closed path's length, an open one's held in [lo, hi]."""
    L = path.length
    return s - L * ca.floor(s / L) if path.closed else ca.fmin(ca.fmax(s, lo), hi)


def _row_parts(row: ca.SX, model: Robot, with_speed: bool) -> list[ca.SX]:
    """The table's stacked row split into (g0, g1, A, B, C, D[, v_target])."""
    n, m = model.nx, model.nu
    parts = [row[:n], row[n:2 * n], *(row[2 * n + k * m:2 * n + (k + 1) * m] for k in range(4))]
    return parts + [row[2 * n + 4 * m]] if with_speed else parts


def _split_row(row: ca.SX, s: ca.SX, model: Robot, with_speed: bool) -> ca.Function:
    """``s -> (g0, g1, A, B, C, D[, v_target])`` from a stacked row in s."""
    names = ["g0", "g1", "A", "B", "C", "D"] + (["v_target"] if with_speed else [])
    return ca.Function("path_table", [s], _row_parts(row, model, with_speed), ["s"], names)


def _sqrt_psd(W: np.ndarray) -> np.ndarray:
    """L with L^T L = W for a symmetric PSD W."""
    values, vectors = np.linalg.eigh(np.asarray(W, dtype=float))
    return (vectors * np.sqrt(np.clip(values, 0.0, None))).T


__all__ = ["PATH_TABLE_OVERHANG", "PATH_TABLE_STEP", "PathFollowingProblem", "path_table", "path_table_rows",
           "speed_target_function"]
