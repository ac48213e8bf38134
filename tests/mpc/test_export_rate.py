"""The torque-rate limit through the C export (mpc.export): the last command carried in the C memory (a state
of the prediction), the active-set passes' rate codes (+-2) and bounds, the rate rows of the condensed sparse
QP and the skeleton's hold of the first input. The compiled closed loop equals the Python RTI's, reset forgets
the last command as Python's does, the C fallback QP has the optimum of Python's osqp and of a second method
(and DAQP's on every sparse QP of the car's 1,000-step loop, all solved), and a rate-limited step allocates
nothing.

Each export is compiled once per module at a short horizon and at -O0 (as in test_export.py).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
from pathlib import Path
from typing import Any

import daqp
import numpy as np
import pytest

from experiments import start_state
from experiments.scenarios import SCENARIOS, run_scenario
from models.integrate import discrete_map
from mpc import CompiledController, NonlinearMPC
from mpc.export import build_export

from .export_harness import COUNTING_HARNESS, assert_same_closed_loop, count_allocations, export_scenarios

HORIZON = 3
DURATION = 3.0  # s: the offset start's transient, where the rate limit holds the torques
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")
DT = 0.033
#: name -> (scenario, what it changes): the issue's rate limit (unbounded torques: codes +-2 alone), with a
#: delay, and the car with torque bounds and a rate limit (codes +-1 and +-2).
CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "rate_limit": ("rate_limit", {}),
    "delay_and_rate": ("rate_limit", {"input_delay": 2 * DT}),
    "car_rate": ("car_saturation", {"torque_rate_limit": (0.02, 0.004)}),
}
#: The diff drive with torque bounds and the rate limit (the fallback QP's test).
RATE_AND_BOUNDS: tuple[str, dict[str, Any]] = ("rate_limit", {"torque_limit": 1e-3})


def _scenario(case: str):
    name, change = CASES[case] if case in CASES else RATE_AND_BOUNDS
    return dataclasses.replace(SCENARIOS[name], **change)


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, tuple[NonlinearMPC, Any, Path]]:
    return export_scenarios(tmp_path_factory.mktemp("rate_exports"), {case: _scenario(case) for case in CASES},
                            HORIZON, FLAGS)


@pytest.mark.parametrize("case", list(CASES))
def test_the_compiled_closed_loop_with_a_rate_limit_equals_the_python_rti(exports, case):
    ctrl, scenario, folder = exports[case]
    py = assert_same_closed_loop(ctrl, scenario, folder, DURATION)
    # the limit matters: the torques move by r dt in some samples, and a controller without it commands others
    step = np.asarray(scenario.mpc_config().torque_rate_limit, dtype=float) * DT
    moves = np.abs(np.diff(np.asarray(py.u_command), axis=0))
    assert (moves <= step + 1e-12).all() and (moves >= step * (1 - 1e-9)).any()
    free = NonlinearMPC(scenario.controller_model(), scenario.path(),
                        dataclasses.replace(scenario.mpc_config(), horizon=HORIZON, torque_rate_limit=None),
                        solver="rti")
    other = run_scenario(scenario, free, duration=DURATION)
    assert np.abs(np.asarray(other.u_command) - np.asarray(py.u_command)).max() > 1e-5


def test_the_manifest_carries_the_rate_limit(exports):
    ctrl, _, folder = exports["car_rate"]
    manifest = json.loads((folder / "export.json").read_text())
    assert manifest["torque_rate_limit"] == pytest.approx([0.02, 0.004])
    assert manifest["nx"] == ctrl.model.nx < ctrl.problem.actuator.nx  # (the last command is internal)


@pytest.mark.parametrize("case", ["rate_limit", "delay_and_rate"])
def test_reset_forgets_the_last_command_as_python_does(exports, case):
    """Steps, a reset, steps from another state: the same torques and plans (a reset that kept the last
    command would hold the first input against it), with a disturbance estimate."""
    ctrl, scenario, folder = exports[case]
    compiled = CompiledController(folder)
    model, reference = scenario.controller_model(), scenario.path()
    plant = discrete_map(model, DT, "rk4", 4)
    d = np.array([2e-4, -1e-4])
    starts = [(start_state(model, reference, offset, t0), t0) for offset, t0 in
              (((0.02, -0.02, 0.05), 1.0), ((-0.01, 0.01, -0.03), 1.0 + 8 * DT))]
    rounds = []
    for x0, t0 in starts:
        ctrl.reset()
        compiled.reset()
        x, us = x0, []
        for k in range(8):
            a, b = (c.step(x, t0 + k * DT, disturbance=d) for c in (ctrl, compiled))
            assert np.abs(a.u - b.u).max() <= 1e-9 and a.status == b.status
            assert np.abs(a.x_pred - b.x_pred).max() <= 1e-9
            us.append(a.u)
            x = np.asarray(plant(x, a.u + d)).ravel()
        rounds.append(np.array(us))
    # the reset matters: continuing warm from the first round's last command holds other torques
    compiled.reset()
    x = starts[0][0]
    for k in range(8):
        x = np.asarray(plant(x, compiled.step(x, starts[0][1] + k * DT, disturbance=d).u + d)).ravel()
    kept = compiled.step(starts[1][0], starts[1][1], disturbance=d)
    assert np.abs(kept.u - rounds[1][0]).max() > 1e-7


def test_the_c_fallback_qp_has_the_optimum_of_osqp_and_of_an_exact_active_set_method(tmp_path):
    """With active_set_iter = 0 every step with a bound active goes to the sparse QP: Python's osqp (its
    tolerance, 1e-9), CasADi's qrqp (an exact active-set method) and the C step's condensed active-set method
    solve the same strictly convex QP, rate rows and torque bounds active."""
    scenario = _scenario("rate_and_bounds")  # (RATE_AND_BOUNDS)
    config = dataclasses.replace(scenario.mpc_config(), horizon=HORIZON)
    model, reference = scenario.controller_model(), scenario.path()
    sparse = {"active_set_iter": 0, "bounded_qp": "sparse"}  # (not the condensed QP with the rate rows)
    osqp, qrqp = (NonlinearMPC(model, reference, config, solver="rti", options={**sparse, **o})
                  for o in ({}, {"qp_solver": "qrqp"}))
    folder = osqp.export_c(tmp_path / "qp", name="ctl")
    build_export(folder, FLAGS)
    compiled = CompiledController(folder)
    plant = discrete_map(model, DT, "rk4", 4)
    x = start_state(model, reference, (0.05, -0.05, 0.2), 0.0)
    step = float(np.asarray(config.torque_rate_limit).max()) * DT
    qp_steps = on_rate = 0
    for k in range(60):
        ro, rq, rc = (c.step(x, k * DT) for c in (osqp, qrqp, compiled))
        assert ro.status.ok and rq.status.ok and rc.status.ok
        if "sparse QP" in rc.message:
            qp_steps += 1
            assert np.abs(rc.u_pred - rq.u_pred).max() <= 1e-12
            assert np.abs(rc.u_pred - ro.u_pred).max() <= 1e-8
            on_rate += bool((np.abs(np.diff(rc.u_pred, axis=0)) >= step * (1 - 1e-9)).any())
        x = np.asarray(plant(x, rc.u)).ravel()
    assert qp_steps >= 30 and on_rate >= 5


def test_no_rate_limited_step_allocates_memory(exports, tmp_path):
    _, _, folder = exports["car_rate"]
    created, calls, solved = count_allocations(folder, tmp_path / "count")
    assert created > 0  # the counter sees create's allocations
    assert calls == 0
    assert solved == 1000


#: The allocation harness's closed loop (1,000 steps from the offset start, the export's RK4 plant) with the
#: step's source included (its statics seen): after each step whose sparse QP ran (its condensed data in the
#: slot's outputs, made NaN before the step), a line of the QP's data and the C's solution.
QP_TRACE_EDITS = (
    ('#include "ctl.h"\n', '#include "ctl.c"\n'),
    ('#include "ctl_plant.h"\n', '#include "ctl_plant.h"\n'
     'static void put(const double *a, int n) { int i; for (i = 0; i < n; ++i) printf(" %.17g", a[i]); }\n'),
    ("        if (ctl_step(", "        OUT(SLOT_SPARSE_CONDENSE, 0)[0] = NAN;\n        if (ctl_step("),
    ("        solved += info.status == CTL_SOLVED;\n", """        solved += info.status == CTL_SOLVED;
        if (isfinite(OUT(SLOT_SPARSE_CONDENSE, 0)[0])) {
            int q;
            printf("%d %d %d %d", k, info.status, SQ_N, SQ_M);
            for (q = 0; q < 6; ++q) put(OUT(SLOT_SPARSE_CONDENSE, q), SLOTS[SLOT_SPARSE_CONDENSE].out_size[q]);
            put(m->qz, SQ_N);
            printf("\\n");
        }
"""),
)


def test_the_car_with_a_rate_limit_solves_every_sparse_qp_of_a_long_run_as_daqp_does(exports, tmp_path):
    """The car's loop with torque bounds and a rate limit, 1,000 steps: every step is SOLVED (the fallback QP's
    rate rows, which the torque bounds make parallel, once cycled on 2 of these steps), and every sparse QP the
    C step solved has DAQP's optimum (an exact active-set method, here in Python on the C's QP data) to 1e-10
    and holds its constraints."""
    _, _, folder = exports["car_rate"]
    manifest = json.loads((folder / "export.json").read_text())
    source = COUNTING_HARNESS.replace("DT_STEP", repr(manifest["dt"]))
    for before, after in QP_TRACE_EDITS:
        assert source.count(before) == 1
        source = source.replace(before, after)
    (folder / "qp_trace.c").write_text(source)
    exe = tmp_path / "qp_trace"
    others = [f[:-2] + ".o" for f in manifest["sources"] if f != "ctl.c"]
    subprocess.run(["cc", "-std=c99", "-O1", "-Wall", "-Wextra", "-Werror", "-Wno-format-truncation", "-I.",
                    "-Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=free", "-o", str(exe), "qp_trace.c",
                    "ctl_plant.c", *others, "-lm"], cwd=folder, check=True)
    *lines, last = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.splitlines()
    assert last.split()[1:] == ["0", "1000"]  # (no allocation in the steps, all SOLVED)
    assert len(lines) >= 50  # (the bounds and the rate rows active in the sparse QP on about one step in ten)
    worst = 0.0
    for line in lines:
        step, status, n, m, *numbers = line.split()
        n, m = int(n), int(m)
        v = np.array(numbers, dtype=float)
        sizes = np.cumsum([n * n, n, m * n, m, n, n, n])
        H, g, C, d, lo, hi, z = np.split(v, sizes[:-1])
        H, C = H.reshape(n, n), C.reshape(m, n)
        assert int(status) == 0, f"step {step}"
        assert (C @ z <= d + 1e-10).all() and (lo <= z).all() and (z <= hi).all()
        x, _, flag, _ = daqp.solve(H, g, C, np.concatenate([hi, d]), np.concatenate([lo, np.full(m, -1e30)]),
                                   np.zeros(n + m, dtype=np.int32), primal_tol=1e-12)
        assert flag == 1
        worst = max(worst, float(np.abs(z - np.asarray(x)).max()))
    assert worst <= 1e-10
