"""The drive in an exported step (``MPCConfig.input_delay``, ``actuator_time_constant``, ``torque_rate_limit``).

Shared C of the exports (:mod:`.lmpc_c` and :mod:`.rti_c` include it): :func:`dead_time_function`, the
prediction over the delay with the last command (the rate limit's state) in it, :func:`drive_lines`, the
constants of ``<name>_config.h``, and :data:`DRIVE_C`, the C of :class:`mpc.actuation.DeadTime` (the commands
in flight, the lag's applied torque, the last command: their cold start, the prediction state at
t + input_delay, the advance on a sent command) and of the skeleton's torque-rate hold
(:meth:`mpc.backends.MPCController._rate_held`, the move in N m). The Functions the C calls
(:func:`dead_time_function`, :func:`cold_start_function`) are built from the same expressions as Python's.

:data:`DRIVE_C` expects, before it: ``NX``, ``NX_ROBOT``, ``NU``, the constants of :func:`drive_lines` (the
RTI's rate constants before them), ``TORQUE_LIMIT``/``BOUNDED``, a mem type ``@name@_mem`` with the
fields ``flight``, ``applied``, ``last``, ``has_sent``, ``z0`` and ``no_disturbance``, and each export's two
calls of its generated Functions: ``drive_cold_start(m, t)`` (``m->last``, ``m->applied``: ``u_ff``, ``a_ref``
of :func:`cold_start_function`) and ``drive_dead_time(m, x, d)`` (``m->z0`` of :func:`dead_time_function` at
``x``, ``m->applied``, ``m->flight``, ``m->last``, ``d``).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from models.integrate import STEP_RULES

from ..actuation import DeadTime
from .c_text import c_array, c_double

__all__ = ["DRIVE_C", "cold_start_function", "dead_time_function", "drive_constants", "drive_holds",
           "drive_lines", "drive_of"]


def drive_of(controller: Any) -> DeadTime | None:
    """The drive the controller's step models (a :class:`mpc.actuation.DeadTime` of its problem, built as the
    step skeleton builds it), or None without a delay and a lag."""
    problem = controller.problem
    config = problem.config
    if not (config.input_delay > 0 or problem.actuator.augmented):
        return None
    return DeadTime(problem.actuator, config)


def cold_start_function(problem: Any) -> ca.Function:
    """``cold_start`` t -> (u_ff, a_ref): the command feedforward and the lag's torque at t (the reference's;
    the feedforward without a lag), the commands in flight and the last command before the first one sent
    (:meth:`mpc.backends.MPCController.step` on a cold drive)."""
    t = ca.SX.sym("t")
    X_ref, U_ff = problem.horizon_reference(t)
    lag = problem.actuator.lag_index
    applied = U_ff[:, 0] if lag is None else X_ref[lag, 0]
    return ca.Function("cold_start", [t], [U_ff[:, 0], applied], ["t"], ["u_ff", "a_ref"])


def dead_time_function(problem: Any, drive: DeadTime) -> ca.Function:
    """``dead_time`` (x, a, U in flight, u_last, d) -> z0: the prediction state at t + input_delay as
    :meth:`mpc.actuation.DeadTime.start` predicts it (the oldest command over the fraction f dt first, then
    one sample each, the plant feeling u + d; a the lag's torque; the last command (u_last + d) / u_scale).

    The steps are the configuration's rule on the prediction model's rates
    (:meth:`mpc.actuation.ActuatorModel.continuous`, whose last-command rates are zero: that state is the
    last command throughout), so a rate limit is predicted with a delay or a lag too.
    """
    act, config = problem.actuator, problem.config
    nxr, nu = act.nx_robot, act.nu
    x, a, d, u_last = (ca.SX.sym(n, m) for n, m in (("x", nxr), ("a", nu), ("d", nu), ("u_last", nu)))
    U = ca.SX.sym("U", nu, max(drive.in_flight_count, 1))
    parts = [x] + ([a + d] if act.lag_index is not None else [])
    if act.last_index is not None:
        parts.append((u_last + d) / ca.DM(act.u_scale))
    z = ca.vertcat(*parts)
    durations = ([drive.fraction * drive.dt] if drive.fraction > 0 else []) + [drive.dt] * drive.samples
    steps, rule = config.integrator_steps, STEP_RULES[config.integrator]
    for j, h in enumerate(durations):
        for _ in range(steps):
            z = rule(act.continuous, z, U[:, j] + d, h / steps)
    return ca.Function("dead_time", [x, a, U, u_last, d], [z], ["x", "a", "U", "u_last", "d"], ["z0"])


def drive_lines(problem: Any, drive: DeadTime | None) -> list[str]:
    """The drive's constants of ``<name>_config.h`` (``HAS_DRIVE 0`` without one).

    ``RATE_STEP`` the largest change of a command over one sample (torque_rate_limit dt).
    """
    nxr, nu = problem.nx_robot, problem.nu
    if drive is None:
        return [f"#define NX_ROBOT {nxr}", "#define HAS_DRIVE 0", "#define HAS_LAG 0", "#define HAS_RATE 0",
                "#define N_FLIGHT 0", "#define DELAY 0.0"]
    act = problem.actuator
    T, rate = act.time_constant, act.rate_limit
    holds = drive_holds(drive)
    decay = [np.exp(-h / T) for h, _ in holds] if T is not None else [np.zeros(nu)]
    return [f"#define NX_ROBOT {nxr}", "#define HAS_DRIVE 1", f"#define HAS_LAG {int(T is not None)}",
            f"#define HAS_RATE {int(rate is not None)}",
            f"#define N_FLIGHT {drive.in_flight_count}", f"#define DELAY {c_double(drive.delay)}",
            f"#define N_HOLDS {len(holds)}",
            f"static const int HOLD_INDEX[N_HOLDS] = {c_array([j for _, j in holds], 'int')};",
            f"static const double HOLD_DECAY[{len(decay)} * NU] = {c_array(np.concatenate(decay))};",
            f"static const double RATE_STEP[NU] = "
            f"{c_array(np.zeros(nu) if rate is None else np.asarray(rate) * problem.config.dt)};",
            *drive_constants(problem, drive)]


def drive_constants(problem: Any, drive: DeadTime) -> list[str]:
    """The constants :data:`DRIVE_C` needs beyond the delay, the lag and the rate limit: ``TRIVIAL_DRIVE``
    (no delay and no lag, a rate limit alone: the prediction state is the measured one with the last command,
    no Function call, as in :meth:`mpc.actuation.DeadTime.start`) and ``INV_U_SCALE``."""
    trivial = drive.samples == 0 and drive.fraction == 0 and problem.actuator.time_constant is None
    return [f"#define TRIVIAL_DRIVE {int(trivial)}",
            f"static const double INV_U_SCALE[NU] = "
            f"{c_array(1.0 / np.asarray(drive.actuator.u_scale, dtype=float))};"]


def drive_holds(drive: DeadTime) -> list[tuple[float, int]]:
    """The holds of one sample [t_k, t_k + dt) as :meth:`mpc.actuation.DeadTime.sent` advances the lag over
    them: (duration, index into [commands in flight..., the new command])."""
    f, dt = drive.fraction, drive.dt
    holds = [(f * dt, 0), ((1 - f) * dt, 1)] if f > 0 else [(dt, 0)]
    return [h for h in holds if h[0] > 0]


#: The drive's C (module docstring); ``@name@`` is the export's name.
DRIVE_C = r"""
/* ------------------------------------------------------------------ the drive (mpc.actuation.DeadTime) */
#if HAS_DRIVE
/* DeadTime.start: the prediction state at t + DELAY from the measured robot state x at t (on a cold start
 * the commands in flight and the last command are the command feedforward at t, the lag's torque the
 * reference's): [x predicted over the delay with the commands in flight (and the lag); (last + d) / u_scale] */
static const double *drive_start(@name@_mem *m, const double *x, double t, const double *d)
{
    int j;
    if (!m->has_sent) {
        drive_cold_start(m, t);
        for (j = 0; j < N_FLIGHT; ++j) memcpy(m->flight + j * NU, m->last, sizeof(double) * NU);
        m->has_sent = 1;
    }
    if (TRIVIAL_DRIVE) {  /* a rate limit alone: [x; (last + d) / u_scale], no call (as in Python) */
        memcpy(m->z0, x, sizeof(double) * NX_ROBOT);
        for (j = 0; j < NU; ++j) m->z0[NX - NU + j] = (d ? m->last[j] + d[j] : m->last[j]) * INV_U_SCALE[j];
    } else {
        drive_dead_time(m, x, d ? d : m->no_disturbance);
    }
    return m->z0;
}

/* MPCController._rate_held: the first input within the rate limit of the last command (and within the
 * bounds); the largest move (N m), 0 when it was within. */
static double rate_held(@name@_mem *m, double *u0)
{
    double move = 0.0;
    int j, within = 1;
    if (!HAS_RATE) return 0.0;
    for (j = 0; j < NU; ++j) if (!(fabs(u0[j] - m->last[j]) <= RATE_STEP[j])) within = 0;
    if (within) return 0.0;
    for (j = 0; j < NU; ++j) {
        double lo = m->last[j] - RATE_STEP[j], hi = m->last[j] + RATE_STEP[j];
        double v = u0[j] < lo ? lo : (u0[j] > hi ? hi : u0[j]);
        if (BOUNDED) v = v < -TORQUE_LIMIT[j] ? -TORQUE_LIMIT[j] : (v > TORQUE_LIMIT[j] ? TORQUE_LIMIT[j] : v);
        if (fabs(v - u0[j]) > move) move = fabs(v - u0[j]);
        u0[j] = v;
    }
    return move;
}

/* DeadTime.sent: command u held over [t, t + dt): the lag's torque advances over the sample's holds
 * (exactly: a <- c + (a - c) exp(-h / T)), the queue moves, u is the last command. */
static void drive_sent(@name@_mem *m, const double *u)
{
    int h, j;
    if (HAS_LAG) {
        for (h = 0; h < N_HOLDS; ++h) {
            const double *c = HOLD_INDEX[h] < N_FLIGHT ? m->flight + HOLD_INDEX[h] * NU : u;
            for (j = 0; j < NU; ++j) m->applied[j] = c[j] + (m->applied[j] - c[j]) * HOLD_DECAY[h * NU + j];
        }
    }
    if (N_FLIGHT > 0) {
        memmove(m->flight, m->flight + NU, sizeof(double) * NU * (N_FLIGHT > 0 ? N_FLIGHT - 1 : 0));
        memcpy(m->flight + (N_FLIGHT > 0 ? N_FLIGHT - 1 : 0) * NU, u, sizeof(double) * NU);
    }
    memcpy(m->last, u, sizeof(double) * NU);
}
#endif
"""
