"""Figures of closed-loop runs (matplotlib, Agg backend; each function writes one PNG).

Every figure keeps its legends off the data (beside the axes, or below the panels), labels each
axis with its unit, names its scenario in the title and gives each controller row a colour no
other row shares (:func:`colour`).
"""

from __future__ import annotations

import inspect
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .metrics import position_error
from .runner import ClosedLoopRecord
from .scenarios import UNCOMPENSATED

#: The colour of each controller row compare makes (tab10); a row without the drive's compensation
#: (``nmpc-uncompensated``) gets its compensated row's colour lightened (:func:`colour`).
CONTROLLER_COLOURS = {"open_loop": "#7f7f7f", "nmpc": "#1f77b4", "lmpc": "#ff7f0e", "nmpc+ekf": "#2ca02c",
                      "lmpc+ekf": "#d62728", "nmpc+mhe": "#9467bd", "lmpc+mhe": "#8c564b", "mpcc": "#17becf"}
#: Colours of other controller names, by their index in the figure: none of them is in
#: :data:`CONTROLLER_COLOURS` nor a lightened one of those.
OTHER_COLOURS = ("#e377c2", "#bcbd22", "#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173")
#: How far a row without compensation is lightened towards white (0: not, 1: white).
UNCOMPENSATED_LIGHTENING = 0.4
#: Floor of log-scale error plots in m (an exact start has zero error).
ERROR_FLOOR = 1e-9
#: Axis names and units of the states the robots of :mod:`models` have (others: their name).
STATE_AXES = {"x": ("x", "m"), "y": ("y", "m"), "phi": (r"heading $\varphi$", "rad"),
              "delta": (r"steering angle $\delta$", "rad"), "v": ("speed v", "m/s"),
              "omega": (r"yaw rate $\omega$", "rad/s"), "delta_dot": (r"steering rate $\dot\delta$", "rad/s")}
#: Axis names of the inputs the robots of :mod:`models` have (others: their name); all in mN m.
INPUT_AXES = {"tau_r": r"right wheel $\tau$", "tau_l": r"left wheel $\tau$", "tau_drive": r"drive $\tau$",
              "tau_steer": r"steering $\tau$"}


def colour(controller: str, index: int = 0) -> str:
    """The colour of a controller row (hex): fixed per name for the rows compare makes.

    ``<name>-uncompensated`` is ``<name>``'s colour lightened (:data:`UNCOMPENSATED_LIGHTENING`);
    another name gets ``OTHER_COLOURS[index % 7]``, so names at different indices (< 7 apart) of
    one figure differ.
    """
    from matplotlib.colors import to_hex, to_rgb

    base = controller.replace(UNCOMPENSATED, "")
    if base in CONTROLLER_COLOURS:
        rgb = to_rgb(CONTROLLER_COLOURS[base])
        if base != controller:
            r, g, b = (c + UNCOMPENSATED_LIGHTENING * (1.0 - c) for c in rgb)
            rgb = (r, g, b)
        return to_hex(rgb)
    return OTHER_COLOURS[index % len(OTHER_COLOURS)]


def state_axis_label(name: str) -> str:
    """Axis label of a state: its name and unit (``speed v [m/s]``); an unknown name as it is."""
    if name in STATE_AXES:
        what, unit = STATE_AXES[name]
        return f"{what} [{unit}]"
    return f"{name} (its model's units)"


def input_axis_label(name: str) -> str:
    """Axis label of an input in mN m: the wheels' torques by their side, others by name."""
    return f"{INPUT_AXES.get(name, name)} [mN m]"


def _pyplot():
    import matplotlib.pyplot as plt

    return plt


def _width(index: int) -> float:
    """Line widths decreasing with the run's index, so that coinciding curves stay visible."""
    return max(0.8, 2.4 - 0.6 * index)


def _title(records: Sequence[ClosedLoopRecord], what: str) -> str:
    scenarios = sorted({r.scenario for r in records if r.scenario})
    return f"{what}: {', '.join(scenarios)}" if scenarios else what


def _legend_beside(ax, fontsize: float = 8) -> Any:
    """``ax``'s legend outside it, on its right (top-aligned), where it hides no data (in two columns
    when one would be higher than the panel)."""
    lines = sum(label.count("\n") + 1 for label in ax.get_legend_handles_labels()[1])
    high = lines * 1.45 * fontsize / 72 > ax.get_position().height * ax.figure.get_figheight()  # (inches)
    return ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=fontsize,
                     ncol=2 if high else 1)


def _legend_below(fig, axes: Sequence) -> Any:
    """One legend of every labelled artist of ``axes`` (each label once), below the panels."""
    entries: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    return fig.legend(list(entries.values()), list(entries), loc="lower center", ncol=min(3, len(entries)),
                      fontsize=8, frameon=False)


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
    ref = records[0].reference_positions
    route = records[0].path
    points = None
    if route is not None:
        points = np.asarray(route.waypoints)
        if route.closed:
            points = np.vstack([points, points[:1]])
        ref = np.vstack([ref, points])  # the plot's limits hold the whole route
    lo, hi = ref[:, :2].min(axis=0), ref[:, :2].max(axis=0)
    margin = 0.25 * (hi - lo).max() + 0.05
    lo, hi = lo - margin, hi + margin
    fig, ax = _pyplot().subplots(figsize=(8.0, 5.5))
    if points is not None:
        ax.plot(points[:, 0], points[:, 1], "s-", color="0.6", lw=0.6, ms=4, label="waypoints", zorder=2)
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
    legend = _legend_beside(ax)
    ax.grid(alpha=0.3)
    # the figure as wide as the equal-aspect axes (4.6 in high), their labels and the legend need
    legend_width = legend.get_window_extent().width / fig.dpi
    fig.set_figwidth(1.0 + 4.6 * (hi[0] - lo[0]) / (hi[1] - lo[1]) + legend_width + 0.3)
    return _save(fig, path)


def plot_position_error(records: Sequence[ClosedLoopRecord], path: Path, output_name: str = "Axle-midpoint") -> Path:
    """Output-point position error over time, log scale."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8.6, 3.8))
    for i, rec in enumerate(records):
        ax.semilogy(rec.t, np.maximum(position_error(rec), ERROR_FLOOR), color=colour(rec.controller, i),
                    lw=_width(i), label=rec.controller)
    ax.axvline(2.0, color="k", lw=0.8, ls=":", label="t = 2 s (metrics\n'after 2 s' start)")
    ax.set(xlabel="t [s]", ylabel="position error [m]", title=_title(records, f"{output_name} position error"))
    _legend_beside(ax)
    _grid(ax)
    return _save(fig, path)


def _grid(ax) -> None:
    """Major grid lines, and fainter minor ones on a log axis."""
    ax.grid(alpha=0.3)
    ax.grid(alpha=0.12, which="minor")


def plot_torques(records: Sequence[ClosedLoopRecord], path: Path) -> Path:
    """Commanded inputs (held over each sample), one panel per input, with the feedforward and the bounds."""
    plt = _pyplot()
    labels = records[0].input_labels or tuple(f"u{i}" for i in range(records[0].u_command.shape[1]))
    fig, axes = plt.subplots(len(labels), 1, figsize=(9, 2.75 * len(labels) + 0.3), sharex=True, squeeze=False)
    for j, ax in enumerate(axes[:, 0]):
        ff = records[0].u_feedforward[:, j]
        ax.step(records[0].t[:-1], 1e3 * ff, where="post", color="k", lw=0.8, ls=":", label="feedforward")
        for i, rec in enumerate(records):
            label = rec.controller + (f"\n({rec.clipped_samples} samples clipped)" if rec.clipped_samples else "")
            ax.step(rec.t[:-1], 1e3 * rec.u_command[:, j], where="post", color=colour(rec.controller, i),
                    lw=_width(i) * 0.8, label=label)
        bounds = sorted({float(b[j]) for r in records for b in (r.torque_bound, r.torque_limit)
                         if math.isfinite(b[j])})
        for b in bounds:
            kind = "actuator limit" if any(b == r.torque_limit[j] for r in records) else "controller bound"
            for sign in (1, -1):
                ax.axhline(sign * 1e3 * b, color="r", lw=1.0, ls="--",
                           label=f"{kind}\n±{1e3 * b:g} mN m" if sign == 1 else None)
        ax.set_ylabel(input_axis_label(labels[j]))
        ax.grid(alpha=0.3)
        _legend_beside(ax, fontsize=7.5)
    axes[0, 0].set_title(_title(records, "Commanded inputs"))
    axes[-1, 0].set_xlabel("t [s]")
    return _save(fig, path)


def plot_limited_states(records: Sequence[ClosedLoopRecord], path: Path) -> Path | None:
    """The states the robot limits itself (a car's steering angle) over time, with their limits (None: no limits)."""
    first = records[0]
    if first.state_lower is None and first.state_upper is None:
        return None
    lo = np.full(first.state.shape[1], -np.inf) if first.state_lower is None else np.asarray(first.state_lower)
    hi = np.full(first.state.shape[1], np.inf) if first.state_upper is None else np.asarray(first.state_upper)
    limited = [i for i in range(lo.size) if np.isfinite(lo[i]) or np.isfinite(hi[i])]
    plt = _pyplot()
    fig, axes = plt.subplots(len(limited), 1, figsize=(9, 3.2 * len(limited)), sharex=True, squeeze=False)
    for ax, i in zip(axes[:, 0], limited):
        ax.plot(first.t, first.reference_state[:, i], "k:", lw=0.9, label="reference")
        for j, rec in enumerate(records):
            ax.plot(rec.t, rec.state[:, i], color=colour(rec.controller, j), lw=_width(j) * 0.8, label=rec.controller)
        for b in (lo[i], hi[i]):
            if np.isfinite(b):
                ax.axhline(b, color="r", lw=1.0, ls="--", label="limit" if b == hi[i] else None)
        ax.set_ylabel(state_axis_label(first.state_labels[i] if first.state_labels else f"x{i}"))
        ax.grid(alpha=0.3)
        _legend_beside(ax)
    axes[0, 0].set_title(_title(records, "Limited states (plant) and their limits"))
    axes[-1, 0].set_xlabel("t [s]")
    return _save(fig, path)


def plot_estimates(records: Sequence[ClosedLoopRecord], path: Path) -> Path | None:
    """Estimated against true state and input disturbance of the runs that had an estimator (None: none had).

    Panels: the estimate's output-point position error and heading error, each
    pseudo-velocity (true: black), and each input's disturbance estimate with
    the torque actually added to the plant (black; a model error is not a torque,
    so under a parameter mismatch there is no true curve to match). One legend,
    below the panels.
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
    fig, axes = plt.subplots(rows, 2, figsize=(11, 2.6 * rows + 0.6), sharex=True, squeeze=False)
    t = first.t[:-1]
    truth = "true value (the plant's state; the torque added to the plant)"
    estimates = [(rec, np.asarray(rec.estimate_output), np.asarray(rec.disturbance_estimate)) for rec in runs]
    for ax, (kind, k) in zip(axes.ravel(), cells):
        for i, (rec, est, dist) in enumerate(estimates):
            style = {"color": colour(rec.controller, i), "lw": 0.6 * _width(i), "label": rec.controller}
            if kind == "position":
                err = est[:, pose[:2]] - rec.output[:-1, pose[:2]]
                ax.semilogy(t, np.maximum(1e3 * np.hypot(err[:, 0], err[:, 1]), 1e-6), **style)
            elif kind == "heading":
                err = est[:, pose[2]] - rec.output[:-1, pose[2]]
                ax.plot(t, np.degrees((err + np.pi) % (2 * np.pi) - np.pi), **style)
            elif kind == "state":
                ax.plot(t, est[:, k], **style)
            else:
                ax.plot(t, 1e3 * dist[:, k], **style)
        if kind == "position":
            ax.set_ylabel("position estimate\nerror [mm]")
        elif kind == "heading":
            ax.set_ylabel("heading estimate\nerror [deg]")
        elif kind == "state":
            ax.plot(t, first.output[:-1, k], "k", lw=1.6, label=truth, zorder=1)
            ax.set_ylabel(f"{state_axis_label(labels[k])}\n({first.output_name})")
        else:
            ax.step(t, 1e3 * first.disturbance[:, k], "k", where="post", lw=1.6, label=truth, zorder=1)
            names = first.input_labels or tuple(f"u{m}" for m in range(nu))
            ax.set_ylabel(f"disturbance on\n{input_axis_label(names[k])}")
        _grid(ax)
    for ax in axes.ravel()[len(cells):]:
        ax.set_visible(False)
    for column in axes.T:  # the lowest panel of each column shows the time
        lowest = [ax for ax in column if ax.get_visible()][-1]
        lowest.set_xlabel("t [s]")
        lowest.xaxis.set_tick_params(labelbottom=True)
    fig.suptitle(_title(runs, f"Estimated against true state and disturbance ({first.sensor} sensor)"))
    return _save(fig, path, below=_legend_below(fig, axes.ravel()[:len(cells)]))


def plot_solve_times(records: Sequence[ClosedLoopRecord], path: Path) -> Path:
    """Distributions of per-step solve times, a row per scenario (box: quartiles, whiskers: 5th-95th percentile).

    The boxes of a scenario's runs sit side by side in its row, in the order of ``records``.
    """
    plt = _pyplot()
    scenarios = list(dict.fromkeys(r.scenario for r in records))
    rows = [[r for r in records if r.scenario == scen] for scen in scenarios]
    controllers = list(dict.fromkeys(r.controller for r in records))
    height = 0.8 / max(len(row) for row in rows)
    fig, ax = plt.subplots(figsize=(9.5, max(2.8, 1.4 + (0.3 + 0.09 * max(len(row) for row in rows)) * len(rows))))
    data, positions, faces = [], [], []
    for i, row in enumerate(rows):
        for j, rec in enumerate(row):
            data.append(np.maximum(1e3 * rec.solve_time, 1e-4))
            positions.append(i + (j - (len(row) - 1) / 2) * height)  # top to bottom in the order of the row
            faces.append(colour(rec.controller, controllers.index(rec.controller)))
    sideways = {"orientation": "horizontal"} if "orientation" in inspect.signature(ax.boxplot).parameters \
        else {"vert": False}  # (matplotlib < 3.10)
    box = ax.boxplot(data, positions=positions, widths=0.85 * height, whis=(5, 95), showfliers=True,
                     patch_artist=True, manage_ticks=False, flierprops={"markersize": 2, "alpha": 0.4},
                     medianprops={"color": "k"}, **sideways)
    for patch, face in zip(box["boxes"], faces):
        patch.set_facecolor(face)
        patch.set_alpha(0.8)
    for ctrl in controllers:
        ax.plot([], [], "s", ms=8, color=colour(ctrl, controllers.index(ctrl)), label=ctrl)
    ax.set_xscale("log")
    ax.set_yticks(range(len(scenarios)), scenarios)
    ax.set_ylim(len(scenarios) - 0.5, -0.5)  # the first scenario on top
    ax.set(xlabel="solve time per step [ms]", ylabel="scenario",
           title="Controller solve times\n(box: quartiles, line: median, whiskers: 5th-95th percentile)")
    _legend_beside(ax)
    ax.grid(alpha=0.3, axis="x")
    ax.grid(alpha=0.12, axis="x", which="minor")
    return _save(fig, path)


def _readable_log_ticks(ax) -> None:
    """A log axis of ``ax`` spanning less than two decades labelled in plain numbers at 1, 2 and 5 of each decade.

    (Over so few decades matplotlib labels the minor ticks 2..9 in scientific notation, which crowd into
    each other near the top of each decade.)
    """
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    for axis, scale, limits in ((ax.xaxis, ax.get_xscale(), ax.get_xlim()), (ax.yaxis, ax.get_yscale(), ax.get_ylim())):
        lo, hi = sorted(limits)
        if scale == "log" and lo > 0 and math.log10(hi / lo) < 2.0:
            axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            axis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
            axis.set_minor_formatter(NullFormatter())


def _save(fig, path: Path, below: Any = None) -> Path:
    """Lay ``fig`` out (room kept for a legend ``below`` the panels), write it to ``path`` and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for ax in fig.axes:
        _readable_log_ticks(ax)
    bottom = 0.0
    if below is not None:
        bottom = below.get_window_extent().height / fig.bbox.height + 0.01
    fig.tight_layout(rect=(0.0, bottom, 1.0, 1.0))
    # tight_layout leaves a placeholder layout engine, for which savefig lays the figure out once more
    # (a draw without rendering) before drawing it: without an engine it draws once, the same pixels
    fig.set_layout_engine(None)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
