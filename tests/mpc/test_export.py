"""The RTI exported as C (mpc.export): the compiled closed loop equals the Python RTI's, a step allocates
nothing, bad input at the C API is an error code with a message, the example builds and runs.

Each export is compiled once per module at a short horizon (the code grows with N: N = 20 is the
benchmark's, not the tests'), at -O0: the numbers do not depend on the optimisation level (no
fast-math, and -std=c99 contracts no multiply-add). car_offset and obstacle take the paths these take
(the car's sparse QP, the diff drive's sweep and passes); they are left to the benchmark's runs.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import math
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from experiments import start_state
from experiments.scenarios import SCENARIOS, run_scenario
from mpc import CompiledController, NonlinearMPC, Status
from mpc.backends.rti import FUSED_OUTPUTS, build_functions
from mpc.export import build_export, export_rti
from mpc.export.loop_c import uncovered

from .export_harness import assert_loop_form_equals, assert_same_closed_loop, cmake_build, count_allocations, loop_probe

HORIZON = 3
DURATION = 4.0  # s of each closed loop (the offset start's transient and the bounds' activity within)
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")
SCENARIO_NAMES = ("offset", "saturation", "car_saturation")


def _controller(name: str, **options) -> NonlinearMPC:
    s = SCENARIOS[name]
    config = dataclasses.replace(s.mpc_config(), horizon=HORIZON)
    return NonlinearMPC(s.controller_model(), s.path(), config, solver="rti", options=options)


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, tuple[NonlinearMPC, Path]]:
    root = tmp_path_factory.mktemp("exports")
    out = {}
    for name in SCENARIO_NAMES:
        ctrl = _controller(name)
        folder = ctrl.export_c(root / name, name="ctl")
        build_export(folder, FLAGS)
        out[name] = (ctrl, folder)
    return out


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_the_compiled_closed_loop_equals_the_python_rti(exports, name):
    ctrl, folder = exports[name]
    scenario = SCENARIOS[name]
    py = run_scenario(scenario, ctrl, duration=DURATION)
    compiled = CompiledController(folder)
    c = run_scenario(scenario, compiled, duration=DURATION)
    assert np.abs(np.asarray(c.u_command) - np.asarray(py.u_command)).max() <= 1e-9
    assert list(c.status) == list(py.status)
    assert c.failures == py.failures
    if name.endswith("saturation"):  # the bound is active: the active-set passes ran
        limit = np.asarray(scenario.mpc_config().resolved(scenario.controller_model()).torque_limit)
        assert np.any(np.isclose(np.abs(np.asarray(py.u_command)), limit, rtol=1e-9))


def test_without_jacobian_reuse_the_compiled_loop_equals_the_python_rti(tmp_path):
    """reuse_jacobians=False: every Jacobian evaluated on every step, the horizon reference still shifted from
    the previous sample's (the kept one, or the one evaluated at t - dt on the first step): the same torques and
    statuses as Python's, which takes the same path."""
    ctrl = _controller("car_saturation", reuse_jacobians=False)
    folder = ctrl.export_c(tmp_path / "no_reuse", name="ctl")
    build_export(folder, FLAGS)
    assert "SLOT_WHOLE_SHIFTED (-1)" in (folder / "ctl_slots.h").read_text()  # (no shifted Functions built)
    assert_same_closed_loop(ctrl, SCENARIOS["car_saturation"], folder, DURATION)


class _Recording:
    """A controller that keeps the messages of another's steps."""

    name = "recording"

    def __init__(self, inner) -> None:
        self.inner, self.messages = inner, []

    def step(self, x, t, disturbance=None):
        result = self.inner.step(x, t, disturbance)
        self.messages.append(result.message)
        return result

    def reset(self) -> None:
        self.inner.reset()


def test_the_condensed_bounded_qp_gives_daqps_answer(exports, tmp_path):
    """active_set_iter = 0: every step with a bound active goes to the bounded QP (DAQP in Python, the C
    step's active-set method in C)."""
    ctrl = _controller("saturation", active_set_iter=0)
    folder = ctrl.export_c(tmp_path / "condensed", name="ctl")
    build_export(folder, FLAGS)
    scenario = SCENARIOS["saturation"]
    py = run_scenario(scenario, ctrl, duration=DURATION)
    compiled = _Recording(CompiledController(folder))
    c = run_scenario(scenario, compiled, duration=DURATION)
    assert sum("condensed QP" in m for m in compiled.messages) > 10
    assert np.abs(np.asarray(c.u_command) - np.asarray(py.u_command)).max() <= 1e-9
    assert list(c.status) == list(py.status)


def test_a_failed_step_falls_back_like_the_python_rti(exports):
    """A state far from everything (NaN-free but huge): both fall back to the shifted plan and count it."""
    ctrl, folder = exports["offset"]
    compiled = CompiledController(folder)
    ctrl.reset()
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    for k in range(3):
        a, b = ctrl.step(x, k * 0.033), compiled.step(x, k * 0.033)
        assert np.abs(a.u - b.u).max() <= 1e-12
    bad = np.array([1e200, -1e200, 0.0, 0.0, 0.0])
    a, b = ctrl.step(bad, 3 * 0.033), compiled.step(bad, 3 * 0.033)
    assert a.status == b.status
    assert a.failures == b.failures == compiled.failures
    assert np.abs(a.u - b.u).max() <= 1e-12
    compiled.reset()
    assert compiled.failures == 0


def _api(folder: Path):
    lib = ctypes.CDLL(str(folder / "libctl.so"))
    lib.ctl_create.restype = ctypes.c_void_p
    lib.ctl_step.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p, ctypes.c_void_p]
    lib.ctl_last_message.argtypes = [ctypes.c_void_p]
    lib.ctl_last_message.restype = ctypes.c_char_p
    lib.ctl_free.argtypes = [ctypes.c_void_p]
    return lib


def test_bad_input_at_the_c_api_is_an_error_code_with_a_message(exports):
    _, folder = exports["offset"]
    manifest = json.loads((folder / "export.json").read_text())
    lib = _api(folder)
    mem = lib.ctl_create()
    x, u = np.zeros(5), np.zeros(2)
    info = ctypes.create_string_buffer(8192)  # larger than ctl_info
    errors = manifest["errors"]
    assert lib.ctl_step(None, x.ctypes.data, 0.0, u.ctypes.data, info) == errors["ERR_NULL"]
    assert lib.ctl_step(mem, None, 0.0, u.ctypes.data, info) == errors["ERR_NULL"]
    assert lib.ctl_step(mem, x.ctypes.data, 0.0, None, info) == errors["ERR_NULL"]
    assert b"NULL" in lib.ctl_last_message(mem)
    x[2] = math.nan
    assert lib.ctl_step(mem, x.ctypes.data, 0.0, u.ctypes.data, info) == errors["ERR_STATE"]
    assert b"x[2]" in lib.ctl_last_message(mem)
    x[2] = 0.0
    assert lib.ctl_step(mem, x.ctypes.data, math.inf, u.ctypes.data, info) == errors["ERR_TIME"]
    assert lib.ctl_step(mem, x.ctypes.data, 1.0, u.ctypes.data, info) == 0
    assert lib.ctl_step(mem, x.ctypes.data, 0.5, u.ctypes.data, info) == errors["ERR_TIME"]
    assert b"before the previous step" in lib.ctl_last_message(mem)
    lib.ctl_free(mem)
    lib.ctl_free(None)  # (a no-op)
    compiled = CompiledController(folder)
    with pytest.raises(ValueError, match="not finite"):
        compiled.step(np.array([0.0, 0.0, math.nan, 0.0, 0.0]), 0.0)
    with pytest.raises(ValueError, match="shape"):
        compiled.step(np.zeros(4), 0.0)
    compiled.step(np.zeros(5), 1.0)
    with pytest.raises(ValueError, match="before the previous step"):
        compiled.step(np.zeros(5), 0.5)


def test_a_folder_of_another_version_is_refused(exports, tmp_path):
    _, folder = exports["offset"]
    other = tmp_path / "other"
    shutil.copytree(folder, other)
    manifest = json.loads((other / "export.json").read_text())
    (other / "export.json").write_text(json.dumps({**manifest, "version": "wmr_mpc-rti-c format 1 0000"}))
    with pytest.raises(ValueError, match="library version"):
        CompiledController(other)
    (other / "export.json").write_text(json.dumps({**manifest, "format": 0}))
    with pytest.raises(ValueError, match="export format 0"):
        CompiledController(other)
    with pytest.raises(ValueError, match="not an export folder"):
        CompiledController(tmp_path)


def test_export_refuses_what_it_cannot_carry_out(exports, tmp_path):
    from mpc import OpenLoop

    s = SCENARIOS["offset"]
    with pytest.raises(ValueError, match="solver='rti'"):
        export_rti(OpenLoop(s.controller_model(), s.path(), s.mpc_config()), tmp_path)
    ctrl, _ = exports["offset"]
    ctrl.backend.values["input_delay"] = 1  # (an option of a later RTI the C step does not carry out)
    try:
        with pytest.raises(ValueError, match="input_delay"):
            ctrl.export_c(tmp_path)
    finally:
        del ctrl.backend.values["input_delay"]
    # (the drive, input_delay, the lag and torque_rate_limit, is exported: tests/mpc/test_export_drive.py,
    # tests/mpc/test_export_rate.py; what is still refused by name there too)
    ctrl.on_failure = "raise"
    try:
        with pytest.raises(ValueError, match="on_failure"):
            ctrl.export_c(tmp_path)
    finally:
        ctrl.on_failure = "fallback"
    with pytest.raises(ValueError, match="C identifier"):
        ctrl.export_c(tmp_path, name="no-dash")


def test_no_step_allocates_memory(exports, tmp_path):
    _, folder = exports["saturation"]  # (bounds active: the active-set passes run)
    created, calls, solved = count_allocations(folder, tmp_path / "count")
    assert created > 0  # the counter sees create's allocations
    assert calls == 0
    assert solved == 1000


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_the_example_builds_with_its_makefile_and_runs(exports):
    _, folder = exports["offset"]
    subprocess.run(["make", "CFLAGS=" + " ".join(FLAGS)], cwd=folder, check=True, capture_output=True)
    assert (folder / "libctl.a").exists() and (folder / "libctl.so").exists()
    out = subprocess.run([str(folder / "ctl_main"), "300"], capture_output=True, text=True, check=True).stdout
    assert "median" in out and "p95" in out and "failures: 0" in out
    error = float(out.split("final position error:")[1].split()[0])
    assert error < 1e-3  # the offset start (7 cm) is gone after 10 s
    cmake_build(folder, build=False)  # (configured where cmake is on PATH)


def test_the_compiled_controller_keeps_the_controller_contract(exports):
    from mpc import Controller

    _, folder = exports["car_saturation"]
    compiled = CompiledController(folder)
    assert isinstance(compiled, Controller)
    model = SCENARIOS["car_saturation"].controller_model()
    result = compiled.step(np.zeros(model.nx), 0.0)
    assert result.status in (Status.SOLVED, Status.FAILED_FALLBACK)
    assert result.x_pred.shape == (HORIZON + 1, model.nx) and result.u_pred.shape == (HORIZON, model.nu)
    with pytest.raises(TypeError, match="pickled"):
        import pickle

        pickle.dumps(compiled)


def test_the_registry_builds_the_compiled_rti_as_solver_rti_c():
    from mpc import MPCConfig
    from mpc.registry import VARIANTS, ControllerSpec

    s = SCENARIOS["offset"]
    spec = ControllerSpec("nmpc", "rti-c")
    assert spec.compiled and VARIANTS["rti-c"] == spec
    assert not ControllerSpec("nmpc", "rti").compiled
    config = MPCConfig(horizon=2)
    compiled = spec.build(s.controller_model(), s.path(), config)
    python = ControllerSpec("nmpc", "rti").build(s.controller_model(), s.path(), config)
    assert isinstance(compiled, CompiledController)
    x = np.array([0.05, -0.05, 0.2, 0.0, 0.0])
    for k in range(5):
        a, b = python.step(x, k * config.dt), compiled.step(x, k * config.dt)
        assert np.abs(a.u - b.u).max() <= 1e-12 and a.status == b.status


@pytest.mark.parametrize("name", ["saturation", "car_saturation"])
def test_a_disturbance_estimate_moves_the_bounds_as_in_python(exports, name):
    """step(x, t, disturbance=d): the plan holds u + d inside the moved bounds (offset-free tracking)."""
    ctrl, folder = exports[name]
    compiled = CompiledController(folder)
    ctrl.reset()
    scenario = SCENARIOS[name]
    model, reference = scenario.controller_model(), scenario.path()
    x = start_state(model, reference, (0.05, -0.05, 0.2))
    d = 0.3 * np.asarray(scenario.mpc_config().resolved(model).torque_limit)
    for k in range(20):
        t = k * ctrl.config.dt
        a, b = ctrl.step(x, t, disturbance=d), compiled.step(x, t, disturbance=d)
        assert np.abs(a.u - b.u).max() <= 1e-9 and a.status == b.status
        x = np.asarray(ctrl.problem.F(x, a.u + d)).ravel()  # (the plant feels u + d)
    with pytest.raises(ValueError, match="disturbance"):
        compiled.step(x, 20 * ctrl.config.dt, disturbance=np.array([math.nan, 0.0]))


def test_the_binding_takes_any_state_like_its_fast_path_and_owns_its_results(exports):
    """A list, a strided view, an int or numpy t: the same steps as a float64 array and a float t (the
    binding's fast path); a result keeps its arrays when the next step overwrites the C memory."""
    _, folder = exports["offset"]
    fast, other = CompiledController(folder), CompiledController(folder)
    x = np.array([0.05, -0.05, 0.2, 0.0, 0.0])
    wide = np.zeros((5, 2))
    wide[:, 0] = x
    forms = [(list(x), 0), (wide[:, 0], np.float64(0.033)), (tuple(x), np.int64(1))]
    for x_form, t in forms:
        a, b = fast.step(x, float(t)), other.step(x_form, t)
        assert np.array_equal(a.u, b.u) and np.array_equal(a.x_pred, b.x_pred) and a.status == b.status
        assert b.t == float(t) and a.message == b.message
    kept = fast.step(x, 1.033)
    u, x_pred, u_pred = kept.u.copy(), kept.x_pred.copy(), kept.u_pred.copy()
    after = fast.step(x + 0.01, 1.066)
    assert not np.array_equal(after.x_pred, x_pred)  # (the next step wrote other numbers into the C memory)
    assert np.array_equal(kept.u, u) and np.array_equal(kept.x_pred, x_pred) and np.array_equal(kept.u_pred, u_pred)
    for t in (True, "1.0", None):
        with pytest.raises(ValueError, match="t must be a finite number"):
            fast.step(x, t)
    with pytest.raises(ValueError, match="shape"):
        fast.step(np.zeros((5, 1)), 3.0)


def test_the_binding_reports_each_steps_own_message_and_raises_on_failure(exports):
    """The solved step's message, the fallback's, then the solved one's again (none is stale);
    on_failure="raise" raises SolverFailure on the fallback and counts it as "fallback" does."""
    from mpc import SolverFailure

    _, folder = exports["offset"]
    falls, raises = CompiledController(folder), CompiledController(folder, on_failure="raise")
    x, bad = np.zeros(5), np.array([1e200, -1e200, 0.0, 0.0, 0.0])
    solved = falls.step(x, 0.0)
    raises.step(x, 0.0)
    fallback = falls.step(bad, 0.033)
    with pytest.raises(SolverFailure, match="failed at t=0.0330 s"):
        raises.step(bad, 0.033)
    assert fallback.status == Status.FAILED_FALLBACK and fallback.message and fallback.message != solved.message
    assert raises.failures == falls.failures == 1
    falls.reset()
    assert falls.step(x, 0.0).message == solved.message


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_the_example_times_the_step_with_the_caches_evicted_too(exports):
    """``ctl_main --evict MB``: the same closed loop again with a buffer written between steps: its own timing
    line, and the same failures and final error (the caches change no number)."""
    _, folder = exports["offset"]
    subprocess.run(["make", "ctl_main", "CFLAGS=" + " ".join(FLAGS)], cwd=folder, check=True, capture_output=True)
    out = subprocess.run([str(folder / "ctl_main"), "--evict", "1", "60"], capture_output=True, text=True,
                         check=True).stdout
    lines = dict(line.split(": ", 1) for line in out.splitlines() if ": " in line)
    assert lines["evicted final position error"] == lines["final position error"]
    assert lines["evicted failures"] == lines["failures"] == "0"
    evicted = next(value for key, value in lines.items() if key.startswith("evicted step time (1 MB"))
    median, p95, largest = (float(part.split()[1]) for part in evicted.split(", "))
    assert 0 < median <= p95 <= largest
    refused = subprocess.run([str(folder / "ctl_main"), "--evict", "0", "60"], capture_output=True, text=True)
    assert refused.returncode == 2 and "--evict" in refused.stderr


@pytest.mark.parametrize("name", ["offset", "car_saturation"])
def test_the_loop_form_equals_the_fused_functions_it_replaces(exports, name):
    # the loop form's C (loop_step / resolve_pass / loop_qp_data of ctl.c, through a probe library) against
    # whole, whole_shifted, whole_clamped, whole_clamped_shifted, resolve, prep and prep_shifted evaluated by
    # CasADi, on the inputs of a closed loop's second step: the plan, Jacobians and reference of a cold first
    # step, a measurement near its stage 1, an active set with inputs on both bounds
    ctrl, folder = exports[name]
    probe = loop_probe(folder)
    fns = build_functions(ctrl.problem, {**ctrl.backend.values, "codegen": False}, ctrl.backend.options)
    lay, dt = fns.transcription.layout, ctrl.problem.config.dt
    nonzeros = lambda v: np.array(ca.DM(v).nonzeros())  # noqa: E731
    t = 0.5
    zero_w, zero_u, ref_0 = np.zeros(lay.nw), np.zeros(lay.nu), fns.horizon_reference(t - 2 * dt)
    x0 = nonzeros(fns.whole(zero_w, t - dt, 1.0, np.zeros(lay.nx), zero_u, ref_0)[0])[:lay.nx]
    first = fns.whole(zero_w, t - dt, 1.0, x0 + 0.01, zero_u, ref_0)
    w_prev, A_prev, ref_prev = (nonzeros(first[FUSED_OUTPUTS.index(k)]) for k in ("w", "A", "reference"))
    x = w_prev[fns.transcription.xi[1]] + np.linspace(-0.01, 0.02, lay.nx)
    s_off = np.full(lay.nu, 0.003)
    act = np.resize([1.0, 0.0, 0.0, -1.0], lay.N * lay.nu)
    assert not np.array_equal(nonzeros(first[FUSED_OUTPUTS.index("w")]), nonzeros(first[0]))  # (a real sweep)
    assert_loop_form_equals(probe, fns.whole, [w_prev, t, 0.0, x, s_off, ref_prev], 0, 0, 0)
    assert_loop_form_equals(probe, fns.whole, [w_prev, t, 1.0, x, s_off, ref_prev], 0, 0, 0)
    assert_loop_form_equals(probe, fns.whole_shifted, [w_prev, t, 0.0, x, s_off, A_prev, ref_prev], 1, 0, 0)
    assert_loop_form_equals(probe, fns.whole_clamped, [w_prev, t, 0.0, x, s_off, act, ref_prev], 0, 1, 0)
    assert_loop_form_equals(probe, fns.whole_clamped_shifted, [w_prev, t, 0.0, x, s_off, act, A_prev, ref_prev],
                            1, 1, 0)
    # an unclamped step's QP data: the preparation Functions' outputs
    assert_loop_form_equals(probe, fns.prep, [w_prev, t, 0.0, ref_prev], 0, 0, 2, [w_prev, t, 0.0, x, s_off, ref_prev])
    assert_loop_form_equals(probe, fns.prep_shifted, [w_prev, t, 0.0, A_prev, ref_prev], 1, 0, 2,
                            [w_prev, t, 0.0, x, s_off, A_prev, ref_prev])
    p = fns.prep(w_prev, t, 0.0, ref_prev)  # (w_lin, H, q, A, g, cost_lin, reference_angles, gains, reference)
    assert_loop_form_equals(probe, fns.resolve, [act, p[7], p[1], p[2], x, p[0], p[5], s_off, p[3], p[4]], 0, 0, 1)


def test_the_configurations_the_loop_form_does_not_cover_keep_the_fused_functions(exports):
    for name, covered in (("offset", True), ("car_saturation", True), ("obstacle", False), ("rate_limit", False),
                          ("delay", False)):
        ctrl = exports[name][0] if name in exports else _controller(name)
        reason = uncovered(ctrl)
        assert (reason is None) == covered, (name, reason)
