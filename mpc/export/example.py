"""The C example of an export (``main.c``): the closed loop against the exported RK4 plant, with timing."""

from __future__ import annotations

__all__ = ["main_source"]


def main_source(name: str, ix: int, iy: int, heading: int, dt: float) -> str:
    """The text of ``main.c`` for the export ``name`` (position states ``ix``, ``iy``, heading ``heading``).

    ``<name>_main [steps [dx dy dphi]]``: starts at the reference state at t = 0 moved by (dx, dy, dphi)
    (default 300 steps from (0.05, -0.05, 0.2)), steps the controller and the plant, prints the median,
    95th percentile and largest time of a step (``clock_gettime``, monotonic clock), the failures and the
    final position error; exit status 0 when no call returned an error.
    """
    return f"""/* main.c: the closed loop of {name} against the exported RK4 plant (written by mpc.export).
   usage: {name}_main [steps [dx dy dphi]] */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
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

int main(int argc, char **argv)
{{
    int steps = argc > 1 ? atoi(argv[1]) : 300;
    double offset[3] = {{0.05, -0.05, 0.2}};
    double x[{name.upper()}_NX], x_next[{name.upper()}_NX], x_ref[{name.upper()}_NX], u[{name.upper()}_NU];
    double *times, t = 0.0, error;
    casadi_int sz_arg, sz_res, sz_iw, sz_w, sz_w_ref, *iw;
    double *w;
    {name}_info info;
    {name}_mem *m;
    int k, failures = 0;
    if (steps < 1) {{
        fprintf(stderr, "steps must be a positive integer\\n");
        return 2;
    }}
    for (k = 0; k < 3 && argc > 2 + k; ++k) offset[k] = atof(argv[2 + k]);
    {name}_plant_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    {name}_reference_work(&sz_arg, &sz_res, &sz_iw, &sz_w_ref);
    if (sz_w_ref > sz_w) sz_w = sz_w_ref;
    iw = (casadi_int *)malloc(sizeof(casadi_int) * (size_t)(sz_iw + 1));
    w = (double *)malloc(sizeof(double) * (size_t)(sz_w + 1));
    times = (double *)malloc(sizeof(double) * (size_t)steps);
    m = {name}_create();
    if (!iw || !w || !times || !m) {{
        fprintf(stderr, "out of memory\\n");
        return 1;
    }}
    eval({name}_reference, &t, NULL, x, iw, w);
    x[{ix}] += offset[0];
    x[{iy}] += offset[1];
    x[{heading}] += offset[2];
    for (k = 0; k < steps; ++k) {{
        double t0, t1;
        int err;
        t = k * DT;
        t0 = now();
        err = {name}_step(m, x, t, u, &info);
        t1 = now();
        if (err) {{
            fprintf(stderr, "step %d: error %d: %s\\n", k, err, info.message);
            return 1;
        }}
        times[k] = t1 - t0;
        failures = info.failures;
        eval({name}_plant, x, u, x_next, iw, w);
        for (int i = 0; i < {name.upper()}_NX; ++i) x[i] = x_next[i];
    }}
    t = steps * DT;
    eval({name}_reference, &t, NULL, x_ref, iw, w);
    error = hypot(x[{ix}] - x_ref[{ix}], x[{iy}] - x_ref[{iy}]);
    qsort(times, (size_t)steps, sizeof(double), by_value);
    printf("{name}: %d steps of %g s\\n", steps, DT);
    printf("step time: median %.2f us, p95 %.2f us, max %.2f us\\n", 1e6 * times[steps / 2],
           1e6 * times[(int)(0.95 * (steps - 1))], 1e6 * times[steps - 1]);
    printf("failures: %d\\n", failures);
    printf("final position error: %.6g m\\n", error);
    {name}_free(m);
    free(times);
    free(iw);
    free(w);
    return 0;
}}
"""
