"""The tracking problem shared by every MPC: one discretisation, one cost, one set of constraints.

Every MPC backend (:mod:`mpc.nlp`, :mod:`mpc.rti`, :mod:`mpc.linear`) takes
everything from a :class:`TrackingProblem`, so that any difference between
them comes from the method, not from two hand-written copies of the model.
Its sizes are the model's (nx states, nu inputs).

- prediction model: ``F(x, u)``, :func:`models.discrete_map` of the model with
  the configured integrator (RK4 by default), and its Jacobians;
- reference over the horizon: ``horizon_reference(t) -> (X_ref, U_ff)``, states
  at t + k dt (k = 0..N) in the model's coordinates, angles unwrapped along
  the horizon, and held-sample feedforward torques (k = 0..N-1), zero when
  feedforward is off; ``next_horizon_reference(t, X_prev, U_prev)``, the same
  from the previous sample's by a shift (only the last columns evaluated);
- cost: sum_k |x_k - x_ref,k|_Q^2 + |u_k - u_ff,k|_R^2 + |x_N - x_ref,N|_P^2,
  written as least squares (``stage_residual``, ``terminal_residual``) so a
  Gauss-Newton Hessian is exact for it; P is the Riccati solution of the
  linearisation at the horizon's end (``terminal_weight``);
- constraints: |u_i| <= torque_limit_i (hard), soft state bounds
  (``soft_lower``, ``soft_upper``, ``soft_indices``) and soft general
  constraints h(x, u, t) <= 0 (``path_constraints``, ``n_constraints`` rows;
  :mod:`mpc.constraints`), among them |wheel speeds| <= wheel_speed_limit
  for robots with wheel speeds (:class:`mpc.constraints.WheelSpeedLimit`;
  linear in the state: ``wheel_matrix @ x``).

Inputs are scaled: decision variables are s = u / u_scale with
u_scale_i = torque_limit_i (or input i's peak feedforward when unbounded),
so that solver tolerances mean something at torques of 1e-3 N m.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from threadpoolctl import threadpool_limits

from models.angles import wrap_angle
from models.feedforward import feedforward_function, sample_reference, zoh_feedforward
from models.reference import Reference
from models.robot import Robot, check_controlled

from .actuation import ActuatorModel
from .config import MPCConfig
from .constraints import WheelSpeedLimit, soft_state_bounds, stacked

TWO_PI = 2.0 * np.pi
#: Spacing in s of the table of terminal weights along a reference.
TERMINAL_GRID_STEP = 0.25
#: Span in s of the terminal-weight table of a non-periodic reference on a model that is not
#: rotation invariant; later horizon ends use the table's last entry.
TERMINAL_TABLE_SPAN = 60.0


class TrackingProblem:
    """Discretisation, reference, cost and constraints of the tracking MPC.

    Parameters
    ----------
    model : Robot
        The controller's model (``models.diff_drive()``, ``models.car_like()``,
        or any ``models.make_robot`` model).
    reference : Reference
        Path of the robot's output point (``models.figure_eight()``, ...).
    config : MPCConfig
        Resolved against the model (:meth:`MPCConfig.resolved`); the result is
        ``self.config``.

    Attributes
    ----------
    nx, nu : int
        The model's sizes.
    angle_indices : ndarray of int
        The model's angle states (aligned with the reference's branch).
    torque_limit, u_scale, s_bound : ndarray (nu,)
        Bounds in N m, input units and bounds on the scaled inputs (inf allowed).
    """

    def __init__(self, model: Robot, reference: Reference, config: MPCConfig) -> None:
        model = check_controlled(model)
        if not isinstance(reference, Reference):
            raise TypeError(f"reference must be a models.Reference; got {type(reference).__name__}")
        if not isinstance(config, MPCConfig):
            raise TypeError(f"config must be an MPCConfig; got {type(config).__name__}")
        config = config.resolved(model)
        self.model, self.reference, self.config = model, reference, config
        nu = model.nu
        self.torque_limit = np.asarray(config.torque_limit, dtype=float)
        self.u_scale = self.torque_limit.copy()
        if not np.all(np.isfinite(self.torque_limit)):  # unbounded inputs: scaled by their peak feedforward
            peak_ff = np.abs(sample_reference(model, reference, np.linspace(0, 60, 601)).torque).max(axis=0)
            free = ~np.isfinite(self.torque_limit)
            self.u_scale[free] = np.maximum(peak_ff[free], 1e-6)
        self.s_bound = self.torque_limit / self.u_scale  # bound on scaled inputs (inf allowed)
        self.bounded_inputs = bool(np.all(np.isfinite(self.s_bound)))
        # the drive the controller models (lag, rate limit): extra states after the robot's (mpc.actuation)
        self.actuator = actuator = ActuatorModel(model, config, self.u_scale)
        self.nx_robot = nxr = model.nx
        nx, nu = self.nx, self.nu = actuator.nx, model.nu
        self.state_labels = actuator.state_labels
        self.angle_indices = np.array(model.angle_indices, dtype=int)
        N, dt = config.horizon, config.dt
        self.F = actuator.discrete_map(dt, config.integrator, config.integrator_steps)
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        xn = self.F(x, u)
        self.jacobians = ca.Function("jacobians", [x, u], [ca.jacobian(xn, x), ca.jacobian(xn, u)],
                                     ["x", "u"], ["A", "B"])

        self.wheel_matrix = None  # wheel speeds are linear in the state: wheel_speeds(x) = W x
        if model.wheel_speeds is not None:
            xr = x[:nxr]
            self.wheel_matrix = np.asarray(ca.Function("W", [x], [ca.jacobian(model.wheel_speeds(xr), x)])(
                np.zeros(nx)))

        # Reference over the horizon, one CasADi Function of the start time.
        t = ca.SX.sym("t")
        ff_state = feedforward_function(model, reference, config.reference_mode)
        self._check_within_robot_bounds(model, reference, ff_state, dt)
        ff_torque = zoh_feedforward(model, reference, dt, config.reference_mode, config.feedforward_rule)
        angles = [int(i) for i in self.angle_indices]

        def continued(state, previous, previous_raw):
            """``state`` with its angles continued from the column ``previous`` by the wrapped step from
            ``previous_raw`` (``previous`` before unwrapping): angles continuous along the horizon."""
            column = ca.SX(state)
            for i in angles:
                column[i] = previous[i] + wrap_angle(state[i] - previous_raw[i])
            return column

        if actuator.augmented:  # the command feedforward (with a lag: tau + T tau') and the extra states' reference
            tt = ca.SX.sym("tt")
            torque_rate = ca.Function("torque_rate", [tt], [ca.jacobian(ff_state(tt)[2], tt)])
            held, ff_torque = ff_torque, actuator.command_feedforward(ff_torque, torque_rate, dt)
            robot_state = ff_state
            applied = None if actuator.lag_index is None else actuator.applied_reference(ff_torque, held, dt)

            def extended_state(time: ca.SX) -> tuple:
                torque = robot_state(time)[2] if applied is None else applied(time)
                return (actuator.extend_reference(robot_state(time)[0], torque, ff_torque(time - dt)),)

            ff_state = extended_state  # type: ignore[assignment]

        states = [ff_state(t + k * dt)[0] for k in range(N + 1)]
        columns = [states[0]]
        for k in range(N):
            columns.append(continued(states[k + 1], columns[-1], states[k]))
        X_ref = ca.horzcat(*columns)
        if config.feedforward:
            U_ff = ca.horzcat(*[ff_torque(t + k * dt) for k in range(N)])
        else:
            U_ff = ca.SX.zeros(nu, N)
        self.horizon_reference = ca.Function("horizon_reference", [t], [X_ref, U_ff], ["t"], ["X_ref", "U_ff"])
        # The same reference one sample later from the previous one: its columns shifted, the last state
        # (t + N dt) and torque (t + (N - 1) dt) evaluated, the last angle continued from the previous
        # last column by the rule above; then every angle row moved by a multiple of 2 pi so that its
        # first column lies in (-pi, pi] (horizon_reference(t + dt)'s branch, atan2's; equal to it up to
        # round-off).
        X_prev, U_prev = ca.SX.sym("X_prev", nx, N + 1), ca.SX.sym("U_prev", nu, N)
        X_next = ca.horzcat(X_prev[:, 1:], continued(ff_state(t + N * dt)[0], X_prev[:, N], X_prev[:, N]))
        X_next = X_next + ca.repmat(self.branch_shift(ca.SX.zeros(len(angles)), X_next[angles, 0]), 1, N + 1)
        U_next = ca.horzcat(U_prev[:, 1:], ff_torque(t + (N - 1) * dt)) if config.feedforward else U_prev
        self.next_horizon_reference = ca.Function("next_horizon_reference", [t, X_prev, U_prev], [X_next, U_next],
                                                  ["t", "X_prev", "U_prev"], ["X_ref", "U_ff"])

        # Soft state bounds (+-inf for none): the configuration's and the robot's own, the tighter of
        # the two; and the states that have one.
        self.soft_lower, self.soft_upper, self.soft_indices = soft_state_bounds(model, config, nx)
        # General constraints h(x, u, t) <= 0 (mpc.constraints), all rows in one Function (None: none).
        # The wheel-speed limit is one of them (soft, like the others).
        wheel_limit = (WheelSpeedLimit(config.wheel_speed_limit),) if math.isfinite(config.wheel_speed_limit) else ()
        self.path_constraints, self.n_constraints = stacked((*config.constraints, *wheel_limit), model)
        # On the prediction state: the robot's rows on its part, then the torque-rate rows (mpc.actuation).
        rate_rows = actuator.rate_rows(dt)
        #: Number of torque-rate rows (the last rows of path_constraints).
        self.n_rate_rows = 0 if rate_rows is None else 2 * nu
        if actuator.augmented and (self.path_constraints is not None or rate_rows is not None):
            tc = ca.SX.sym("t")
            rows = [] if self.path_constraints is None else [self.path_constraints(x[:nxr], u, tc)]
            rows += [] if rate_rows is None else [rate_rows(x, u, tc)]
            h_all = ca.vertcat(*rows)
            self.path_constraints = ca.Function("path_constraints", [x, u, tc], [h_all], ["x", "u", "t"], ["h"])
            self.n_constraints = int(h_all.numel())
        # Rows that depend on the input: at stage 0 (x_0 is the measured state) only these are imposed,
        # the others are constants there (a measured wheel speed above its limit is no constraint on u_0).
        self.input_rows = np.zeros(0, dtype=int)
        if self.path_constraints is not None:
            h = self.path_constraints(x, u, ca.SX.sym("t"))
            self.input_rows = np.array([i for i in range(h.numel()) if ca.depends_on(h[i], u)], dtype=int)

        # Weights. Terminal: see _terminal_factor.
        # extra states: no weight, but a lag's applied torque takes R (the command a fraction of it)
        self.Q, self.R = actuator.weights(_padded(np.asarray(config.Q), nx), np.asarray(config.R))
        # The terminal weight on the states the future cost depends on: the last command of a rate limit
        # (the extra states after them) enters no later cost or dynamics (its block of the DARE solution is
        # zero), so the terminal residual leaves it out (structurally: the RTI's Riccati sweep then does
        # not carry it).
        self._terminal_nx = nx if actuator.last_index is None else actuator.last_index.start
        self._terminal_mode = "fixed"
        if config.Q_terminal is not None:
            self._L_fixed = _sqrt_psd(_padded(np.asarray(config.Q_terminal), self._terminal_nx))
        elif reference.period is not None:
            self._terminal_mode = "table"
            self._build_terminal_table(float(reference.period), periodic=True)
        elif model.rotation_invariant:
            self._terminal_mode = "rotated"
            t0 = self.first_finite_time(config.dt)
            X0, U0 = (np.asarray(a) for a in self.horizon_reference(t0))
            self._heading0 = float(X0[model.heading_index, 0])
            n = self._terminal_nx
            self._L0 = _upper_factor(riccati_terminal_weight(self.jacobians, X0[:, 0], U0[:, 0], self.Q, self.R,
                                                             t=t0)[:n, :n])
        else:
            self._terminal_mode = "table"
            self._build_terminal_table(TERMINAL_TABLE_SPAN, periodic=False)

        # Least-squares residuals: cost = |r|^2.
        xr, uff, s = ca.SX.sym("x_ref", nx), ca.SX.sym("u_ff", nu), ca.SX.sym("s", nu)
        r_stage = ca.vertcat(ca.mtimes(_sqrt_psd(self.Q), x - xr),
                             ca.mtimes(_sqrt_psd(self.R), ca.DM(self.u_scale) * s - uff))
        self.stage_residual = ca.Function("stage_residual", [x, s, xr, uff], [r_stage],
                                          ["x", "s", "x_ref", "u_ff"], ["r"])
        t_end, phi_end = ca.SX.sym("t_end"), ca.SX.sym("phi_end")
        L = self._terminal_factor(t_end, phi_end)
        P_end = ca.SX.zeros(nx, nx)
        P_end[:self._terminal_nx, :self._terminal_nx] = ca.mtimes(L.T, L)
        self.terminal_weight = ca.Function("terminal_weight", [t_end, phi_end], [P_end],
                                           ["t_end", "phi_end"], ["P"])

    @staticmethod
    def _check_within_robot_bounds(model: Robot, reference: Reference, ff_state: ca.Function, dt: float) -> None:
        """The reference's states within the robot's own state bounds (the car's steering limit), every dt
        over one period (or :data:`TERMINAL_TABLE_SPAN`): a reference beyond them is one the robot cannot
        drive (the RTI failed every step from such a start, the fallback held the steering over its limit)."""
        lower, upper = model.state_lower, model.state_upper
        if lower is None and upper is None:
            return
        span = float(reference.period) if reference.period is not None else TERMINAL_TABLE_SPAN
        times = np.arange(0.0, span, dt)
        states = np.asarray(ff_state.map(times.size)(ca.DM(times).T)[0])  # (nx, samples)
        for bound, side in ((lower, -1.0), (upper, 1.0)):
            if bound is None:
                continue
            bound = np.asarray(bound, dtype=float)
            with np.errstate(invalid="ignore"):
                beyond = side * (states - bound[:, None]) > 1e-9 * (1.0 + np.abs(bound[:, None]))
            if beyond.any():
                i, k = (int(v[0]) for v in np.nonzero(beyond))
                label = model.state_labels[i] if model.state_labels else f"state {i}"
                raise ValueError(f"the reference needs {label} = {states[i, k]:.4g} at t = {times[k]:.4g} s, beyond "
                                 f"the robot's own bound {label} {'<=' if side > 0 else '>='} {bound[i]:.4g} (e.g. "
                                 "the car's max_steer): it cannot drive this reference")

    def first_finite_time(self, dt: float, samples: int = 10) -> float:
        """The first of t = 0, dt, ..., samples dt where the reference's state and feedforward are finite.

        A reference that starts from rest has no heading at t = 0 (and the flatness map divides by
        the speed): the rotated terminal weight is then the linearisation's one sample later. 0.0
        when none is finite (:func:`riccati_terminal_weight` then names t = 0).
        """
        for k in range(samples + 1):
            X, U = (np.asarray(a) for a in self.horizon_reference(k * dt))
            if np.all(np.isfinite(X[:, 0])) and np.all(np.isfinite(U[:, 0])):
                return k * dt
        return 0.0

    def _build_terminal_table(self, span: float, periodic: bool) -> None:
        """DARE solutions of the linearisation along the reference, as an interpolant.

        At grid times t_i (spacing <= TERMINAL_GRID_STEP) over [0, span] the discrete Riccati
        equation of (A, B) = jacobians(x_ref(t_i), u_ff(t_i)) is solved with ``control.dare``;
        the upper factors L_i (P_i = L_i' L_i) are interpolated linearly in t (modulo the
        period of a periodic reference; held at the last entry beyond the span otherwise).
        """
        m = max(4, int(np.ceil(span / TERMINAL_GRID_STEP)))
        grid = np.linspace(0.0, span, m + 1)
        factors = []
        # The DAREs of small matrices, one BLAS thread each: OpenBLAS's threads made each triangular solve of a
        # 5 x 5 system take ~15 ms on a busy 2-core machine (the table's 121 DAREs 5.8 s of an 8 s build; 1.1 s
        # on one thread). The limit is the process's BLAS, restored on leaving; it reaches the libraries loaded
        # when it is set: python-control (and SciPy's LAPACK under it) first.
        import control  # noqa: F401

        with threadpool_limits(limits=1, user_api="blas"):
            for t_i in grid:
                X, U = (np.asarray(a) for a in self.horizon_reference(t_i))
                P = riccati_terminal_weight(self.jacobians, X[:, 0], U[:, 0], self.Q, self.R, t=float(t_i))
                n = self._terminal_nx
                factors.append(_upper_factor(P[:n, :n]).ravel(order="F"))
        self._span, self._periodic = span, periodic
        self._factor_table = ca.interpolant("terminal_factor", "linear", [grid], np.array(factors).ravel())

    def _terminal_factor(self, t_end, phi_end):
        """Upper factor L of the terminal weight P = L' L at the horizon's end (symbolic).

        - ``Q_terminal`` given: its factor;
        - periodic reference: the DARE solution of the linearisation at t_end, interpolated
          from a table along one period (:meth:`_build_terminal_table`);
        - otherwise, for a model invariant under rotations: the DARE solution at t = 0,
          rotated to the reference heading phi_end (exact for the heading; an approximation
          for the path's speed and curvature, exact when they are constant);
        - otherwise: the table along the first TERMINAL_TABLE_SPAN seconds.
        """
        nx = self._terminal_nx
        if self._terminal_mode == "fixed":
            return ca.SX(ca.DM(self._L_fixed))
        if self._terminal_mode == "table":
            if self._periodic:
                tau = t_end - self._span * ca.floor(t_end / self._span)
            else:
                tau = ca.fmin(ca.fmax(t_end, 0.0), self._span)
            return ca.reshape(self._factor_table(tau), nx, nx)
        a = phi_end - self._heading0
        c, s = ca.cos(a), ca.sin(a)
        i, j = self.model.position_indices
        T = ca.SX.eye(nx)
        T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
        return ca.mtimes(ca.DM(self._L0), T.T)  # P = T P0 T'

    def terminal_residual(self, x, x_ref, t_end):
        """Residual r with |r|^2 = |x - x_ref|_P^2 at the horizon's end t_end (symbolic)."""
        n = self._terminal_nx  # (the last command of a rate limit has no terminal weight, see __init__)
        return ca.mtimes(self._terminal_factor(t_end, x_ref[self.model.heading_index]), x[:n] - x_ref[:n])

    def terminal_matrix(self, t_end: float, phi_end: float) -> np.ndarray:
        """Numeric terminal weight P at the horizon's end t_end, reference heading ``phi_end``."""
        return np.asarray(self.terminal_weight(t_end, phi_end))

    def align_angles(self, x: np.ndarray, reference_angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Copy of ``x`` with its angles moved by multiples of 2 pi next to ``reference_angles``; and the shifts."""
        idx = self.angle_indices
        shift = TWO_PI * np.round((np.asarray(reference_angles) - x[idx]) / TWO_PI)
        out = x.copy()
        out[idx] += shift
        return out, shift

    def branch_shift(self, reference_angles: ca.SX, angles: ca.SX) -> ca.SX:
        """Symbolic nx-vector moving the angle states ``angles`` into the branch of ``reference_angles``."""
        shift = ca.SX.zeros(self.nx)
        for j, i in enumerate(self.angle_indices):
            shift[int(i)] = TWO_PI * ca.floor((reference_angles[j] - angles[j]) / TWO_PI + 0.5)
        return shift


def riccati_terminal_weight(jacobians: ca.Function, x: np.ndarray, u: np.ndarray,
                            Q: np.ndarray, R: np.ndarray, t: float | None = None) -> np.ndarray:
    """Solution P of the discrete algebraic Riccati equation of the linearisation at (x, u).

    Uses ``control.dare``. Raises a ValueError naming the cause: a reference
    state or feedforward that is not finite (a reference whose speed
    vanishes), else a pair that is not stabilisable / detectable (then
    ``MPCConfig.Q_terminal`` can be given).
    """
    import control

    when = "" if t is None else f" at t={t!r}"
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        raise ValueError(f"the reference has no finite state or feedforward{when} (does its speed vanish?); "
                         "the terminal weight needs one")
    A, B = (np.asarray(m) for m in jacobians(x, u))
    try:
        P, _, _ = control.dare(A, B, Q, R)
    except Exception as err:  # python-control raises several types here
        raise ValueError(
            f"the discrete Riccati equation of the linearisation{when} has no stabilising solution ({err}); "
            "give MPCConfig.Q_terminal explicitly"
        ) from err
    P = 0.5 * (P + P.T)
    return P


def _padded(W: np.ndarray, n: int) -> np.ndarray:
    """``W`` in the top-left corner of an n x n zero matrix."""
    out = np.zeros((n, n))
    out[:W.shape[0], :W.shape[1]] = W
    return out


def _upper_factor(P: np.ndarray) -> np.ndarray:
    """Upper-triangular L with L' L = P for a symmetric positive definite P (Cholesky)."""
    try:
        return np.linalg.cholesky(P).T
    except np.linalg.LinAlgError:  # semi-definite (a state nothing depends on: the last command of a rate limit)
        return _sqrt_psd(P)


def _sqrt_psd(W: np.ndarray) -> np.ndarray:
    """L with L^T L = W for a symmetric PSD W (eigen-decomposition, robust to singular W)."""
    w, V = np.linalg.eigh(np.asarray(W, dtype=float))
    w = np.clip(w, 0.0, None)
    return (V * np.sqrt(w)).T
