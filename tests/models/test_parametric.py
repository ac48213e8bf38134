"""A robot with its parameters an input (models.diff_drive_parametric, reduce_lagrangian's parameters=):
at any parameters its Functions equal those of the robot built on those numbers (the second builder run)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from models import (
    DiffDriveParams,
    diff_drive,
    diff_drive_parametric,
    discrete_map,
    drive_segment_map,
    reduce_lagrangian,
)


@pytest.mark.parametrize("coordinates", ["mass", "geometric"])
def test_the_parametric_diff_drive_is_the_diff_drive_at_every_drawn_parameter(coordinates):
    parametric = diff_drive_parametric(coordinates)
    rk4 = discrete_map(parametric, 0.02, "rk4", 3)
    piece = drive_segment_map(parametric, (0.05, 0.07), "rk4", 2)  # a piece of a sample through a lag
    rng = np.random.default_rng(7)
    for _ in range(4):
        params = DiffDriveParams(m=rng.uniform(0.5, 1.0), J=rng.uniform(7e-4, 1.3e-3), L=rng.uniform(0.05, 0.1),
                                 r=rng.uniform(0.02, 0.03), d=rng.uniform(-0.03, 0.03))
        robot, p = diff_drive(params, coordinates), parametric.values(params)
        x, u = rng.uniform(-1, 1, 5), rng.uniform(-5e-3, 5e-3, 2)
        pairs = [(parametric.forward(x, u, p), robot.forward(x, u)),
                 (rk4(x, u, p), discrete_map(robot, 0.02, "rk4", 3)(x, u)),
                 (piece(x, np.concatenate([u, 0.5 * u, -u, 0.1 * u, [0.013], p])),
                  drive_segment_map(robot, (0.05, 0.07), "rk4", 2)(x, np.concatenate([u, 0.5 * u, -u, 0.1 * u,
                                                                                      [0.013]]))),
                 (parametric.output_from_state(x, p), robot.output_from_state(x)),
                 (parametric.state_from_output(x, p), robot.state_from_output(x))]
        for ours, theirs in pairs:
            ours, theirs = np.asarray(ours).ravel(), np.asarray(theirs).ravel()
            assert np.abs(ours - theirs).max() <= 1e-14 * (1 + np.abs(theirs).max())
    other = DiffDriveParams(d=0.02)  # the parameters matter: another d moves the output point
    x = np.array([0.0, 0.0, 0.5, 0.1, 0.2])
    moved = np.asarray(parametric.output_from_state(x, parametric.values(other))).ravel()
    assert np.allclose(moved[:2], -0.02 * np.array([np.cos(0.5), np.sin(0.5)]) if coordinates == "mass" else 0.0)


def test_parametric_inputs_are_checked():
    with pytest.raises(ValueError, match="coordinates"):
        diff_drive_parametric("centre")
    with pytest.raises(ValueError, match="DiffDriveParams"):
        diff_drive_parametric("mass", nominal=(0.75, 0.001))
    with pytest.raises(ValueError, match="no 'm'"):
        diff_drive_parametric().values(object())
    q, dq, p = ca.SX.sym("q", 1), ca.SX.sym("dq", 1), ca.SX.sym("p", 1)
    lagrangian = 0.5 * p * dq**2
    with pytest.raises(ValueError, match="parameter_values must be 1 finite"):
        reduce_lagrangian(q, dq, ca.SX.ones(1, 1), lagrangian=lagrangian, kinematics=ca.SX.ones(1, 1),
                          parameters=p, parameter_values=[np.nan])
    with pytest.raises(ValueError, match="goes with parameters"):
        reduce_lagrangian(q, dq, ca.SX.ones(1, 1), lagrangian=0.5 * dq**2, kinematics=ca.SX.ones(1, 1),
                          parameter_values=[1.0])
    with pytest.raises(ValueError, match="column of CasADi SX symbols"):
        reduce_lagrangian(q, dq, ca.SX.ones(1, 1), lagrangian=lagrangian, kinematics=ca.SX.ones(1, 1),
                          parameters=2 * p, parameter_values=[1.0])
    # a point mass on a line, m q'' = u: the model at p = m is u / m, whatever value the numeric steps used
    model = reduce_lagrangian(q, dq, ca.SX.ones(1, 1), lagrangian=lagrangian, kinematics=ca.SX.ones(1, 1),
                              parameters=p, parameter_values=[1.0])
    assert float(model.forward([0.0, 0.0], 3.0, 2.0)[1]) == pytest.approx(1.5, rel=1e-15)
