"""The C example of an export (``main.c``): the closed loop against the exported RK4 plant, with timing.

Also the plant's drive in C (:data:`DRIVE_SOURCE`, :func:`drive_defines`): what :class:`models.Plant` does
with a :class:`models.actuation.Drive` (dead time, whole or fractional; slew; lag), for the example's plant
and the campaigns' loops in C (``experiments.campaign.compiled_loop``).
"""

from __future__ import annotations

import re

import casadi as ca
import numpy as np

from models.actuation import Drive
from models.integrate import discrete_map, drive_segment_map
from models.lagrange import ReducedModel

__all__ = ["DRIVE_SOURCE", "drive_defines", "main_source", "plant_functions"]

#: The plant's drive in C: ``drive_step(x, u, d, params, dt, mean, iw, w)`` advances the state ``x`` over
#: one sample commanded ``u`` (disturbance ``d`` at the wheels, after the drive) and gives the applied
#: torque's mean over it, by the steps of :meth:`models.actuation.Drive.advance` and
#: :meth:`models.Plant.step` (the same operations, in the same order); ``queued = 0`` resets it. The file
#: that includes it defines ``NX``, ``NU``, :func:`drive_defines`' macros, and
#: ``DRIVE_HOLD_STEP(x, v, out)`` (the plant over a sample with ``v`` held) and
#: ``DRIVE_SEGMENT_STEP(x, p, out)`` (over a piece, ``p`` of :func:`models.integrate.drive_segment_map`),
#: which may use ``params``, ``iw`` and ``w``.
DRIVE_SOURCE = r"""#if DRIVE
static const double RATE[NU] = {DRIVE_RATE};
static const double LAG[NU] = {DRIVE_LAG};
/* the drive's state: the commands in flight (oldest first), the set point and the lag state */
static double queue[DELAY_N + 2][NU], set_point[NU], applied_now[NU];
static int queued;

/* lag_response and lag_integral of models.actuation, the same operations */
static double lag_response(double a0, double r0, double slope, double t, double tc)
{
    return a0 + slope * t + (a0 - r0 + slope * tc) * expm1(-t / tc);
}

static double lag_integral(double a0, double r0, double slope, double t, double tc)
{
    return (a0 * t + 0.5 * slope * t * t + (a0 - r0 + slope * tc) * (-tc * expm1(-t / tc) - t));
}

/* one piece of a sample (Drive._hold's segment): its torque integrated on x, its share of the mean */
static void piece(double *x, double length, const double *r0, const double *r1, const double *slope,
                  const double *d, const double *params, double dt, double *mean, casadi_int *iw, double *w)
{
    double p[4 * NU + 1 + NP + 1], a0[NU], v[NU], x_next[NX];
    int i;
    (void)params;
    (void)iw;
    (void)w;
    for (i = 0; i < NU; ++i) {
        a0[i] = HAS_LAG ? applied_now[i] : r0[i];
        applied_now[i] = HAS_LAG ? lag_response(a0[i], r0[i], slope[i], length, LAG[i]) : r1[i];
        if (HAS_LAG) mean[i] += lag_integral(a0[i], r0[i], slope[i], length, LAG[i]) / dt;
        else mean[i] += (r0[i] + 0.5 * slope[i] * length) * (length / dt);
    }
#if DRIVE == 1  /* a whole-sample delay only: the ideal plant's step with an older command */
    (void)p;
    (void)a0;
    for (i = 0; i < NU; ++i) v[i] = r0[i] + d[i];
    DRIVE_HOLD_STEP(x, v, x_next);
#else
    (void)v;
    for (i = 0; i < NU; ++i) {
        p[i] = a0[i];
        p[NU + i] = r0[i];
        p[2 * NU + i] = slope[i];
        p[3 * NU + i] = d[i];
    }
    p[4 * NU] = length;
    for (i = 0; i < NP; ++i) p[4 * NU + 1 + i] = params[i];
    DRIVE_SEGMENT_STEP(x, p, x_next);
#endif
    memcpy(x, x_next, sizeof x_next);
}

/* a hold of target over duration (Drive._hold): the rate-limited set point's pieces, between its kinks */
static void hold(double *x, double duration, const double *target, const double *d, const double *params,
                 double dt, double *mean, casadi_int *iw, double *w)
{
    double gap[NU], reach[NU], kinks[NU + 1], r0[NU], r1[NU], slope[NU], t0 = 0.0, t1;
    int i, j, n = 0;
    if (!HAS_RATE) {
        for (i = 0; i < NU; ++i) slope[i] = 0.0;
        piece(x, duration, target, target, slope, d, params, dt, mean, iw, w);
        for (i = 0; i < NU; ++i) set_point[i] = target[i];
        return;
    }
    for (i = 0; i < NU; ++i) {
        gap[i] = target[i] - set_point[i];
        reach[i] = fabs(gap[i]) / RATE[i];  /* when this input's set point meets the target */
        if (reach[i] > 0.0 && reach[i] < duration) kinks[n++] = reach[i];
    }
    for (i = 1; i < n; ++i)  /* sorted, each once: sorted(set(...)) */
        for (j = i; j > 0 && kinks[j - 1] > kinks[j]; --j) {
            double swap = kinks[j];
            kinks[j] = kinks[j - 1];
            kinks[j - 1] = swap;
        }
    for (i = j = 0; i < n; ++i)
        if (j == 0 || kinks[i] != kinks[j - 1]) kinks[j++] = kinks[i];
    n = j;
    kinks[n++] = duration;
    for (j = 0; j < n; ++j) {
        t1 = kinks[j];
        for (i = 0; i < NU; ++i) {
            slope[i] = reach[i] > t0 ? (gap[i] > 0 ? RATE[i] : (gap[i] < 0 ? -RATE[i] : 0.0)) : 0.0;
            r0[i] = set_point[i];
            r1[i] = reach[i] <= t1 ? target[i] : set_point[i] + slope[i] * (t1 - t0);
        }
        piece(x, t1 - t0, r0, r1, slope, d, params, dt, mean, iw, w);
        for (i = 0; i < NU; ++i) set_point[i] = r1[i];
        t0 = t1;
    }
}

/* Drive.advance and Plant.step: command u (clipped) for the next sample, disturbance d at the wheels */
static void drive_step(double *x, const double *u, const double *d, const double *params, double dt,
                       double *mean, casadi_int *iw, double *w)
{
    int i, j;
    if (!queued) {  /* the first command after a reset: held before it, as if forever */
        for (j = 0; j <= DELAY_N; ++j) memcpy(queue[j], u, sizeof queue[j]);
        memcpy(set_point, u, sizeof set_point);
        memcpy(applied_now, u, sizeof applied_now);
        queued = DELAY_N + 1;
    }
    if (queued == DELAY_N + 2) {  /* the oldest leaves */
        for (j = 0; j <= DELAY_N; ++j) memcpy(queue[j], queue[j + 1], sizeof queue[j]);
        --queued;
    }
    memcpy(queue[queued++], u, sizeof queue[0]);
    for (i = 0; i < NU; ++i) mean[i] = 0.0;
    if (DELAY_F > 0.0) {  /* u_{k-n-1} over the first f dt, u_{k-n} over the rest */
        double first = DELAY_F * dt;
        hold(x, first, queue[0], d, params, dt, mean, iw, w);
        hold(x, dt - first, queue[1], d, params, dt, mean, iw, w);
    } else {
        hold(x, dt, queue[1], d, params, dt, mean, iw, w);
    }
}
#endif
"""


def drive_defines(drive: Drive | None, parameters: int = 0) -> str:
    """The C macros of ``drive`` for :data:`DRIVE_SOURCE` (None: the ideal drive), exactly its doubles.

    ``DRIVE`` is 0 (ideal), 1 (a whole-sample delay only: every sample one hold of a past command) or 2
    (pieces of a sample by ``DRIVE_SEGMENT_STEP``); ``parameters``: how many open parameters the plant
    takes after a piece's p (``NP``).
    """
    if drive is None or drive.ideal:
        mode, n, f, rate, lag = 0, 0, 0.0, None, None
    else:
        mode = 1 if drive.holds else 2
        n, f = drive.delay_samples, drive.delay_fraction
        rate, lag = drive.torque_rate_limit, drive.actuator_time_constant
    nu = 1 if drive is None else drive.nu

    def values(arr: np.ndarray | None, default: float) -> str:
        return ", ".join(repr(float(v)) for v in (np.full(nu, default) if arr is None else arr))

    return "\n".join([f"#define DRIVE {mode}", f"#define DELAY_N {n}", f"#define DELAY_F {f!r}",
                      f"#define HAS_RATE {int(rate is not None)}", f"#define HAS_LAG {int(lag is not None)}",
                      f"#define NP {int(parameters)}", f"#define DRIVE_RATE {values(rate, 0.0)}",
                      f"#define DRIVE_LAG {values(lag, 1.0)}"]) + "\n"


def plant_functions(name: str, model: ReducedModel, dt: float, substeps: int, drive: Drive | None = None
                    ) -> list[ca.Function]:
    """The example plant's Functions for ``<name>_plant.c``: ``<name>_plant`` ``(x, u) -> x_next`` (RK4 with
    ``substeps``) and, with a drive that splits samples into pieces, ``<name>_plant_segment`` ``(x0, p) -> xf``
    (:func:`models.integrate.drive_segment_map`, for ``DRIVE_SEGMENT_STEP``)."""
    x, u = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu)
    plant = discrete_map(model, dt, "rk4", substeps)
    out = [ca.Function(f"{name}_plant", [x, u], [plant(x, u)], ["x", "u"], ["x_next"])]
    if drive is not None and not drive.holds:
        segment = drive_segment_map(model, drive.actuator_time_constant, "rk4", substeps)
        p = ca.SX.sym("p", segment.size1_in(1))
        out.append(ca.Function(f"{name}_plant_segment", [x, p], [segment(x, p)], ["x0", "p"], ["xf"]))
    return out


def main_source(name: str, ix: int, iy: int, heading: int, dt: float, drive: Drive | None = None) -> str:
    """The text of ``main.c`` for the export ``name`` (position states ``ix``, ``iy``, heading ``heading``).

    ``<name>_main [--evict MB] [steps [dx dy dphi]]``: starts at the reference state at t = 0 moved by
    (dx, dy, dphi) (default 300 steps from (0.05, -0.05, 0.2)), steps the controller and the plant, prints
    the median, 95th percentile and largest time of a step (``clock_gettime``, monotonic clock), the
    failures and the final position error; exit status 0 when no call returned an error.

    ``--evict MB``: then the same closed loop again (after ``<name>_reset``) with ``MB`` megabytes of a
    buffer written between two steps, and its step times on a line ``evicted step time (MB MB written
    between steps): median ...``: the step with the caches another program's work leaves (what a robot's
    computer running other work between two control steps sees), beside the tight loop's, then that loop's
    failures and final position error (the tight loop's: the caches change no number).

    ``drive``: the plant's drive (:data:`DRIVE_SOURCE`; ``<name>_plant.c`` then holds
    :func:`plant_functions` with it), so that the plant acts as :class:`models.Plant` with that drive
    does; None (or an ideal drive): the command is applied at once.
    """
    with_drive = drive is not None and not drive.ideal
    up = name.upper()
    drive_macros = "" if not with_drive else (
        f"#define NX {up}_NX\n#define NU {up}_NU\n" + drive_defines(drive)
        + f"#define DRIVE_HOLD_STEP(x, v, out) eval({name}_plant, x, v, out, iw, w)\n"
        + f"#define DRIVE_SEGMENT_STEP(x, p, out) eval({name}_plant_segment, x, p, out, iw, w)\n")
    # each #undef first: a harness that includes <name>.c in place of <name>.h has the step's macros by then
    drive_text = "" if not with_drive else (
        "".join(f"#undef {macro}\n" for macro in re.findall(r"^#define (\w+)", drive_macros, re.M))
        + drive_macros + DRIVE_SOURCE + "\n")
    segment_work = (f"    {name}_plant_segment_work(&sz_arg, &sz_res, &sz_iw_seg, &sz_w_seg);\n"
                    "    if (sz_w_seg > sz_w) sz_w = sz_w_seg;\n    if (sz_iw_seg > sz_iw) sz_iw = sz_iw_seg;\n"
                    if drive is not None and not drive.holds else "")
    # the plant through the drive: a zero load at the wheels, the applied torque's mean (not printed)
    drive_declarations = "" if not with_drive else (
        f"    double no_load[{up}_NU] = {{0.0}}, mean[{up}_NU];\n    (void)x_next;\n")
    segment_declarations = "" if drive is None or drive.holds else "    casadi_int sz_iw_seg = 0, sz_w_seg = 0;\n"
    plant_step = (f"        eval({name}_plant, x, u, x_next, iw, w);\n"
                  f"        for (int i = 0; i < {up}_NX; ++i) x[i] = x_next[i];\n")
    if with_drive:
        plant_step = "        drive_step(x, u, no_load, NULL, DT, mean, iw, w);\n"
    restart_drive = "    queued = 0;  /* the drive starts again */\n" if with_drive else ""
    return f"""/* main.c: the closed loop of {name} against the exported RK4 plant (written by mpc.export).
   usage: {name}_main [--evict MB] [steps [dx dy dphi]] */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "{name}.h"
#include "{name}_plant.h"

#define DT {dt!r}

static double now(void)
{{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}}

static int by_value(const void *a, const void *b)
{{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}}

/* one generated Function of {name}_plant.c: out = f(in0, in1) */
static int eval(int (*f)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int),
                const double *in0, const double *in1, double *out, casadi_int *iw, double *w)
{{
    const casadi_real *arg[2];
    casadi_real *res[1];
    arg[0] = in0;
    arg[1] = in1;
    res[0] = out;
    return f(arg, res, iw, w, 0);
}}

/* the median, 95th percentile and largest of times[0 .. steps) (sorted here), in us */
static void print_times(const char *label, double *times, int steps)
{{
    qsort(times, (size_t)steps, sizeof(double), by_value);
    printf("%s: median %.2f us, p95 %.2f us, max %.2f us\\n", label, 1e6 * times[steps / 2],
           1e6 * times[(int)(0.95 * (steps - 1))], 1e6 * times[steps - 1]);
}}

{drive_text}/* the closed loop from the offset start: each step's time into times; evict > 0 bytes of buffer written
   between two steps (outside the timed call). Returns 0, or 1 after a step's error (printed). */
static int closed_loop({name}_mem *m, int steps, const double *offset, volatile unsigned char *buffer,
                       size_t evict, double *times, int *failures, double *error, casadi_int *iw, double *w)
{{
    double x[{up}_NX], x_next[{up}_NX], x_ref[{up}_NX], u[{up}_NU], t = 0.0;
{drive_declarations}    {name}_info info;
    size_t b;
    int k;
{restart_drive}    eval({name}_reference, &t, NULL, x, iw, w);
    x[{ix}] += offset[0];
    x[{iy}] += offset[1];
    x[{heading}] += offset[2];
    for (k = 0; k < steps; ++k) {{
        double t0, t1;
        int err;
        for (b = 0; b < evict; b += 64) buffer[b] = (unsigned char)(buffer[b] + 1);
        t = k * DT;
        t0 = now();
        err = {name}_step(m, x, t, u, &info);
        t1 = now();
        if (err) {{
            fprintf(stderr, "step %d: error %d: %s\\n", k, err, info.message);
            return 1;
        }}
        times[k] = t1 - t0;
        *failures = info.failures;
{plant_step}    }}
    t = steps * DT;
    eval({name}_reference, &t, NULL, x_ref, iw, w);
    *error = hypot(x[{ix}] - x_ref[{ix}], x[{iy}] - x_ref[{iy}]);
    return 0;
}}

int main(int argc, char **argv)
{{
    int first = argc > 2 && strcmp(argv[1], "--evict") == 0 ? 3 : 1;  /* the first positional argument */
    double evict_mb = first == 3 ? atof(argv[2]) : 0.0;
    int steps = argc > first ? atoi(argv[first]) : 300;
    double offset[3] = {{0.05, -0.05, 0.2}};
    double *times, error;
    casadi_int sz_arg, sz_res, sz_iw, sz_w, sz_w_ref, *iw;
    double *w;
    unsigned char *buffer = NULL;
    size_t evict = 0;
{segment_declarations}    {name}_mem *m;
    int k, failures = 0;
    if (steps < 1) {{
        fprintf(stderr, "steps must be a positive integer\\n");
        return 2;
    }}
    if (first == 3 && !(evict_mb > 0.0 && evict_mb <= 4096.0)) {{
        fprintf(stderr, "--evict takes the megabytes written between two steps (0 < MB <= 4096)\\n");
        return 2;
    }}
    for (k = 0; k < 3 && argc > first + 1 + k; ++k) offset[k] = atof(argv[first + 1 + k]);
    {name}_plant_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    {name}_reference_work(&sz_arg, &sz_res, &sz_iw, &sz_w_ref);
{segment_work}    if (sz_w_ref > sz_w) sz_w = sz_w_ref;
    iw = (casadi_int *)malloc(sizeof(casadi_int) * (size_t)(sz_iw + 1));
    w = (double *)malloc(sizeof(double) * (size_t)(sz_w + 1));
    times = (double *)malloc(sizeof(double) * (size_t)steps);
    if (evict_mb > 0.0) {{
        evict = (size_t)(evict_mb * 1048576.0);
        buffer = (unsigned char *)calloc(evict, 1);
    }}
    m = {name}_create();
    if (!iw || !w || !times || !m || (evict && !buffer)) {{
        fprintf(stderr, "out of memory\\n");
        return 1;
    }}
    if (closed_loop(m, steps, offset, buffer, 0, times, &failures, &error, iw, w)) return 1;
    printf("{name}: %d steps of %g s\\n", steps, DT);
    print_times("step time", times, steps);
    printf("failures: %d\\n", failures);
    printf("final position error: %.6g m\\n", error);
    if (evict) {{
        char label[80];
        {name}_reset(m);
        if (closed_loop(m, steps, offset, buffer, evict, times, &failures, &error, iw, w)) return 1;
        snprintf(label, sizeof label, "evicted step time (%g MB written between steps)", evict_mb);
        print_times(label, times, steps);
        printf("evicted failures: %d\\n", failures);
        printf("evicted final position error: %.6g m\\n", error);
    }}
    {name}_free(m);
    free(buffer);
    free(times);
    free(iw);
    free(w);
    return 0;
}}
"""
