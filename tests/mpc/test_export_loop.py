"""The exported RTI step in loop form (mpc.export.loop_c, loop_step.c.in): on real inputs its outputs equal
the fused Functions' (whole, whole_shifted) that it replaces, in their layouts, and the configurations it does
not cover keep the fused Functions.

The loop form's C (``loop_step`` of the export's ``ctl.c``) is called through a probe library of the export
harness (:func:`tests.mpc.export_harness.loop_probe`); the fused Functions are evaluated by CasADi. The inputs
are those of a closed loop's second step: the plan, Jacobians and reference of a cold first step, a measurement
near its stage 1.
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
BITWISE = ("w_lin", "A", "reference", "shift", "x_al", "next_active_set", "plan_jump")


def _controller(name: str) -> NonlinearMPC:
    s = SCENARIOS[name]
    config = dataclasses.replace(s.mpc_config(), horizon=HORIZON)
    return NonlinearMPC(s.controller_model(), s.path(), config, solver="rti")


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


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
    x0 = np.array(fns.whole(np.zeros(lay.nw), t - dt, 1.0, np.zeros(lay.nx), np.zeros(lay.nu),
                            fns.horizon_reference(t - 2 * dt))[FUSED_OUTPUTS.index("w_lin")]).ravel()[:lay.nx]
    first = fns.whole(np.zeros(lay.nw), t - dt, 1.0, x0 + 0.01, np.zeros(lay.nu), fns.horizon_reference(t - 2 * dt))
    w_prev, A_prev, ref_prev = (np.array(ca.DM(first[FUSED_OUTPUTS.index(k)]).nonzeros())
                                for k in ("w", "A", "reference"))
    x = w_prev[fns.transcription.xi[1]] + np.linspace(-0.01, 0.02, lay.nx)
    s_off = np.full(lay.nu, 0.003)
    sizes = [fns.whole.nnz_out(i) for i in range(len(FUSED_OUTPUTS))]
    for shifted in (0, 1):
        fused = fns.whole_shifted(w_prev, t, 0.0, x, s_off, A_prev, ref_prev) if shifted else \
            fns.whole(w_prev, t, 0.0, x, s_off, ref_prev)
        out = np.zeros(sum(sizes))
        assert probe(shifted, _ptr(w_prev), t, 0.0, _ptr(x), _ptr(s_off), _ptr(A_prev), _ptr(ref_prev), _ptr(out)) == 1
        parts = np.split(out, np.cumsum(sizes)[:-1])
        for key, got, want in zip(FUSED_OUTPUTS, parts, fused):
            want = np.array(ca.DM(want).nonzeros())  # (A: its nonzeros, A_sp order)
            if key in BITWISE:
                assert np.array_equal(got, want), (shifted, key, np.max(np.abs(got - want)))
            else:  # the plan and its checks: the same algebra, the sums of the cost in another order
                assert np.allclose(got, want, rtol=1e-12, atol=1e-15), (shifted, key, np.max(np.abs(got - want)))
        w = parts[FUSED_OUTPUTS.index("w")]
        assert np.max(np.abs(w - np.array(fused[FUSED_OUTPUTS.index("w")]).ravel())) <= 1e-13
        assert not np.array_equal(w, parts[0])  # (the sweep moved the plan: a real comparison)


def test_the_configurations_the_loop_form_does_not_cover_keep_the_fused_functions():
    for name, covered in (("offset", True), ("car_offset", True), ("obstacle", False), ("rate_limit", False)):
        ctrl = _controller(name)
        fns = build_functions(ctrl.problem, {**ctrl.backend.values, "codegen": False}, ctrl.backend.options)
        reason = uncovered(ctrl, fns, drive_of(ctrl))
        assert (reason is None) == covered, (name, reason)
