"""The OSQP backend of the linearised MPC (mpc.backends.osqp): a reset controller is a freshly built one."""

import numpy as np

from models import Plant, diff_drive, figure_eight, sample_reference
from mpc import CircleObstacle
from mpc.config import MPCConfig
from mpc.linear import LinearMPC

DT = 0.033
OFFSET = np.array([0.05, -0.05, 0.2, 0.0, 0.0])  # the offset start of the scenarios
STEPS = 200  # 6.6 s: past the disc below


def closed_loop_inputs(ctrl, model, reference):
    """The inputs of a closed loop on the nominal plant from the offset start, the controller reset first."""
    ctrl.reset()
    plant = Plant(model, DT)
    x = sample_reference(model, reference, [0.0]).state[0] + OFFSET
    inputs = []
    for k in range(STEPS):
        u = ctrl.step(x, k * DT).u
        inputs.append(u)
        x = plant.step(x, u)
    return np.array(inputs)


def test_a_reset_controller_repeats_a_fresh_ones_run_bit_for_bit():
    """OSQP adapts its step size during a run and keeps more of the run in its workspace; after ``reset()``
    the same run gives exactly the inputs of a freshly built controller (with saturated torques and a disc
    beside the path, whose rows are linearised every step, so that every part of the QP is exercised)."""
    model, reference = diff_drive(), figure_eight()
    point = reference.sample([1.5])[0]
    centre = point[:2] + 0.03 * np.array([-np.sin(point[2]), np.cos(point[2])])
    disc = CircleObstacle(center=(float(centre[0]), float(centre[1])), radius=0.05, robot_radius=0.05)
    config = MPCConfig(dt=DT, torque_limit=1e-3, constraints=(disc,))
    used = LinearMPC(model, reference, config)
    first = closed_loop_inputs(used, model, reference)
    again = closed_loop_inputs(used, model, reference)
    fresh = closed_loop_inputs(LinearMPC(model, reference, config), model, reference)
    assert np.abs(first).max() > 0.99e-3  # the torque bound is reached during the run
    np.testing.assert_array_equal(first, fresh)  # two fresh controllers agree
    np.testing.assert_array_equal(again, fresh)
