"""The tracking problem with a torque-rate limit in rate-input form, for the real-time iteration.

With ``MPCConfig.torque_rate_limit`` the :class:`mpc.problem.TrackingProblem`
carries the last command p as a state and the limit as rows
|u_k - p_k| <= r dt (:mod:`mpc.actuation`). The RTI keeps its Riccati /
active-set path only for simple bounds on its decision variables, so
:class:`RateInputProblem` writes the same problem with the command's change
as the decision variable:

    Delta_k = u_k - u_{k-1} = r dt s_k,   |s_k| <= 1   (the rate limit: simple bounds),
    u_k = p_k + Delta_k,                  p_{k+1} = u_k,

the cost R (u_k - u_ff,k) on the command (a function of state and input), and
the torque bounds |p_k + Delta_k| <= limit as hard rows (always feasible: the
last command is within them and Delta = 0 keeps it). Its horizon reference
gives the feedforward change u_ff,k - u_ff,k-1 as the input (the cold start's
guess and the tail of the shifted plan); the stage residual adds it back to the
reference's last command. The optimum is that of the row form (the same
problem); the active-set Riccati passes clamp the rates that sit on the limit.

Only the robot's own disturbance handling differs: the input disturbance d
enters through the last command (the skeleton starts p at the last command + d,
so the plan holds the torque the plant feels) and the torque rows bound that
torque, not u = v - d (exact without a disturbance estimate).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from .problem import TrackingProblem


class RateInputProblem:
    """A :class:`TrackingProblem` with a rate limit, in rate-input form (module docstring).

    Everything not redefined here is the base problem's (attribute access falls through).

    Parameters
    ----------
    base : TrackingProblem
        With ``config.torque_rate_limit`` set.

    Attributes
    ----------
    base : TrackingProblem
    u_scale : ndarray (nu,)
        r dt: the decision variable s is the command's change in units of the limit per sample.
    s_bound : ndarray (nu,)
        Ones: the rate limit.
    n_rate_rows : int
        The hard rows (the torque bounds |p + Delta| <= limit of the bounded inputs).
    """

    def __init__(self, base: TrackingProblem) -> None:
        last = base.actuator.last_index
        if last is None:
            raise ValueError("RateInputProblem needs a problem with MPCConfig.torque_rate_limit")
        self.base = base
        config = base.config
        N, nx, nu = config.horizon, base.nx, base.nu
        us = ca.DM(base.u_scale)
        self.u_scale = np.asarray(config.torque_rate_limit, dtype=float) * config.dt
        self.s_bound = np.ones(nu)
        self.bounded_inputs = True
        step = ca.DM(self.u_scale)
        z, delta, t = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("t")
        command = us * z[last] + delta
        self.F = ca.Function("F_rate_input", [z, delta], [base.F(z, command)], ["x", "u"], ["x_next"])
        zn = self.F(z, delta)
        self.jacobians = ca.Function("jacobians", [z, delta], [ca.jacobian(zn, z), ca.jacobian(zn, delta)],
                                     ["x", "u"], ["A", "B"])

        def to_change(X: Any, U: Any) -> Any:  # commands -> changes (X's last-command row is u_{k-1} / u_scale)
            return U - ca.repmat(us, 1, N) * X[last, :N]

        X, U = base.horizon_reference(t)
        self.horizon_reference = ca.Function("horizon_reference", [t], [X, to_change(X, U)], ["t"],
                                             ["X_ref", "U_ff"])
        X_prev, U_prev = ca.SX.sym("X_prev", nx, N + 1), ca.SX.sym("U_prev", nu, N)
        X_next, U_next = base.next_horizon_reference(t, X_prev, U_prev + ca.repmat(us, 1, N) * X_prev[last, :N])
        self.next_horizon_reference = ca.Function("next_horizon_reference", [t, X_prev, U_prev],
                                                  [X_next, to_change(X_next, U_next)],
                                                  ["t", "X_prev", "U_prev"], ["X_ref", "U_ff"])
        xr, dff, s = ca.SX.sym("x_ref", nx), ca.SX.sym("u_ff", nu), ca.SX.sym("s", nu)
        u = us * z[last] + step * s
        u_ff = us * xr[last] + dff
        self.stage_residual = ca.Function("stage_residual", [z, s, xr, dff],
                                          [base.stage_residual(z, u / us, xr, u_ff)],
                                          ["x", "s", "x_ref", "u_ff"], ["r"])
        # the base's general rows on the command, without its rate rows (now the input bounds), then the
        # torque bounds of the bounded inputs as hard rows
        rows = []
        n_soft_rows = base.n_constraints - base.n_rate_rows
        if base.path_constraints is not None and n_soft_rows:
            rows.append(base.path_constraints(z, command, t)[:n_soft_rows])
        bounded = [i for i in range(nu) if np.isfinite(base.torque_limit[i])]
        limit = ca.DM(base.torque_limit[bounded])
        torque_rows = [command[bounded] / limit - 1, -command[bounded] / limit - 1] if bounded else []
        rows += torque_rows
        self.n_rate_rows = 2 * len(bounded)
        self.path_constraints = None
        self.n_constraints = 0
        self.input_rows = np.zeros(0, dtype=int)
        if rows:
            h = ca.vertcat(*rows)
            self.path_constraints = ca.Function("path_constraints", [z, delta, t], [h], ["x", "u", "t"], ["h"])
            self.n_constraints = int(h.numel())
            self.input_rows = np.array([i for i in range(h.numel()) if ca.depends_on(h[i], delta)], dtype=int)
        self._last = last

    def __getattr__(self, name: str) -> Any:
        return getattr(self.base, name)

    def commands(self, plan_states: np.ndarray, changes: np.ndarray) -> np.ndarray:
        """The commands (N, nu) of a plan: its first state's last command plus the cumulated changes."""
        p0 = plan_states[0, self._last] * self.base.u_scale
        return p0 + np.cumsum(changes, axis=0)


__all__ = ["RateInputProblem"]
