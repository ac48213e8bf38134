"""The C example's plant with the controller's drive (mpc.export.example: ``main_source(..., drive=...)`` and
``plant_functions``): main.c's closed loop through a fractional dead time and a lag ends where the Python RTI's
loop against models.Plant with the same drive and RK4 plant ends, and not where it ends without the drive.

One export at a short horizon, built at -O0 as in test_export_drive.py; its example regenerated with the drive
(what mpc.export.rti_c.write_example would write with it).
"""

from __future__ import annotations

import dataclasses
import subprocess

import casadi as ca
import numpy as np
import pytest

from experiments.scenarios import SCENARIOS
from models import Plant
from models.actuation import Drive
from mpc import NonlinearMPC
from mpc.export import build_export
from mpc.export.example import main_source, plant_functions
from mpc.export.rti_c import PLANT_SUBSTEPS, generate_c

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
    # the robot's reference state (the lag's augmented reference carries the torque after it: not main.c's)
    reference = ca.Function("ctl_reference", [t], [ctrl.problem.horizon_reference(t)[0][:model.nx, 0]], ["t"],
                            ["x_ref"])
    the_drive = Drive(model.nu, DT, **drive)
    generate_c(folder, "ctl_plant", [*plant_functions("ctl", model, DT, PLANT_SUBSTEPS, the_drive), reference])
    ix, iy = model.position_indices
    (folder / "main.c").write_text(main_source("ctl", ix, iy, model.heading_index, DT, the_drive))
    subprocess.run(["make", "ctl_main", "CFLAGS=" + " ".join(FLAGS)], cwd=folder, check=True, capture_output=True)
    out = subprocess.run([str(folder / "ctl_main"), str(STEPS)], capture_output=True, text=True, check=True).stdout
    assert "median" in out and "failures: 0" in out
    c_error = float(out.split("final position error:")[1].split()[0])
    with_drive = _python_final_error(ctrl, reference, drive)
    assert c_error == pytest.approx(with_drive, rel=1e-5)  # (main.c prints 6 digits)
    assert abs(_python_final_error(ctrl, reference, {}) - with_drive) > 1e-3 * with_drive  # the drive matters
