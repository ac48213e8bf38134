"""The drive in an exported step (``MPCConfig.input_delay``, ``actuator_time_constant``, ``torque_rate_limit``).

Shared C of the exports (:mod:`.lmpc_c` uses it; the RTI's :mod:`.rti_c` keeps its own copy of the delay
and lag for now): :func:`drive_lines`, the constants of ``<name>_config.h``, and :data:`DRIVE_C`, the C of
:class:`mpc.actuation.DeadTime` (the commands in flight, the lag's applied torque, the last command: their
cold start, the prediction state at t + input_delay, the advance on a sent command) and of the skeleton's
torque-rate hold (:meth:`mpc.backends.MPCController._rate_held`). The Functions the C calls are those of
:func:`mpc.export.rti_c.drive_functions` (``dead_time``, ``cold_start``), evaluated from the same
expressions as in Python.

:data:`DRIVE_C` expects, before it: ``NX_ROBOT``, ``NU``, the constants of :func:`drive_lines`,
``TORQUE_LIMIT``/``BOUNDED``, a mem type ``@name@_mem`` with the fields ``flight``, ``applied``, ``last``,
``has_sent``, ``z0`` and ``no_disturbance``, and ``call(m, fn, n_in, in, n_out, out)`` evaluating one
generated Function (``@name@_dead_time``, ``@name@_cold_start``). A rate limit is exported alone (no delay,
no lag: the prediction state is then the measurement and the last command).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..actuation import DeadTime
from .rti_c import c_array, c_double, drive_holds

__all__ = ["DRIVE_C", "drive_lines"]


def drive_lines(problem: Any, drive: DeadTime | None) -> list[str]:
    """The drive's constants of ``<name>_config.h`` (``HAS_DRIVE 0`` without one).

    ``TRIVIAL_DRIVE``: no delay and no lag (a rate limit alone), where the prediction state is the measured
    one with the last command (no Function call, as in :meth:`mpc.actuation.DeadTime.start`);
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
    trivial = drive.samples == 0 and drive.fraction == 0 and T is None
    return [f"#define NX_ROBOT {nxr}", "#define HAS_DRIVE 1", f"#define HAS_LAG {int(T is not None)}",
            f"#define HAS_RATE {int(rate is not None)}", f"#define TRIVIAL_DRIVE {int(trivial)}",
            f"#define N_FLIGHT {drive.in_flight_count}", f"#define DELAY {c_double(drive.delay)}",
            f"#define N_HOLDS {len(holds)}",
            f"static const int HOLD_INDEX[N_HOLDS] = {c_array([j for _, j in holds], 'int')};",
            f"static const double HOLD_DECAY[{len(decay)} * NU] = {c_array(np.concatenate(decay))};",
            f"static const double RATE_STEP[NU] = "
            f"{c_array(np.zeros(nu) if rate is None else np.asarray(rate) * problem.config.dt)};",
            f"static const double INV_U_SCALE[NU] = {c_array(1.0 / np.asarray(problem.u_scale, dtype=float))};"]


#: The drive's C (module docstring); ``@name@`` is the export's name.
DRIVE_C = r"""
/* ------------------------------------------------------------------ the drive (mpc.actuation.DeadTime) */
#if HAS_DRIVE
/* DeadTime.start: the prediction state at t + DELAY from the measured robot state x at t (on a cold start
 * the commands in flight and the last command are the command feedforward at t, the lag's torque the
 * reference's): [x predicted over the delay with the commands in flight (and the lag); (last + d) / u_scale] */
static const double *drive_start(@name@_mem *m, const double *x, double t, const double *d)
{
    const double *in[4];
    double *out[2];
    int j;
    if (!m->has_sent) {
        in[0] = &t;
        out[0] = m->last; out[1] = m->applied;
        call(m, @name@_cold_start, 1, in, 2, out);
        for (j = 0; j < N_FLIGHT; ++j) memcpy(m->flight + j * NU, m->last, sizeof(double) * NU);
        m->has_sent = 1;
    }
    if (TRIVIAL_DRIVE) {
        memcpy(m->z0, x, sizeof(double) * NX_ROBOT);
    } else {
        in[0] = x; in[1] = m->applied; in[2] = m->flight; in[3] = d ? d : m->no_disturbance;
        out[0] = m->z0;
        call(m, @name@_dead_time, 4, in, 1, out);
    }
    if (HAS_RATE)  /* (a rate limit is exported alone: TRIVIAL_DRIVE) */
        for (j = 0; j < NU; ++j) m->z0[NX - NU + j] = (d ? m->last[j] + d[j] : m->last[j]) * INV_U_SCALE[j];
    return m->z0;
}

/* MPCController._rate_held: the first input within the rate limit of the last command (and the bounds);
 * 1 when it moved by more than round-off */
static int rate_held(@name@_mem *m, double *u0)
{
    int j, inside = 1, moved = 0;
    for (j = 0; j < NU; ++j) inside = inside && fabs(u0[j] - m->last[j]) <= RATE_STEP[j];
    if (!HAS_RATE || inside) return 0;
    for (j = 0; j < NU; ++j) {
        double lo = m->last[j] - RATE_STEP[j], hi = m->last[j] + RATE_STEP[j], v = u0[j];
        v = v < lo ? lo : v;
        v = v > hi ? hi : v;
        if (BOUNDED) {
            v = v < -TORQUE_LIMIT[j] ? -TORQUE_LIMIT[j] : v;
            v = v > TORQUE_LIMIT[j] ? TORQUE_LIMIT[j] : v;
        }
        moved = moved || fabs(v - u0[j]) > 0;
        u0[j] = v;
    }
    return moved;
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
