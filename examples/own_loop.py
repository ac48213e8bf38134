"""
Your own control loop
=====================

Measure, prepare, step, apply: the NMPC's real-time iteration on the figure-eight, from a start
5 cm, -5 cm and 0.2 rad off the reference. Run: ``python examples/own_loop.py``.

The real-time iteration splits each step in two: ``prepare(t)`` (shift the
last plan and linearise, before the measurement) and ``step(x, t)`` (the
feedback with the measured state). A plain ``step(x, t)`` does both.
"""

from __future__ import annotations

import numpy as np

from models import Plant, diff_drive, figure_eight
from mpc import MPCConfig, NonlinearMPC


def main(seconds: float = 5.0, plot: bool = False) -> float:
    """Track the figure-eight from an offset start; returns the final axle-midpoint error in m.

    ``plot``: also draw the axle-midpoint error and the feedback's time per step (matplotlib).
    """
    model, reference = diff_drive(), figure_eight()  # Example 2.11 robot, mass-centre coordinates
    config = MPCConfig(horizon=20, dt=0.033, torque_limit=2e-3)
    controller = NonlinearMPC(model, reference, config, solver="rti")
    plant = Plant(model, config.dt)  # CVODES; the torque is held over each sample
    axle = reference.sample([0.0])[0, :5]  # the axle midpoint on the reference at t = 0 ...
    axle[:3] += [0.05, -0.05, 0.2]  # ... moved off it by 5 cm, -5 cm, 0.2 rad
    x = np.asarray(model.state_from_axle(axle)).ravel()  # the model's state (mass centre)
    steps = int(round(seconds / config.dt))
    solve_ms, errors = [], []
    for k in range(steps):
        t = k * config.dt
        controller.prepare(t)  # before the measurement: shift and linearise
        result = controller.step(x, t)  # with it: the feedback
        if not result.status.ok:
            raise RuntimeError(f"t = {t:.3f} s: {result.message}")
        solve_ms.append(1e3 * result.solve_time)
        x = plant.step(x, result.u)
        axle_now = np.asarray(model.axle_from_state(x)).ravel()[:2]
        errors.append(float(np.hypot(*(axle_now - reference.sample([(k + 1) * config.dt])[0, :2]))))
    error = np.asarray(model.axle_from_state(x)).ravel()[:2] - reference.sample([steps * config.dt])[0, :2]
    print(f"axle-midpoint error after {seconds:g} s: {np.hypot(*error):.2e} m; "
          f"feedback median {np.median(solve_ms):.3f} ms")
    if plot:
        import matplotlib.pyplot as plt

        times = config.dt * np.arange(1, steps + 1)
        fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(7, 5), constrained_layout=True)
        top.semilogy(times, errors)
        top.set_ylabel("axle-midpoint error [m]")
        top.set_title("Real-time iteration from an offset start")
        bottom.plot(times, solve_ms, ".", markersize=3)
        bottom.set_ylabel("feedback time [ms]")
        bottom.set_xlabel("t [s]")
        plt.show()
    return float(np.hypot(*error))


if __name__ == "__main__":
    main(plot=True)
