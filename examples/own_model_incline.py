"""
A robot of your own: a differential drive on an incline
=======================================================

A differential drive on an incline with viscous wheel friction, built from its Lagrangian and
controlled by the NMPC. Run: ``python examples/own_model_incline.py``.

1. Write the Lagrangian (kinetic minus potential energy), the input map E,
   the dissipation and the kinematics S (or the constraints A), and let
   ``reduce_lagrangian`` derive the reduced model.
2. Tell the controllers what they need to know with ``make_robot``: the
   flatness map (the differential drive's, ``diff_drive_flatness``: its axle
   midpoint is flat whatever the forces), which states are angles, and
   whether the dynamics are invariant under rotations (not on an incline).
3. Build any controller on it. Gravity and friction enter through the
   inverse model, so the feedforward already climbs the slope.
"""

from __future__ import annotations

import casadi as ca

from experiments.metrics import compute_metrics
from experiments.runner import run_closed_loop, start_state
from models import Robot, diff_drive_flatness, figure_eight, make_robot, reduce_lagrangian
from mpc import MPCConfig, NonlinearMPC, OpenLoop


def incline_robot(slope: float = 0.05, friction: float = 2e-6, m: float = 0.75, J: float = 0.001,
                  L: float = 0.075, r: float = 0.024) -> Robot:
    """Differential drive (axle midpoint = mass centre) on a plane tilted by ``slope`` rad about the y axis.

    ``friction`` is the viscous torque per wheel speed in N m s (dissipation 1/2 c (w_r^2 + w_l^2)).
    """
    q, dq = ca.SX.sym("q", 3), ca.SX.sym("dq", 3)  # x, y, phi and their rates
    c, s = ca.cos(q[2]), ca.sin(q[2])
    height = ca.sin(slope) * q[0]  # uphill along x
    lagrangian = 0.5 * m * ca.sumsqr(dq[:2]) + 0.5 * J * dq[2] ** 2 - m * 9.81 * height
    E = ca.vertcat(ca.horzcat(c, c), ca.horzcat(s, s), ca.horzcat(L / 2, -L / 2)) / r  # wheel forces
    S = ca.vertcat(ca.horzcat(c, 0), ca.horzcat(s, 0), ca.horzcat(0, 1))  # q' = S [v, omega]
    wheel_speeds = ca.vertcat(c * dq[0] + s * dq[1] + L / 2 * dq[2], c * dq[0] + s * dq[1] - L / 2 * dq[2]) / r
    model = reduce_lagrangian(q, dq, E, lagrangian=lagrangian, kinematics=S,
                              dissipation=0.5 * friction * ca.sumsqr(wheel_speeds), name="incline",
                              state_labels=("x", "y", "phi", "v", "omega"), input_labels=("tau_r", "tau_l"))
    return make_robot(model, flatness=diff_drive_flatness, flat_order=3, angle_indices=(2,),
                      rotation_invariant=False, output_name="axle midpoint",
                      default_Q=(1e4, 1e4, 10, 1, 0.01), default_R=(1e5, 1e5), default_torque_limit=0.02)


def main(seconds: float = 10.0, plot: bool = False) -> dict[str, float]:
    """Open loop and NMPC on the incline from an offset start; RMS error after 2 s per controller, in m.

    ``plot``: also draw both paths over the reference (matplotlib).
    """
    robot, reference = incline_robot(), figure_eight()
    config = MPCConfig()  # the robot's own weights and torque limit
    x0 = start_state(robot, reference, (0.03, -0.03, 0.1))
    steps = int(round(seconds / config.dt))
    errors, records = {}, []
    for name, controller in (("open_loop", OpenLoop(robot, reference, config)),
                             ("nmpc", NonlinearMPC(robot, reference, config, solver="rti"))):
        record = run_closed_loop(controller, robot, reference, steps, config.dt, x0=x0, torque_limit=0.02)
        metrics = compute_metrics(record)
        records.append(record)
        errors[name] = metrics.rms_position_error_after_2s_m
        print(f"{name:>9}: RMS error after 2 s {1e3 * errors[name]:.4g} mm, failures {metrics.failures}, "
              f"peak torque {1e3 * metrics.max_abs_torque_nm:.3g} mN m")
    if plot:
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 5), constrained_layout=True)
        ax.plot(*records[0].reference_output[:, :2].T, "k--", lw=1, label="reference")
        for record in records:
            ax.plot(*record.output[:, :2].T, label=record.controller)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m] (uphill)")
        ax.set_ylabel("y [m]")
        ax.set_title(f"On a {0.05:g} rad incline, {seconds:g} s")
        ax.legend()
        plt.show()
    return errors


if __name__ == "__main__":
    main(plot=True)
