"""
Obstacles and walls
===================

A disc 3 cm beside the figure-eight at t = 8 s and a wall y <= 1.58 m (the path peaks at 1.6 m):
every MPC keeps out of both (soft rows with an exact penalty, so the problem stays feasible) and
rejoins the reference after them. Run: ``python examples/more/obstacles_and_walls.py``.
"""

from __future__ import annotations

import matplotlib.pyplot as plt

from experiments.metrics import compute_metrics
from experiments.plots import draw_obstacles
from experiments.runner import run_closed_loop
from models import diff_drive, figure_eight
from mpc import CircleObstacle, HalfPlane, LinearMPC, MPCConfig, NonlinearMPC

model, reference = diff_drive(), figure_eight()
disc = CircleObstacle(center=(1.826, 0.753), radius=0.05, robot_radius=0.05)  # 3 cm beside the path at t = 8 s
wall = HalfPlane(normal=(0.0, 1.0), offset=1.58)  # y <= 1.58 m
config = MPCConfig(constraints=(disc, wall))
records = []
for controller in (NonlinearMPC(model, reference, config, solver="rti"), LinearMPC(model, reference, config)):
    record = run_closed_loop(controller, model, reference, 400, config.dt)
    m = compute_metrics(record)
    records.append(record)
    print(f"{controller.name}: min clearance {1e3 * m.min_clearance_m:.3f} mm, {m.collisions} collisions, "
          f"error outside their windows {1e3 * m.rms_position_error_outside_obstacles_m:.4f} mm")

# %%
# The paths near the disc and the wall (the dashed lines are where the axle midpoint may go).
fig, ax = plt.subplots(figsize=(6, 5), constrained_layout=True)
ax.plot(*records[0].reference_output[:, :2].T, "k--", lw=1, label="reference")
for record in records:
    ax.plot(*record.output[:, :2].T, label=record.controller)
draw_obstacles(ax, (disc, wall))
ax.set_aspect("equal")
ax.set_xlabel("x [m]")
ax.set_ylabel("y [m]")
ax.legend(loc="lower left")
ax.set_title("13.2 s around a disc and under a wall")
plt.show()
