"""GIF of a closed-loop run: the robot (body, wheels, heading) following the reference.

For MPC runs stored with predictions, the predicted horizon (``x_pred``,
mapped to the axle midpoint) is drawn at every frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.robot import Robot

from .plots import colour, draw_obstacles
from .runner import ClosedLoopRecord


def robot_outline(pose: np.ndarray, track: float, wheel_radius: float) -> dict[str, np.ndarray]:
    """World-frame polylines of the robot at axle-midpoint ``pose`` = (x, y, phi).

    Returns ``body`` (closed polygon), ``right_wheel``, ``left_wheel`` (segments)
    and ``heading`` (a segment from the axle midpoint forwards), each (n, 2).
    The drawing is to scale: wheels 2 r long at +-L/2, body 1.4 L x 1.1 L.
    """
    x, y, phi = pose[:3]
    rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    half_w = 0.55 * track

    def world(points: np.ndarray) -> np.ndarray:
        return points @ rot.T + np.array([x, y])

    body = np.array([[-0.35, -1], [1.05, -1], [1.05, 1], [-0.35, 1], [-0.35, -1]]) * [track, half_w]
    wheel = np.array([[-wheel_radius, 0.0], [wheel_radius, 0.0]])
    return {
        "body": world(body),
        "right_wheel": world(wheel + [0.0, -track / 2]),
        "left_wheel": world(wheel + [0.0, track / 2]),
        "heading": world(np.array([[0.0, 0.0], [1.6 * track, 0.0]])),
    }


def robot_size(model: Robot) -> tuple[float, float]:
    """Drawing size of a robot: (track width or wheelbase, wheel radius) in m from its parameters."""
    params = getattr(model, "params", None)
    size = getattr(params, "L", None) or getattr(params, "wheelbase", None) or 0.05
    return float(size), float(getattr(params, "r", None) or 0.2 * size)


def _extent(record: ClosedLoopRecord) -> tuple[np.ndarray, np.ndarray]:
    """Lower-left and upper-right corners (m) of what the animation shows: the reference, the path and the
    discs (grown by the robot's radius, along their whole track when they move)."""
    points = [record.reference_positions, record.positions]
    for ob in record.obstacles:
        if hasattr(ob, "radius"):
            centres = ob.center_at(record.t)  # (a fixed disc's centre tiled over the samples)
            reach = ob.radius + ob.robot_radius
            points += [np.asarray(centres) - reach, np.asarray(centres) + reach]
    stacked = np.vstack(points)
    return stacked.min(axis=0), stacked.max(axis=0)


def animate_run(record: ClosedLoopRecord, model: Robot, path: Path, frames: int = 60, fps: int = 10,
                dpi: int = 64) -> Path:
    """Write a GIF of ``record`` to ``path`` (matplotlib PillowWriter).

    Parameters
    ----------
    record : ClosedLoopRecord
    model : Robot
        The controller's model (its size draws the robot and its
        ``output_from_state`` maps the predictions to the output point).
    frames : int
        Number of frames; the run is subsampled evenly to keep the file small.
    fps : int
    dpi : int
    """
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    if frames < 2:
        raise ValueError(f"frames must be at least 2; got {frames!r}")
    indices = np.unique(np.linspace(0, record.t.size - 1, frames).round().astype(int))
    size, wheel_radius = robot_size(model)
    ref, axle = record.reference_output, record.output
    fig, ax = plt.subplots(figsize=(5.2, 5.6))
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    trail, = ax.plot([], [], "-", color=colour(record.controller), lw=1.2, label=f"{record.controller} path")
    pred, = ax.plot([], [], ".-", color="m", lw=1, ms=3, label="predicted horizon")
    target, = ax.plot([], [], "kx", ms=6, label="reference now")
    body, = ax.plot([], [], "-", color="k", lw=1.2)
    heading, = ax.plot([], [], "-", color="r", lw=1.5)
    wheels = [ax.plot([], [], "-", color="k", lw=4, solid_capstyle="butt")[0] for _ in range(2)]
    lo, hi = _extent(record)
    pad = 0.15
    ax.set(xlim=(lo[0] - pad, hi[0] + pad), ylim=(lo[1] - pad, hi[1] + pad), xlabel="x [m]", ylabel="y [m]",
           aspect="equal")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=2, fontsize=8.5, frameon=False)
    ax.grid(alpha=0.3)
    fig.subplots_adjust(left=0.14, right=0.97, top=0.94, bottom=0.2)
    title = ax.set_title("", fontsize=10)
    static = [ob for ob in record.obstacles if not callable(getattr(ob, "center", None))]
    moving = [ob for ob in record.obstacles if callable(getattr(ob, "center", None))]
    draw_obstacles(ax, static)
    drawn: list = []
    predictions = record.predictions
    has_predictions = predictions is not None and predictions[0].shape[0] > 1
    to_axle = model.output_from_state

    def draw(k: int):
        outline = robot_outline(axle[k], size, wheel_radius)
        body.set_data(*outline["body"].T)
        heading.set_data(*outline["heading"].T)
        wheels[0].set_data(*outline["right_wheel"].T)
        wheels[1].set_data(*outline["left_wheel"].T)
        trail.set_data(axle[: k + 1, 0], axle[: k + 1, 1])
        target.set_data([ref[k, 0]], [ref[k, 1]])
        if has_predictions and predictions is not None and k < len(predictions):
            xp = predictions[k]
            xy = np.asarray(to_axle.map(xp.shape[0])(xp.T)).T[:, :2]
            pred.set_data(xy[:, 0], xy[:, 1])
        for artist in drawn:
            artist.remove()
        drawn[:] = draw_obstacles(ax, moving, t=float(record.t[k]))
        title.set_text(f"{record.scenario} / {record.controller}: t = {record.t[k]:5.2f} s")
        return body, heading, trail, pred, target, *wheels, title

    anim = FuncAnimation(fig, draw, frames=indices, blit=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(path, writer=PillowWriter(fps=fps), dpi=dpi)
    plt.close(fig)
    return path
