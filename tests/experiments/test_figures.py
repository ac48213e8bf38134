"""What the figures say, checked on the laid-out figure each plot function saves (no pixel comparisons).

Each plot is drawn from short open-loop runs, copied under compare's row names with their curves
shifted apart; the figure is caught as it is saved, and its texts and legends are measured:
none overlaps another or leaves the figure, no legend covers an axes, every axis is labelled
with a unit, the title names the scenario, and no two rows share a colour.
"""

import colorsys
import itertools
import re
from dataclasses import replace

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.text import Text

from experiments import plots
from experiments.scenarios import SCENARIOS, UNCOMPENSATED, run_scenario

#: The rows compare makes: the registry's controllers, with estimators and without compensation.
ROWS = ("open_loop", "nmpc", "lmpc", "mpcc", "nmpc+ekf", "lmpc+ekf", "nmpc+mhe", "lmpc+mhe",
        "nmpc-uncompensated", "lmpc-uncompensated", "nmpc-uncompensated+ekf", "lmpc-uncompensated+ekf")
UNIT = re.compile(r"\[[^\]]+\]|\(its model's units\)")


@pytest.fixture(scope="module")
def obstacle_run():
    return run_scenario(SCENARIOS["obstacle"], "open_loop", duration=2.0)


@pytest.fixture(scope="module")
def car_run():
    return run_scenario(SCENARIOS["car_offset"], "open_loop", duration=2.0)


@pytest.fixture
def saved(monkeypatch):
    """The figures saved while the test runs, each with what :func:`_measure` found as it was saved."""
    figures: list[tuple[Figure, dict]] = []
    original = Figure.savefig

    def keep(fig, *args, **kwargs):
        fig.canvas.draw()  # as laid out for the file, at the figure's own dpi (the file's scales it all)
        figures.append((fig, _measure(fig, fig.canvas.get_renderer())))
        return original(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    return figures


def _rows(record, names, with_estimates=False):
    """``record`` under each of ``names``, its positions shifted 2 cm further each (curves apart)."""
    rng = np.random.default_rng(0)
    out = []
    for i, name in enumerate(names):
        output = record.output.copy()
        output[:, list(record.position_indices)] += 0.02 * i
        extra = {}
        if with_estimates:
            k, nu = record.u_command.shape
            extra = {"estimate_output": output[:-1] + 1e-3 * rng.standard_normal(output[:-1].shape),
                     "disturbance_estimate": 1e-4 * rng.standard_normal((k, nu))}
        out.append(replace(record, controller=name, output=output, solve_time=record.solve_time * (1 + i),
                           **extra))
    return out


def _measure(fig, renderer):
    """Window extents, as drawn: the figure's texts (a legend as one box, its texts not again), its
    visible axes and their tight boxes (with their labels)."""
    legends = [*fig.legends, *(ax.get_legend() for ax in fig.axes if ax.get_legend() is not None)]
    skip = {id(t) for leg in legends for t in [*leg.get_texts(), leg.get_title()]}
    boxes = [("legend", leg.get_window_extent(renderer)) for leg in legends]
    axes = [ax for ax in fig.axes if ax.get_visible()]
    drawn = []  # tick labels: only those of ticks in view are drawn (the others keep stale positions)
    for axis in (a for ax in fig.axes for a in (ax.xaxis, ax.yaxis)):
        lo, hi = sorted(axis.get_view_interval())
        for locs, labels in ((axis.get_majorticklocs(), axis.get_majorticklabels()),
                             (axis.get_minorticklocs(), axis.get_minorticklabels())):
            skip |= {id(t) for t in labels}
            drawn += [t for loc, t in zip(locs, labels) if axis.axes in axes and lo - 1e-9 * abs(hi - lo) <= loc
                      <= hi + 1e-9 * abs(hi - lo)]
    for text in [*drawn, *(t for t in fig.findobj(Text) if id(t) not in skip)]:
        if not text.get_visible() or not text.get_text().strip():
            continue
        if text.axes is not None and not text.axes.get_visible():
            continue
        boxes.append((repr(text.get_text()), text.get_window_extent(renderer)))
    return {"page": fig.bbox.frozen(), "boxes": boxes, "axes": [ax.get_window_extent(renderer) for ax in axes],
            "tight": [ax.get_tightbbox(renderer) for ax in axes]}


def _check_layout(fig, layout, scenario):
    """Texts and legends apart and inside the figure, legends off every axes, axes labelled with units."""
    boxes, page = layout["boxes"], layout["page"]
    for what, box in boxes:
        assert page.x0 - 0.5 <= box.x0 and box.x1 <= page.x1 + 0.5, f"{what} leaves the figure sideways: {box}"
        assert page.y0 - 0.5 <= box.y0 and box.y1 <= page.y1 + 0.5, f"{what} leaves the figure: {box}"
    for (a, box_a), (b, box_b) in itertools.combinations(boxes, 2):  # at least 2 px apart
        assert not box_a.padded(1.0).overlaps(box_b.padded(1.0)), f"{a} overlaps {b}"
    for _, box in (b for b in boxes if b[0] == "legend"):
        for extent in layout["axes"]:
            assert not box.overlaps(extent), "a legend covers an axes (and its data)"
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert any(UNIT.search(ax.get_xlabel()) for ax in axes)
    for ax in axes:
        assert not ax.get_xlabel() or UNIT.search(ax.get_xlabel()), f"x axis label without a unit: {ax.get_xlabel()!r}"
        assert UNIT.search(ax.get_ylabel()) or ax.get_ylabel() == "scenario", \
            f"y axis label without a unit: {ax.get_ylabel()!r}"
    titles = [fig.get_suptitle(), *(ax.get_title() for ax in axes)]
    assert any(scenario in title for title in titles), f"no title names {scenario!r}: {titles}"


def _line_colours(ax, names):
    return {line.get_label(): line.get_color() for line in ax.get_lines() if line.get_label() in names}


def test_every_row_compare_makes_has_a_colour_no_other_row_has():
    colours = [plots.colour(name, i) for i, name in enumerate(ROWS)]
    others = [plots.colour(f"my_controller_{i}", i) for i in range(len(plots.OTHER_COLOURS))]
    everything = [np.array(to_rgb(c)) for c in colours + others]
    for (i, a), (j, b) in itertools.combinations(enumerate(everything), 2):
        assert np.abs(a - b).max() > 0.1, f"{(ROWS + tuple(others))[i]} and {(ROWS + tuple(others))[j]} look alike"
    # fixed per name: the index only matters for names compare does not make
    assert [plots.colour(name, 5) for name in ROWS] == colours


def test_an_uncompensated_row_is_its_compensated_row_lighter_in_the_same_hue():
    for name in ("nmpc", "lmpc", "nmpc+ekf", "lmpc+ekf"):
        light = name.replace("+", UNCOMPENSATED + "+") if "+" in name else name + UNCOMPENSATED
        (h1, l1, s1), (h2, l2, s2) = (colorsys.rgb_to_hls(*to_rgb(plots.colour(n))) for n in (name, light))
        assert h2 == pytest.approx(h1, abs=0.01) and l2 > l1 + 0.1, (name, light)


def test_axis_labels_name_the_unit_of_the_robots_states_and_inputs(car_run, obstacle_run):
    for record in (car_run, obstacle_run):
        for name in record.state_labels:
            assert UNIT.search(plots.state_axis_label(name)) and "its model" not in plots.state_axis_label(name)
        for name in record.input_labels:
            assert plots.input_axis_label(name).endswith("[mN m]") and name not in plots.input_axis_label(name)
    assert plots.state_axis_label("q7") == "q7 (its model's units)"


def test_paths_error_and_torques_keep_their_legends_off_the_data(obstacle_run, saved, tmp_path):
    records = _rows(obstacle_run, ("open_loop", "nmpc", "nmpc-uncompensated", "lmpc", "lmpc-uncompensated"))
    plots.plot_paths(records, tmp_path / "paths.png", output_name="Axle midpoint")
    plots.plot_position_error(records, tmp_path / "error.png")
    plots.plot_torques(records, tmp_path / "torques.png")
    assert len(saved) == 3
    for fig, layout in saved:
        _check_layout(fig, layout, "obstacle")
        for ax in fig.axes:
            drawn = _line_colours(ax, {r.controller for r in records})
            assert len(drawn) == len(records) and len(set(drawn.values())) == len(records), drawn
    paths = saved[0][0].axes[0]
    assert any(p.get_label() == "obstacle" for p in paths.patches)  # the disc is drawn and in the legend


def test_the_path_figure_is_as_wide_as_its_equal_aspect_axes_and_legend_need(obstacle_run, saved, tmp_path):
    plots.plot_paths(_rows(obstacle_run, ("open_loop", "nmpc")), tmp_path / "paths.png")
    (fig, layout), = saved
    legend, = (box for what, box in layout["boxes"] if what == "legend")
    # little blank on the right of the legend and between the axes' labels and the left edge
    assert layout["page"].x1 - legend.x1 < 0.5 * fig.dpi
    assert layout["tight"][0].x0 < 0.5 * fig.dpi


def test_the_car_s_limited_states_and_estimates_keep_their_legends_off_the_data(car_run, saved, tmp_path):
    records = _rows(car_run, ("nmpc+ekf", "lmpc+ekf", "nmpc+mhe"), with_estimates=True)
    assert plots.plot_limited_states(records, tmp_path / "limited.png") is not None
    assert plots.plot_estimates(records, tmp_path / "estimates.png") is not None
    assert len(saved) == 2
    for fig, layout in saved:
        _check_layout(fig, layout, "car_offset")
    estimates = saved[1][0]
    error_axis = estimates.axes[0].yaxis  # under two decades: plain numbers, not crowded "2 x 10^-1" minor labels
    assert estimates.axes[0].get_yscale() == "log" and error_axis.get_major_formatter()(0.2, 0) == "0.2"
    assert len(estimates.legends) == 1 and not any(ax.get_legend() for ax in estimates.axes)
    labels = [t.get_text() for t in estimates.legends[0].get_texts()]
    assert [r.controller for r in records] == labels[:3] and any("true" in label for label in labels)


def test_solve_times_of_every_scenario_have_labels_apart(obstacle_run, saved, tmp_path):
    records = [rec for i, scenario in enumerate(SCENARIOS) for rec in
               _rows(replace(obstacle_run, scenario=scenario), ROWS[: 2 + i % 5])]
    plots.plot_solve_times(records, tmp_path / "solve_times.png")
    (fig, layout), = saved
    _check_layout(fig, layout, "solve times")
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_yticklabels()] == list(SCENARIOS)
    assert ax.get_xscale() == "log" and "[ms]" in ax.get_xlabel()
    faces = {}
    for patch in ax.patches:  # the boxes, in the order of the records
        faces.setdefault(patch.get_facecolor()[:3], 0)
        faces[patch.get_facecolor()[:3]] += 1
    counts = {name: sum(r.controller == name for r in records) for name in dict.fromkeys(r.controller for r in records)}
    assert sorted(faces.values()) == sorted(counts.values())  # one colour per controller, none shared


def test_the_animation_shows_the_whole_disc_and_names_scenario_and_controller(obstacle_run, saved, tmp_path):
    from experiments.animate import animate_run

    record = replace(obstacle_run, controller="nmpc")  # 2 s: the disc (at t ~ 8 s) is off the path's extent
    animate_run(record, SCENARIOS["obstacle"].controller_model(), tmp_path / "run.gif", frames=2)
    fig, _ = saved[-1]
    ax = fig.axes[0]
    disc, = record.obstacles
    reach = disc.radius + disc.robot_radius
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    cx, cy = disc.center_at([0.0])[0]
    assert x0 <= cx - reach and cx + reach <= x1 and y0 <= cy - reach and cy + reach <= y1
    assert ax.get_title().startswith("obstacle / nmpc: t =")
    assert UNIT.search(ax.get_xlabel()) and UNIT.search(ax.get_ylabel())


def test_many_rows_keep_each_panel_s_legend_beside_its_panel(car_run, saved, tmp_path):
    names = [*ROWS, *(f"mine_{i}" for i in range(4))]  # 16 rows: two columns of entries
    plots.plot_torques(_rows(car_run, names), tmp_path / "torques.png")
    (fig, layout), = saved
    _check_layout(fig, layout, "car_offset")
    for ax in fig.axes:
        drawn = _line_colours(ax, set(names))
        assert len(set(drawn.values())) == len(names)
