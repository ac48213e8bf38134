"""Counting the allocations of an exported controller's steps (the C exports' tests).

The harness links an export (its ``ctl`` library objects and the example's RK4 plant ``ctl_plant.c``) with
malloc, calloc, realloc and free wrapped (``-Wl,--wrap=...``), creates a controller, then runs 1,000
closed-loop steps from the offset start and prints the calls counted in create, the calls counted in the
steps and the steps that returned SOLVED.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

COUNTING_HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include "ctl.h"
#include "ctl_plant.h"
static long calls = 0;
static int counting = 0;
void *__real_malloc(size_t n);
void *__real_calloc(size_t k, size_t n);
void *__real_realloc(void *p, size_t n);
void __real_free(void *p);
void *__wrap_malloc(size_t n) { calls += counting; return __real_malloc(n); }
void *__wrap_calloc(size_t k, size_t n) { calls += counting; return __real_calloc(k, n); }
void *__wrap_realloc(void *p, size_t n) { calls += counting; return __real_realloc(p, n); }
void __wrap_free(void *p) { calls += counting; __real_free(p); }
int main(void)
{
    double x[CTL_NX], x_next[CTL_NX], u[CTL_NU], w[4096], t = 0.0;
    casadi_int iw[64];
    const casadi_real *arg[2];
    casadi_real *res[1];
    ctl_info info;
    long created;
    int k, solved = 0;
    ctl_mem *m;
    counting = 1;
    m = ctl_create();
    created = calls;
    calls = 0;
    arg[0] = &t; res[0] = x;
    ctl_reference(arg, res, iw, w, 0);
    x[0] += 0.05; x[1] -= 0.05; x[2] += 0.2;
    for (k = 0; k < 1000; ++k) {
        if (ctl_step(m, x, k * DT_STEP, u, &info)) return 2;
        solved += info.status == CTL_SOLVED;
        arg[0] = x; arg[1] = u; res[0] = x_next;
        ctl_plant(arg, res, iw, w, 0);
        for (int i = 0; i < CTL_NX; ++i) x[i] = x_next[i];
    }
    counting = 0;
    ctl_free(m);
    printf("%ld %ld %d\n", created, calls, solved);
    return 0;
}
"""


def count_allocations(folder: Path, exe: Path) -> tuple[int, int, int]:
    """Build the harness against the export in ``folder`` (its objects built) into ``exe`` and run it:
    (allocations in create, allocations in 1,000 steps, steps SOLVED)."""
    manifest = json.loads((folder / "export.json").read_text())
    (folder / "count.c").write_text(COUNTING_HARNESS.replace("DT_STEP", repr(manifest["dt"])))
    wrap = "-Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=free"
    includes = [f"-I{d}" for d in manifest.get("includes", [])]
    subprocess.run(["cc", "-std=c99", "-O1", "-Wall", "-Wextra", "-Werror", *includes, wrap, "-o", str(exe),
                    "count.c", "ctl_plant.c", *(f[:-2] + ".o" for f in manifest["sources"]), "-lm"],
                   cwd=folder, check=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()
    created, calls, solved = (int(v) for v in out)
    return created, calls, solved


def export_scenarios(root: Path, scenarios: dict, horizon: int, flags: tuple[str, ...]) -> dict:
    """``{case: (the Python RTI, the scenario, its built export folder)}`` for ``scenarios`` ({case:
    Scenario}): each scenario's ``NonlinearMPC(..., solver="rti")`` at ``horizon``, exported as ``ctl`` into
    ``root / case`` and built with ``flags``."""
    import dataclasses

    from mpc import NonlinearMPC
    from mpc.export import build_export

    out = {}
    for case, scenario in scenarios.items():
        config = dataclasses.replace(scenario.mpc_config(), horizon=horizon)
        ctrl = NonlinearMPC(scenario.controller_model(), scenario.path(), config, solver="rti")
        folder = ctrl.export_c(root / case, name="ctl")
        build_export(folder, flags)
        out[case] = (ctrl, scenario, folder)
    return out


def assert_same_closed_loop(ctrl, scenario, folder, duration: float):
    """Run ``scenario`` with the Python controller and with the compiled export in ``folder`` (or a
    :class:`mpc.CompiledController` already loaded): the torques equal to 1e-9 N m, the same statuses and
    failure counts. Returns the Python run."""
    import numpy as np

    from experiments.scenarios import run_scenario
    from mpc import CompiledController

    py = run_scenario(scenario, ctrl, duration=duration)
    compiled = folder if isinstance(folder, CompiledController) else CompiledController(folder)
    c = run_scenario(scenario, compiled, duration=duration)
    assert np.abs(np.asarray(c.u_command) - np.asarray(py.u_command)).max() <= 1e-9
    assert list(c.status) == list(py.status)
    assert c.failures == py.failures
    return py


def cmake_build(folder: Path, build: bool = True) -> bool:
    """Configure the export in ``folder`` with its CMakeLists.txt into ``folder / "cmake-build"`` and, with
    ``build``, build its targets (the libraries and the example, at the flags it sets: -O2); False (nothing
    done) where ``cmake`` is not on PATH (CI has it)."""
    if shutil.which("cmake") is None:
        return False
    out = folder / "cmake-build"
    subprocess.run(["cmake", "-S", str(folder), "-B", str(out)], check=True, capture_output=True)
    if build:
        subprocess.run(["cmake", "--build", str(out), "-j", "2"], check=True, capture_output=True)
    return True



LOOP_PROBE = r"""
#include "ctl.c"
/* the loop form's outputs on given inputs (the fused Functions' arguments; sizes: their outputs' sizes),
 * concatenated: a fused step's (clamped 0 / 1), resolve's (resolve 1) or an unclamped step's QP data (resolve 2,
 * the preparation's outputs); 0 when the export has no loop form */
int ctl_loop_probe(int shifted, int clamped, int resolve, const double *const *args, const int *sizes, int n_out,
                   double *out)
{
#if HAS_LOOP && HAS_CLAMPED
    ctl_mem *m = ctl_create();
    double *const *outputs;
    int k;
    if (!m) return -1;
    if (resolve == 2) {  /* an unclamped step's QP data (the preparation Function's outputs, PREP_OUTPUTS) */
        loop_step(m, shifted, 0, args);
        loop_qp_data(m);
        m->lp_resolve_out[0] = m->lp_w_lin; m->lp_resolve_out[1] = m->lp_H; m->lp_resolve_out[2] = m->lp_q;
        m->lp_resolve_out[3] = m->lp_A; m->lp_resolve_out[4] = m->lp_gfull;
        outputs = m->lp_resolve_out;
        for (k = 0; k < 5 && k < n_out; ++k) {
            memcpy(out, outputs[k], sizeof(double) * sizes[k]);
            out += sizes[k];
        }
        {
            double *rest[4];
            rest[0] = &m->lp_f; rest[1] = m->lp_ref_angles; rest[2] = m->lp_pgains[0]; rest[3] = m->lp_ref;
            for (k = 5; k < n_out; ++k) {
                memcpy(out, rest[k - 5], sizeof(double) * sizes[k]);
                out += sizes[k];
            }
        }
        ctl_free(m);
        return 1;
    }
    if (resolve) {
        outputs = resolve_pass(m, args);
    } else {
        loop_step(m, shifted, clamped, args);
        outputs = m->lp_out;
    }
    for (k = 0; k < n_out; ++k) {
        memcpy(out, outputs[k], sizeof(double) * sizes[k]);
        out += sizes[k];
    }
    ctl_free(m);
    return 1;
#else
    (void)shifted; (void)clamped; (void)resolve; (void)args; (void)sizes; (void)n_out; (void)out;
    return 0;
#endif
}
"""


def loop_probe(folder: Path):
    """A shared library of the export in ``folder`` (built, named ``ctl``) with ``ctl_loop_probe(shifted,
    clamped, resolve, args, sizes, n_out, out)``: the step's loop form (``loop_step`` / ``resolve_pass`` of
    ``ctl.c``) on the fused Function's arguments ``args``, its ``n_out`` outputs (of ``sizes``) concatenated
    into ``out``. Returns the ctypes function."""
    import ctypes

    manifest = json.loads((folder / "export.json").read_text())
    (folder / "probe.c").write_text(LOOP_PROBE)
    objects = [f[:-2] + ".o" for f in manifest["sources"] if f != "ctl.c"]
    lib = folder / "libprobe.so"
    subprocess.run(["cc", "-std=c99", "-O0", "-Wall", "-Wextra", "-Werror", "-fPIC", "-shared", "-o", str(lib),
                    "probe.c", *objects, "-lm"], cwd=folder, check=True)
    probe = ctypes.CDLL(str(lib)).ctl_loop_probe
    dbl = ctypes.POINTER(ctypes.c_double)
    probe.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.POINTER(dbl), ctypes.POINTER(ctypes.c_int),
                      ctypes.c_int, dbl]
    probe.restype = ctypes.c_int
    return probe


#: Outputs the loop form computes with the fused Functions' operations in their order: the same bits (the
#: others, the plan, its cost, drift and rows' excess, to LOOP_RTOL: the cost's sums run in another order).
LOOP_BITWISE = {"w_lin", "A", "reference", "shift", "x_al", "next_active_set", "plan_jump", "H", "q", "g",
                "reference_angles", "gains", "changes", "kkt_violation"}
LOOP_RTOL = 1e-12


def assert_loop_form_equals(probe, f, args: list, shifted: int, clamped: int, resolve: int,
                            probe_args: list | None = None) -> None:
    """The Function ``f``'s outputs on ``args`` (CasADi) against the loop form's (``probe`` of :func:`loop_probe`
    on ``probe_args``, default ``args``): LOOP_BITWISE to the bit, the others to LOOP_RTOL."""
    import ctypes

    import casadi as ca
    import numpy as np

    def nonzeros(value):
        return np.array(ca.DM(value).nonzeros())

    arrays = [np.ascontiguousarray(np.atleast_1d(nonzeros(a) if isinstance(a, ca.DM) else np.asarray(a, float)))
              for a in (args if probe_args is None else probe_args)]  # (a sparse matrix: its nonzeros)
    dbl = ctypes.POINTER(ctypes.c_double)
    pointers = (dbl * len(arrays))(*[a.ctypes.data_as(dbl) for a in arrays])
    sizes = [f.nnz_out(i) for i in range(f.n_out())]
    out = np.zeros(sum(sizes))
    assert probe(shifted, clamped, resolve, pointers, (ctypes.c_int * len(sizes))(*sizes), len(sizes),
                 out.ctypes.data_as(dbl)) == 1
    for key, got, want in zip(f.name_out(), np.split(out, np.cumsum(sizes)[:-1]), f(*args)):
        want = nonzeros(want)
        if key in LOOP_BITWISE:
            assert np.array_equal(got, want), (f.name(), key, np.max(np.abs(got - want)))
        else:
            assert np.allclose(got, want, rtol=LOOP_RTOL, atol=1e-15), (f.name(), key, np.max(np.abs(got - want)))


def compile_with_step_included(folder: Path, level: str, obj: Path) -> subprocess.CompletedProcess:
    """Compile the export's ``main.c`` with ``ctl.c`` included in place of ``ctl.h`` (one translation unit, as a
    harness that sees the step's statics builds it) into ``obj`` at ``-std=c99 <level> -Wall -Wextra -Werror``;
    the finished compiler run (its stderr holds any warning)."""
    manifest = json.loads((folder / "export.json").read_text())
    main = (folder / "main.c").read_text()
    if main.count('#include "ctl.h"\n') != 1:
        raise ValueError(f"{folder / 'main.c'} does not include ctl.h once")
    unity = obj.with_suffix(".c")
    unity.write_text(main.replace('#include "ctl.h"\n', '#include "ctl.c"\n'))
    includes = [f"-I{folder / d}" for d in (".", *manifest.get("includes", []))]
    return subprocess.run(["cc", "-std=c99", level, "-Wall", "-Wextra", "-Werror", *includes, "-c", str(unity),
                           "-o", str(obj)], capture_output=True, text=True)
