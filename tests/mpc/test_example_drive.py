"""The C example's plant with the controller's drive (mpc.export.example: ``main_source(..., drive=...)`` and
``plant_functions``): main.c's closed loop through a fractional dead time and a lag ends where the Python RTI's
loop against models.Plant with the same drive and RK4 plant ends, and not where it ends without the drive.

One export at a short horizon, built at -O0 as in test_export_drive.py: its own example (mpc.export.rti_c.write_example
gives the plant the controller's drive and main.c the robot's reference state, not the lag's augmented one).
"""

from __future__ import annotations

import dataclasses
import subprocess

import casadi as ca
import numpy as np
import pytest

from experiments.scenarios import SCENARIOS
from models import Plant
from mpc import NonlinearMPC
from mpc.export import build_export
from mpc.export.rti_c import PLANT_SUBSTEPS

HORIZON = 3
FLAGS = ("-std=c99", "-O0", "-Wall", "-Wextra", "-Werror")
DT = 0.033
STEPS = 100
OFFSET = (0.05, -0.05, 0.2)  # main.c's default start offset


def _python_final_error(ctrl, reference, drive: dict) -> float:
    """The example's loop in Python: from the reference at t = 0 moved by OFFSET, the RTI against the RK4 plant."""
    model = ctrl.problem.model
    ix, iy = model.position_indices
    x = np.asarray(reference(0.0)).ravel()
    x[[ix, iy, model.heading_index]] += OFFSET
    plant = Plant(model, DT, "rk4", PLANT_SUBSTEPS, **drive)
    ctrl.reset()
    for k in range(STEPS):
        x = plant.step(x, ctrl.step(x, k * DT).u)
    x_ref = np.asarray(reference(STEPS * DT)).ravel()
    return float(np.hypot(x[ix] - x_ref[ix], x[iy] - x_ref[iy]))


def test_the_examples_plant_carries_the_controllers_drive(tmp_path):
    drive = {"input_delay": 1.5 * DT, "actuator_time_constant": 2 * DT}
    scenario = dataclasses.replace(SCENARIOS["actuator_lag"], input_delay=drive["input_delay"])
    config = dataclasses.replace(scenario.mpc_config(), horizon=HORIZON)
    model = scenario.controller_model()
    ctrl = NonlinearMPC(model, scenario.path(), config, solver="rti")
    folder = ctrl.export_c(tmp_path / "ctl", name="ctl")
    build_export(folder, FLAGS)
    t = ca.SX.sym("t")
    reference = ca.Function("reference", [t], [ctrl.problem.horizon_reference(t)[0][:model.nx, 0]])
    assert "#define DRIVE 2" in (folder / "main.c").read_text()  # (a fractional delay and a lag: pieces)
    subprocess.run(["make", "ctl_main", "CFLAGS=" + " ".join(FLAGS)], cwd=folder, check=True, capture_output=True)
    out = subprocess.run([str(folder / "ctl_main"), str(STEPS)], capture_output=True, text=True, check=True).stdout
    assert "median" in out and "failures: 0" in out
    c_error = float(out.split("final position error:")[1].split()[0])
    with_drive = _python_final_error(ctrl, reference, drive)
    assert c_error == pytest.approx(with_drive, rel=1e-5)  # (main.c prints 6 digits)
    assert abs(_python_final_error(ctrl, reference, {}) - with_drive) > 1e-3 * with_drive  # the drive matters
    evicted = subprocess.run([str(folder / "ctl_main"), "--evict", "1", str(STEPS)], capture_output=True, text=True,
                             check=True).stdout  # (its second loop starts the plant's drive again)
    again = evicted.split("evicted final position error:")[1].split()[0]
    assert again == out.split("final position error:")[1].split()[0]
