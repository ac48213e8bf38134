"""The exported RTI step in loop form (mpc.export.loop_c, loop_step.c.in): on real inputs its outputs equal
those of the fused Functions it replaces (whole, whole_shifted, whole_clamped, whole_clamped_shifted, resolve),
in their layouts, and the configurations it does not cover keep the fused Functions.

The loop form's C (``loop_step`` / ``resolve_pass`` of the export's ``ctl.c``) is called through a probe library
of the export harness (:func:`tests.mpc.export_harness.loop_probe`); the fused Functions are evaluated by
CasADi. The inputs are those of a closed loop's second step: the plan, Jacobians and reference of a cold first
step, a measurement near its stage 1, an active set with inputs on both bounds.
"""

from __future__ import annotations

import ctypes
import dataclasses

import casadi as ca
import numpy as np
import pytest

from experiments.scenarios import SCENARIOS
from mpc import NonlinearMPC
from mpc.backends.rti import FUSED_OUTPUTS, build_functions
from mpc.export import build_export
from mpc.export.loop_c import uncovered
from mpc.export.rti_c import drive_of

from .export_harness import loop_probe

HORIZON = 3
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")
#: Outputs the loop form computes with the fused Functions' operations in their order: the same bits.
BITWISE = {"w_lin", "A", "reference", "shift", "x_al", "next_active_set", "plan_jump", "H", "q", "g",
           "reference_angles", "gains", "changes", "kkt_violation"}
#: The others (the plan, its cost, drift and rows' excess: the cost's sums in another order, the plan's to the
#: last bit here) to this relative tolerance.
RTOL = 1e-12


def _controller(name: str) -> NonlinearMPC:
    s = SCENARIOS[name]
    config = dataclasses.replace(s.mpc_config(), horizon=HORIZON)
    return NonlinearMPC(s.controller_model(), s.path(), config, solver="rti")


def _nonzeros(value) -> np.ndarray:
    return np.array(ca.DM(value).nonzeros())


def _compare(probe, f: ca.Function, args: list, shifted: int, clamped: int, resolve: int) -> None:
    """``f``'s outputs on ``args`` (CasADi) against the loop form's (the probe)."""
    arrays = [np.ascontiguousarray(np.atleast_1d(_nonzeros(a) if isinstance(a, ca.DM) else np.asarray(a, float)))
              for a in args]  # (a sparse matrix: its nonzeros)
    dbl = ctypes.POINTER(ctypes.c_double)
    pointers = (dbl * len(arrays))(*[a.ctypes.data_as(dbl) for a in arrays])
    sizes = [f.nnz_out(i) for i in range(f.n_out())]
    out = np.zeros(sum(sizes))
    assert probe(shifted, clamped, resolve, pointers, (ctypes.c_int * len(sizes))(*sizes), len(sizes),
                 out.ctypes.data_as(dbl)) == 1
    fused = f(*args)
    for key, got, want in zip(f.name_out(), np.split(out, np.cumsum(sizes)[:-1]), fused):
        want = _nonzeros(want)
        if key in BITWISE:
            assert np.array_equal(got, want), (f.name(), key, np.max(np.abs(got - want)))
        else:
            assert np.allclose(got, want, rtol=RTOL, atol=1e-15), (f.name(), key, np.max(np.abs(got - want)))


@pytest.mark.parametrize("name", ["offset", "car_offset"])
def test_the_loop_form_equals_the_fused_functions(tmp_path, name):
    ctrl = _controller(name)
    folder = ctrl.export_c(tmp_path / name, name="ctl")
    build_export(folder, FLAGS)
    probe = loop_probe(folder)
    be = ctrl.backend
    fns = build_functions(ctrl.problem, {**be.values, "codegen": False}, be.options)
    lay, dt = fns.transcription.layout, ctrl.problem.config.dt
    t = 0.5
    zero_w, zero_u, ref_0 = np.zeros(lay.nw), np.zeros(lay.nu), fns.horizon_reference(t - 2 * dt)
    x0 = _nonzeros(fns.whole(zero_w, t - dt, 1.0, np.zeros(lay.nx), zero_u, ref_0)[0])[:lay.nx]
    first = fns.whole(zero_w, t - dt, 1.0, x0 + 0.01, zero_u, ref_0)
    w_prev, A_prev, ref_prev = (_nonzeros(first[FUSED_OUTPUTS.index(k)]) for k in ("w", "A", "reference"))
    x = w_prev[fns.transcription.xi[1]] + np.linspace(-0.01, 0.02, lay.nx)
    s_off = np.full(lay.nu, 0.003)
    act = np.resize([1.0, 0.0, 0.0, -1.0], lay.N * lay.nu)
    _compare(probe, fns.whole, [w_prev, t, 0.0, x, s_off, ref_prev], 0, 0, 0)
    _compare(probe, fns.whole, [w_prev, t, 1.0, x, s_off, ref_prev], 0, 0, 0)
    _compare(probe, fns.whole_shifted, [w_prev, t, 0.0, x, s_off, A_prev, ref_prev], 1, 0, 0)
    _compare(probe, fns.whole_clamped, [w_prev, t, 0.0, x, s_off, act, ref_prev], 0, 1, 0)
    _compare(probe, fns.whole_clamped_shifted, [w_prev, t, 0.0, x, s_off, act, A_prev, ref_prev], 1, 1, 0)
    p = fns.prep(w_prev, t, 0.0, ref_prev)  # (w_lin, H, q, A, g, cost_lin, reference_angles, gains, reference)
    _compare(probe, fns.resolve, [act, p[7], p[1], p[2], x, p[0], p[5], s_off, p[3], p[4]], 0, 0, 1)


def test_the_configurations_the_loop_form_does_not_cover_keep_the_fused_functions():
    for name, covered in (("offset", True), ("car_offset", True), ("obstacle", False), ("rate_limit", False)):
        ctrl = _controller(name)
        fns = build_functions(ctrl.problem, {**ctrl.backend.values, "codegen": False}, ctrl.backend.options)
        reason = uncovered(ctrl, fns, drive_of(ctrl))
        assert (reason is None) == covered, (name, reason)
