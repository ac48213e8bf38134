"""The RTI export's C texts and the Python that builds its Functions, each from one source (mpc.export.rti_c,
loop_c, drive_c): the step is its C texts joined whole at their marks, and the pieces it takes from elsewhere
equal their sources: the drive's Functions Python's DeadTime prediction, the sparse QP the one the module
builds, the loop form's guess the transcription's, its stage Jacobian the chain rule's AD.

Exports here are written, not built (a second each at N = 3); the closed loops are test_export*.py's.
"""

from __future__ import annotations

import dataclasses
import re
from importlib import resources

import casadi as ca
import numpy as np
import pytest

from experiments.scenarios import SCENARIOS
from models import car_like, diff_drive, discrete_map, scaled_discrete_map_jacobian
from mpc import NonlinearMPC
from mpc.actuation import DeadTime
from mpc.backends.rti import build_functions
from mpc.backends.rti.sparse_qp import sparse_qp_functions
from mpc.export.drive_c import cold_start_function, dead_time_function, drive_of
from mpc.export.loop_c import LOOP_KERNELS, loop_form
from mpc.export.rti_c import export_rti, sparse_qp_of

from .export_harness import compile_with_step_included

HORIZON = 3
DT = 0.033
MARKS = r"@(?:loop|qp|solve|drive)@"


def _controller(name: str, **change) -> NonlinearMPC:
    s = dataclasses.replace(SCENARIOS[name], **change)
    return NonlinearMPC(s.controller_model(), s.path(), dataclasses.replace(s.mpc_config(), horizon=HORIZON),
                        solver="rti")


def _functions(ctrl: NonlinearMPC):
    b = ctrl.backend
    return build_functions(ctrl.problem, {**b.values, "codegen": False}, b.options)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """{case: folder}: the loop form (offset) and a drive with the fused Functions (delay), written as ``ctl``."""
    root = tmp_path_factory.mktemp("texts")
    return {case: export_rti(_controller(case), root / case, name="ctl") for case in ("offset", "delay")}


def test_the_rti_step_is_its_c_texts_joined_at_their_marks(written):
    """Each of the step's C texts (mpc/export/rti_step.c.in and those put in at its marks) is under the house's
    600 lines, and the written step holds each one whole (its names put in), with no mark left."""
    texts = resources.files("mpc.export")
    pieces = {key: texts.joinpath(f"{key}.c.in").read_text()
              for key in ("rti_step", "rti_solve", "qp_step", "loop_step")}
    for folder in written.values():
        step = (folder / "ctl.c").read_text()
        assert "@" not in step
        for key, text in pieces.items():
            assert text.count("\n") < 600, key
            for part in re.split(MARKS, text):  # (each text's runs between its marks)
                assert part.replace("@name@", "ctl").replace("@NAME@", "CTL") in step, key
        # each text once: the step is no longer than its pieces
        assert step.count("\n") <= sum(t.count("\n") for t in pieces.values()) + 200


@pytest.mark.parametrize("level", ["-O1", "-O3"])
def test_the_example_with_the_rti_step_included_compiles_without_a_warning_at(written, tmp_path, level):
    """main.c with ctl.c included (one translation unit: GCC sees the step's statics and its messages'
    snprintf) compiles warning-free, in loop form and with a drive."""
    for case, folder in written.items():
        done = compile_with_step_included(folder, level, tmp_path / f"{case}.o")
        assert done.returncode == 0 and "warning" not in done.stderr, (case, done.stderr)


@pytest.mark.parametrize("case", ["delay", "delay_and_lag", "delay_and_rate"])
def test_the_exported_drive_functions_predict_as_python_dead_time(case):
    """dead_time (the C step's prediction over the delay) equals mpc.actuation.DeadTime.start after commands
    were sent: the commands in flight (the last ones sent, oldest first), the lag's torque (the exact response of
    the lag to the commands over each sample's holds), the last command, a disturbance; cold_start gives the cold
    start's commands (the feedforward) and lag torque (the reference's) that DeadTime starts from."""
    name, change = {"delay": ("delay", {}), "delay_and_lag": ("actuator_lag", {"input_delay": 1.5 * DT}),
                    "delay_and_rate": ("rate_limit", {"input_delay": 2 * DT})}[case]
    ctrl = _controller(name, **change)
    problem = ctrl.problem
    drive = drive_of(ctrl)
    assert drive is not None and drive.in_flight_count > 0
    dead_time, cold_start = dead_time_function(problem, drive), cold_start_function(problem)
    rng = np.random.default_rng(3)
    t = 0.4
    u_ff, a_ref = (np.ravel(v) for v in cold_start(t))
    X_ref, U_ff = problem.horizon_reference(t)
    np.testing.assert_array_equal(u_ff, np.ravel(ca.DM(U_ff)[:, 0]))
    x = np.ravel(ca.DM(X_ref)[:problem.nx_robot, 0]) + 0.01 * rng.normal(size=problem.nx_robot)
    d = 0.01 * rng.normal(size=problem.nu)
    python = DeadTime(problem.actuator, problem.config)
    python.start(x, u_ff, None, a_ref)  # (the cold start)
    flight, applied = [u_ff] * drive.in_flight_count, a_ref.copy()
    T, f = problem.actuator.time_constant, drive.fraction
    for _ in range(3):
        u = u_ff + 0.05 * rng.normal(size=problem.nu)
        python.sent(u)
        commands = [*flight, u]
        holds = [(f * DT, commands[0]), ((1 - f) * DT, commands[1])] if f > 0 else [(DT, commands[0])]
        for h, c in holds:
            if T is not None:
                applied = c + (applied - c) * np.exp(-h / T)
        flight = flight[1:] + [u]
    want = python.start(x, None, d)
    got = np.ravel(dead_time(x, applied, np.column_stack(flight), python.last, d))  # (U: nu x in flight)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("case", ["car_offset", "obstacle", "rate_limit"])
def test_the_exported_sparse_qp_is_the_sparse_qp_module_builds(case):
    """sparse_qp_of: the controller's condensed sparse QP where it has one (car_offset, obstacle), else built
    without CSE (rate_limit: the rate rows alone, Python condenses them otherwise); its Functions give the numbers
    of sparse_qp_functions built with CSE, and the same row count."""
    ctrl = _controller(case)
    fns = _functions(ctrl)
    assert fns.condense is None
    assert (fns.condense_path is not None) == (case != "rate_limit")
    condense, rollout, n_rows = sparse_qp_of(fns, ctrl.problem.s_bound)
    ref_condense, ref_rollout, ref_rows = sparse_qp_functions(fns.transcription, ctrl.problem.s_bound, fns.H_sp,
                                                              fns.A_sp, fns.gains_size, cse=True)
    assert n_rows == ref_rows > 0
    rng = np.random.default_rng(5)
    for f, ref in ((condense, ref_condense), (rollout, ref_rollout)):
        args = [rng.normal(size=f.sparsity_in(i).nnz()) for i in range(f.n_in())]
        args = [ca.DM(f.sparsity_in(i), a) for i, a in enumerate(args)]
        for got, want in zip(f(*args), ref(*args)):
            np.testing.assert_allclose(np.array(ca.DM(got).full()), np.array(ca.DM(want).full()),
                                       rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("case", ["offset", "car_saturation"])
def test_the_loop_form_guess_is_the_transcription_guess(case):
    """loop_guess / loop_guess_cold: MultipleShooting.guess at cold 0 and 1, to the bit (the same operations),
    on a random previous plan, reference and feedforward (angles off the reference's branch)."""
    ctrl = _controller(case)
    fns = _functions(ctrl)
    kernels = loop_form(ctrl, fns).kernels
    assert set(kernels) == set(LOOP_KERNELS)
    ms = fns.transcription
    rng = np.random.default_rng(7)
    w_prev = rng.normal(size=ms.layout.nw) + 7.0  # (angles a turn away from the reference's)
    X_ref, U_ff = rng.normal(size=ms.guess.size_in(1)), 0.1 * rng.normal(size=ms.guess.size_in(2))
    for key, cold in (("loop_guess", 0.0), ("loop_guess_cold", 1.0)):
        got = np.ravel(kernels[key](w_prev, X_ref, U_ff))
        want = np.ravel(ms.guess(w_prev, X_ref, U_ff, cold))
        assert np.array_equal(got, want), (key, np.max(np.abs(got - want)))
    assert not np.array_equal(np.ravel(kernels["loop_guess"](w_prev, X_ref, U_ff)),
                              np.ravel(kernels["loop_guess_cold"](w_prev, X_ref, U_ff)))


@pytest.mark.parametrize("model", [diff_drive(), car_like()], ids=["diff_drive", "car"])
def test_the_scaled_stage_jacobian_is_ad_of_the_map_in_the_scaled_input(model):
    """scaled_discrete_map_jacobian: (A, B_s) = ca.jacobian of discrete_map(x, scale s) in x and s (AD of the
    expanded map: another method) to round-off."""
    scale = np.linspace(0.5, 3.0, model.nu)
    x, s = ca.SX.sym("x", model.nx), ca.SX.sym("s", model.nu)
    step = discrete_map(model, DT, "rk4", 2)
    xn = step(x, ca.DM(scale) * s)
    ad = ca.Function("ad", [x, s], [ca.jacobian(xn, x), ca.jacobian(xn, s)])
    chain = scaled_discrete_map_jacobian(model, DT, "rk4", 2, scale)
    rng = np.random.default_rng(11)
    for _ in range(3):
        xv, sv = 0.1 * rng.normal(size=model.nx), 0.1 * rng.normal(size=model.nu)
        for got, want in zip(chain(xv, sv), ad(xv, sv)):
            want = np.array(want.full())  # (to round-off of the matrix's largest entries)
            np.testing.assert_allclose(np.array(got.full()), want, rtol=0, atol=1e-12 * np.abs(want).max())
    with pytest.raises(ValueError, match="input_scale"):
        scaled_discrete_map_jacobian(model, DT, "rk4", 1, -scale)
    with pytest.raises(ValueError, match="input_scale"):
        scaled_discrete_map_jacobian(model, DT, "rk4", 1, scale[:1])
