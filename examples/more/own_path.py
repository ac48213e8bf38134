"""
Your own path
=============

Waypoints -> a smooth path -> its time-optimal timing at 80 % of the torque limit -> the NMPC's
real-time iteration tracking it from an offset start; then the same path followed by the
path-following MPC (MPCC) with the full limit. The figure: the timed speed along the path against
the raw optimum, and the inverse-dynamics torques against the limit and the margin.
Run: ``python examples/more/own_path.py``.
"""

from __future__ import annotations

import numpy as np

from models import Plant, diff_drive, path_from_waypoints, time_optimal
from models.feedforward import sample_reference
from models.path_projection import project_on_path
from mpc import MPCConfig, NonlinearMPC, PathFollowingMPC

WAYPOINTS = [(0.2, 0.2), (1.6, 0.2), (1.6, 0.9), (0.6, 0.9), (0.6, 1.5)]  # x, y in m: a planner's corners
LIMIT = 5e-3  # N m per wheel


def main(figure: str | None = None, show: bool = False, waypoints=WAYPOINTS) -> dict[str, float]:
    """Track the timed path and follow the path; returns the figures of merit (and draws the figure)."""
    robot = diff_drive()
    path = path_from_waypoints(waypoints, smoothing=0.15)  # corners rounded to >= 0.15 m radius
    reference = time_optimal(path, robot, torque_limit=LIMIT, margin=0.2)  # 20 % of the limit kept free
    report = reference.report
    assert report is not None  # (time_optimal always reports)
    print(f"path {path.length:.3f} m; least time {report.optimal_duration:.3f} s, smoothed "
          f"{report.duration:.3f} s (+{report.smoothing_cost:.3f} s)")

    config = MPCConfig(torque_limit=LIMIT)
    controller = NonlinearMPC(robot, reference, config, solver="rti")
    plant = Plant(robot, config.dt)
    axle = reference.sample([0.0])[0, :5]
    axle[:3] += [0.03, -0.03, 0.1]  # start 3 cm, -3 cm and 0.1 rad off
    x = np.asarray(robot.state_from_axle(axle)).ravel()
    steps = int(np.ceil(report.duration / config.dt)) + 10
    tracked = []
    for k in range(steps):
        result = controller.step(x, k * config.dt)
        x = plant.step(x, result.u)
        tracked.append(np.asarray(robot.axle_from_state(x)).ravel()[:2])
    late = np.array(tracked)[int(2.0 / config.dt):]
    contour = project_on_path(path, late).distance
    print(f"tracking: contouring error after 2 s {1e3 * contour.max():.3f} mm at most")

    follower = PathFollowingMPC(robot, path, config, solver="rti")  # full limit, its own speed
    x = np.asarray(robot.state_from_axle(axle)).ravel()
    end = np.asarray(path.position(path.length)).ravel()
    lap = np.nan
    for k in range(steps):
        x = plant.step(x, follower.step(x, k * config.dt).u)
        if np.hypot(*(np.asarray(robot.axle_from_state(x)).ravel()[:2] - end)) < 5e-3:
            lap = (k + 1) * config.dt
            break
    full = time_optimal(path, robot, torque_limit=LIMIT).report  # the least time at the full limit
    assert full is not None
    optimum = full.optimal_duration
    print(f"path following: at the end after {lap:.3f} s, {lap / optimum:.3f} of the least time at the full limit")

    if figure is not None or show:
        draw(robot, reference, figure, show)
    return {"contour_max_m": float(contour.max()), "lap_s": float(lap), "lap_over_optimal": float(lap / optimum)}


def draw(robot, reference, figure: str | None, show: bool) -> None:
    """The timed speed against the raw optimum (top) and the torques against the limit (bottom), along s."""
    import matplotlib.pyplot as plt

    report = reference.report
    t = np.arange(0.0, report.duration, 1e-3)
    samples = sample_reference(robot, reference, t)
    s = np.asarray(reference.time_law.map(t.size)(t.reshape(1, -1))).ravel()
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(7, 6), constrained_layout=True)
    top.plot(report.profile.s, np.sqrt(np.maximum(report.profile.b, 0.0)), color="0.6", lw=2,
             label=f"least time: {report.optimal_duration:.2f} s (bang-bang)")
    top.plot(s, samples.state[:, 3], "C0", lw=1.2, label=f"reference: {report.duration:.2f} s (smoothed)")
    top.set(ylabel="speed s' [m/s]", title="Time-optimal timing of the path, 80 % of the torque limit")
    top.legend(fontsize=8, loc="lower center")
    for i, label in enumerate(robot.input_labels):
        bottom.plot(s, 1e3 * samples.torque[:, i], f"C{i + 1}", lw=1, label=label)
    for level, style, text in ((LIMIT, "k-", "limit"), (0.8 * LIMIT, "k--", "limit - margin")):
        bottom.axhline(1e3 * level, color="k", ls=style[1:], lw=0.8, label=text)
        bottom.axhline(-1e3 * level, color="k", ls=style[1:], lw=0.8)
    bottom.set(xlabel="arc length s [m]", ylabel="inverse-dynamics torque [mN m]")
    bottom.legend(fontsize=8, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.2))
    if figure is not None:
        fig.savefig(figure, dpi=110)
    if show:
        plt.show()  # (the gallery's build keeps the figure it shows)
    else:
        plt.close(fig)


if __name__ == "__main__":
    main(show=True)
