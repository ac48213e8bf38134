"""Figures of closed-loop runs (matplotlib, Agg backend; each function writes one PNG)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from .metrics import position_error
from .runner import ClosedLoopRecord

_COLOURS = {"open_loop": "C7", "nmpc": "C0", "lmpc": "C1", "nmpc+ekf": "C2", "lmpc+ekf": "C3", "nmpc+mhe": "C4",
            "lmpc+mhe": "C5"}
#: Floor of log-scale error plots in m (an exact start has zero error).
ERROR_FLOOR = 1e-9


def colour(controller: str, index: int = 0) -> str:
    """A fixed colour per controller name (others cycle from C2)."""
    return _COLOURS.get(controller, f"C{2 + index % 8}")


def _pyplot():
    import matplotlib.pyplot as plt

    return plt


def _width(index: int) -> float:
    """Line widths decreasing with the run's index, so that coinciding curves stay visible."""
    return max(0.8, 2.4 - 0.6 * index)


def _title(records: Sequence[ClosedLoopRecord], what: str) -> str:
    scenarios = sorted({r.scenario for r in records if r.scenario})
    return f"{what}: {', '.join(scenarios)}" if scenarios else what


def draw_obstacles(ax, obstacles: Sequence, t: float | None = None, times: np.ndarray | None = None) -> list:
    """Draw ``obstacles`` (``mpc.CircleObstacle``, ``mpc.HalfPlane``) on ``ax``; the artists drawn.

    A disc is filled grey with its radius grown by the robot's radius dashed; a moving one is
    drawn at time ``t`` (default: its start) with its centre's path over ``times``. A wall is a
    solid line, the line the robot's output point must stay behind dashed.
    """
    from matplotlib.patches import Circle

    artists: list = []
    for i, ob in enumerate(obstacles):
        label = "obstacle" if i == 0 else None
        if hasattr(ob, "radius"):
            centre = ob.center_at([0.0 if t is None else t])[0]
            artists.append(ax.add_patch(Circle(centre, ob.radius, color="0.55", alpha=0.8, zorder=4, label=label)))
            if ob.robot_radius > 0:
                artists.append(ax.add_patch(Circle(centre, ob.radius + ob.robot_radius, fill=False, ls="--",
                                                   color="0.35", lw=0.9, zorder=4,
                                                   label="+ robot radius" if i == 0 else None)))
            if callable(ob.center) and times is not None:
                track = ob.center_at(times)
                artists += ax.plot(track[:, 0], track[:, 1], ":", color="0.35", lw=0.8)
        else:
            n, b = np.asarray(ob.normal), ob.offset
            lo, hi = ax.get_xlim(), ax.get_ylim()
            span = np.linspace(-10, 10, 2)
            base = n * b
            direction = np.array([-n[1], n[0]])
            for shift, style in ((0.0, "-"), (ob.robot_radius, "--")):
                line = (base - shift * n)[None, :] + span[:, None] * direction[None, :]
                artists += ax.plot(line[:, 0], line[:, 1], style, color="0.3", lw=1.2 if shift == 0 else 0.8,
                                   label=("wall" if i == 0 else None) if shift == 0 else None)
            ax.set_xlim(lo)
            ax.set_ylim(hi)
    return artists


def plot_paths(records: Sequence[ClosedLoopRecord], path: Path, output_name: str = "Axle-midpoint") -> Path:
    """Output-point paths of ``records`` over the (dashed) reference of the first.

    ``output_name`` names the point in the title (the differential drive's axle midpoint by default).
    A reference along a geometric path (``record.path``) also shows the path's waypoints (squares,
    joined by a thin line: the polyline the path rounds).
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 5.5))
    ref = records[0].reference_positions
    route = records[0].path
    if route is not None:
        points = np.asarray(route.waypoints)
        if route.closed:
            points = np.vstack([points, points[:1]])
        ax.plot(points[:, 0], points[:, 1], "s-", color="0.6", lw=0.6, ms=4, label="waypoints", zorder=2)
        ref = np.vstack([ref, points])  # the plot's limits hold the whole route
    lo, hi = ref[:, :2].min(axis=0), ref[:, :2].max(axis=0)
    margin = 0.25 * (hi - lo).max() + 0.05
    lo, hi = lo - margin, hi + margin
    ref = records[0].reference_positions
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="reference", zorder=3)
    for i, rec in enumerate(records):
        c = colour(rec.controller, i)
        xy = rec.positions
        leaves = bool(np.any((xy < lo) | (xy > hi)))
        label = rec.controller + (" (leaves the plot)" if leaves else "")
        ax.plot(xy[:, 0], xy[:, 1], "-", color=c, lw=_width(i), label=label)
        ax.plot(*xy[0], "o", color=c, ms=5)
    ax.plot(*ref[0, :2], "kx", ms=7, label="reference start")
    ax.set(xlabel="x [m]", ylabel="y [m]", xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal",
           title=_title(records, f"{output_name} path (dots: start)"))
    draw_obstacles(ax, records[0].obstacles, times=records[0].t)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_position_error(records: Sequence[ClosedLoopRecord], path: Path, output_name: str = "Axle-midpoint") -> Path:
    """Output-point position error over time, log scale."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for i, rec in enumerate(records):
        ax.semilogy(rec.t, np.maximum(position_error(rec), ERROR_FLOOR), color=colour(rec.controller, i),
                    lw=_width(i), label=rec.controller)
    ax.axvline(2.0, color="k", lw=0.8, ls=":", label="t = 2 s (metrics 'after 2 s')")
    ax.set(xlabel="t [s]", ylabel="position error [m]", title=_title(records, f"{output_name} position error"))
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def plot_torques(records: Sequence[ClosedLoopRecord], path: Path) -> Path:
    """Commanded inputs (held over each sample), one panel per input, with the feedforward and the bounds."""
    plt = _pyplot()
    labels = records[0].input_labels or tuple(f"u{i}" for i in range(records[0].u_command.shape[1]))
    fig, axes = plt.subplots(len(labels), 1, figsize=(8, 2.75 * len(labels)), sharex=True, squeeze=False)
    for j, ax in enumerate(axes[:, 0]):
        ff = records[0].u_feedforward[:, j]
        ax.step(records[0].t[:-1], 1e3 * ff, where="post", color="k", lw=0.8, ls=":", label="feedforward")
        for i, rec in enumerate(records):
            label = rec.controller + (f" ({rec.clipped_samples} samples clipped)" if rec.clipped_samples else "")
            ax.step(rec.t[:-1], 1e3 * rec.u_command[:, j], where="post", color=colour(rec.controller, i),
                    lw=_width(i) * 0.8, label=label)
        bounds = sorted({float(b[j]) for r in records for b in (r.torque_bound, r.torque_limit)
                         if math.isfinite(b[j])})
        for b in bounds:
            kind = "actuator limit" if any(b == r.torque_limit[j] for r in records) else "controller bound"
            for sign in (1, -1):
                ax.axhline(sign * 1e3 * b, color="r", lw=1.0, ls="--",
                           label=f"{kind} ±{1e3 * b:g} mN m" if sign == 1 else None)
        ax.set_ylabel(_input_label(labels[j]))
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    axes[0, 0].set_title(_title(records, "Commanded inputs"))
    axes[-1, 0].set_xlabel("t [s]")
    return _save(fig, path)


def _input_label(name: str) -> str:
    """Axis label of an input: the wheels' torques by their side, others by name."""
    wheels = {"tau_r": r"right wheel $\tau$", "tau_l": r"left wheel $\tau$"}
    return f"{wheels.get(name, name)} [mN m]"


def plot_limited_states(records: Sequence[ClosedLoopRecord], path: Path) -> Path | None:
    """The states the robot limits itself (a car's steering angle) over time, with their limits (None: no limits)."""
    first = records[0]
    if first.state_lower is None and first.state_upper is None:
        return None
    lo = np.full(first.state.shape[1], -np.inf) if first.state_lower is None else np.asarray(first.state_lower)
    hi = np.full(first.state.shape[1], np.inf) if first.state_upper is None else np.asarray(first.state_upper)
    limited = [i for i in range(lo.size) if np.isfinite(lo[i]) or np.isfinite(hi[i])]
    plt = _pyplot()
    fig, axes = plt.subplots(len(limited), 1, figsize=(8, 3.2 * len(limited)), sharex=True, squeeze=False)
    for ax, i in zip(axes[:, 0], limited):
        ax.plot(first.t, first.reference_state[:, i], "k:", lw=0.9, label="reference")
        for j, rec in enumerate(records):
            ax.plot(rec.t, rec.state[:, i], color=colour(rec.controller, j), lw=_width(j) * 0.8, label=rec.controller)
        for b in (lo[i], hi[i]):
            if np.isfinite(b):
                ax.axhline(b, color="r", lw=1.0, ls="--", label="limit" if b == hi[i] else None)
        name = first.state_labels[i] if first.state_labels else f"x{i}"
        ax.set_ylabel(f"{name} [rad]" if name in ("delta", "phi") else name)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    axes[0, 0].set_title(_title(records, "Limited states (plant) and their limits"))
    axes[-1, 0].set_xlabel("t [s]")
    return _save(fig, path)


def plot_estimates(records: Sequence[ClosedLoopRecord], path: Path) -> Path | None:
    """Estimated against true state and input disturbance of the runs that had an estimator (None: none had).

    Panels: the estimate's output-point position error and heading error, each
    pseudo-velocity (true: black), and each input's disturbance estimate with
    the torque actually added to the plant (black; a model error is not a torque,
    so under a parameter mismatch there is no true curve to match).
    """
    runs = [r for r in records if r.estimate_output is not None]
    if not runs:
        return None
    first = runs[0]
    nx, nu = first.output.shape[1], first.u_command.shape[1]
    labels = first.state_labels or tuple(f"x{i}" for i in range(nx))
    pose = [*first.position_indices, first.heading_index]
    speeds = [i for i in range(nx) if i not in pose and labels[i] in ("v", "omega")] or \
        [i for i in range(nx) if i not in pose]
    cells = [("position", 0), ("heading", 0), *[("state", i) for i in speeds], *[("input", j) for j in range(nu)]]
    plt = _pyplot()
    rows = (len(cells) + 1) // 2
    fig, axes = plt.subplots(rows, 2, figsize=(11, 2.6 * rows), sharex=True, squeeze=False)
    t = first.t[:-1]
    estimates = [(rec, np.asarray(rec.estimate_output), np.asarray(rec.disturbance_estimate)) for rec in runs]
    for ax, (kind, k) in zip(axes.ravel(), cells):
        for i, (rec, est, dist) in enumerate(estimates):
            c, label = colour(rec.controller, i), rec.controller
            if kind == "position":
                err = est[:, pose[:2]] - rec.output[:-1, pose[:2]]
                ax.semilogy(t, np.maximum(1e3 * np.hypot(err[:, 0], err[:, 1]), 1e-6), color=c, lw=0.8, label=label)
            elif kind == "heading":
                err = est[:, pose[2]] - rec.output[:-1, pose[2]]
                ax.plot(t, np.degrees((err + np.pi) % (2 * np.pi) - np.pi), color=c, lw=0.8, label=label)
            elif kind == "state":
                ax.plot(t, est[:, k], color=c, lw=0.8, label=label)
            else:
                ax.plot(t, 1e3 * dist[:, k], color=c, lw=0.9, label=f"{label} estimate")
        if kind == "position":
            ax.set_ylabel("position estimate\nerror [mm]")
        elif kind == "heading":
            ax.set_ylabel("heading estimate\nerror [deg]")
        elif kind == "state":
            ax.plot(t, first.output[:-1, k], "k", lw=1.6, label="true (plant)", zorder=1)
            ax.set_ylabel(f"{labels[k]} ({first.output_name})")
        else:
            ax.step(t, 1e3 * first.disturbance[:, k], "k", where="post", lw=1.2, label="torque added to the plant",
                    zorder=1)
            names = first.input_labels or tuple(f"u{m}" for m in range(nu))
            ax.set_ylabel(f"disturbance on\n{_input_label(names[k])}")
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="upper right", fontsize=6)
    for ax in axes.ravel()[len(cells):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(_title(runs, f"Estimated against true state and disturbance ({first.sensor} sensor)"))
    return _save(fig, path)


def plot_solve_times(records: Sequence[ClosedLoopRecord], path: Path) -> Path:
    """Distributions of per-step solve times (box: quartiles, whiskers: 5th-95th percentile)."""
    plt = _pyplot()
    scenarios = list(dict.fromkeys(r.scenario for r in records))
    controllers = list(dict.fromkeys(r.controller for r in records))
    width = 0.8 / len(controllers)
    fig, ax = plt.subplots(figsize=(min(12.0, max(6.0, 1.4 * len(scenarios) + 1.5)), 4))
    for j, ctrl in enumerate(controllers):
        data, pos = [], []
        for i, scen in enumerate(scenarios):
            for rec in records:
                if rec.scenario == scen and rec.controller == ctrl:
                    data.append(np.maximum(1e3 * rec.solve_time, 1e-4))
                    pos.append(i + (j - (len(controllers) - 1) / 2) * width)
        if not data:
            continue
        box = ax.boxplot(data, positions=pos, widths=0.9 * width, whis=(5, 95), showfliers=True, patch_artist=True,
                         flierprops={"markersize": 2, "alpha": 0.4}, medianprops={"color": "k"},
                         manage_ticks=False)
        for patch in box["boxes"]:
            patch.set_facecolor(colour(ctrl, j))
            patch.set_alpha(0.7)
        ax.plot([], [], "s", color=colour(ctrl, j), label=ctrl)
    ax.set_yscale("log")
    ax.set_xticks(range(len(scenarios)), scenarios)
    ax.set(ylabel="solve time per step [ms]", title="Controller solve times (whiskers: 5th-95th percentile)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3, axis="y", which="both")
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    # tight_layout leaves a placeholder layout engine, for which savefig lays the figure out once more
    # (a draw without rendering) before drawing it: without an engine it draws once, the same pixels
    fig.set_layout_engine(None)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
