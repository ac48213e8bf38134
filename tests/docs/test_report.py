"""Reports and tables: ``report.html`` of a comparison and of a campaign folder, the tables of ``compare`` and
``bench`` in every format, and the README front page's size."""

from __future__ import annotations

import base64
import csv
import json
import re
from pathlib import Path

import pytest

from experiments.compare import (
    BRIEF_COLUMNS,
    SUMMARY_COLUMNS,
    format_error_table,
    format_table,
    run_comparison,
    write_outputs,
)
from experiments.report import TABLE_FORMATS, render_table, write_campaign_report
from experiments.scenarios import SCENARIOS

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    """Open loop on two scenarios for 1 s, written by write_outputs (what ``compare`` writes)."""
    out = tmp_path_factory.mktemp("comparison")
    runs = run_comparison([SCENARIOS["nominal"], SCENARIOS["saturation"]], ["open_loop"], duration=1.0)
    files = write_outputs(runs, out)
    return runs, out, files


def test_the_comparison_report_embeds_every_figure_and_the_summary(comparison):
    runs, out, files = comparison
    report = out / "report.html"
    assert report in files and json.loads((out / "manifest.json").read_text())["files"].count("report.html") == 1
    text = report.read_text()
    figures = [f for f in files if f.suffix == ".png"]
    assert len(figures) >= 5  # paths, errors, torques of each scenario and the solve times
    for figure in figures:  # each embedded, byte for byte
        assert base64.b64encode(figure.read_bytes()).decode() in text, figure.name
    assert "<img" in text and 'src="data:image/png;base64,' in text and "src=\"" + figures[0].name not in text
    summary = text.split('id="summary"', 1)[1].split("</table>", 1)[0]
    rows = re.findall(r"<tr>(.*?)</tr>", summary, flags=re.S)
    assert len(rows) == 1 + len(runs)  # the header and one row per run
    assert all(f"<td>{run.record.scenario}" in summary or f">{run.record.scenario}<" in summary for run in runs)
    for name in ("nominal", "saturation"):
        assert f'id="scenario-{name}"' in text and SCENARIOS[name].description in text
    assert "torque_limit" in text and "0.001" in text  # the saturation scenario's setting
    assert "numpy" in text and "casadi" in text and "cores" in text  # versions and machine


def test_the_comparison_report_is_written_before_the_manifest(comparison):
    _, out, _ = comparison
    assert (out / "report.html").stat().st_mtime_ns <= (out / "manifest.json").stat().st_mtime_ns
    assert not (out / "INCOMPLETE").exists()


def test_the_summary_table_has_the_same_cells_in_every_format(comparison):
    runs, _, _ = comparison
    rows = [run.summary() for run in runs]
    markdown = format_table(rows, "markdown").splitlines()
    assert len(markdown) == 2 + len(rows)
    cells = [c.strip() for c in re.split(r"(?<!\\)\|", markdown[2])[1:-1]]
    assert len(cells) == len(SUMMARY_COLUMNS)  # the bar of "max |u|" is escaped, not a column
    assert cells[:2] == [rows[0]["scenario"], rows[0]["controller"]]
    assert cells[2] == f"{1e3 * rows[0]['rms_position_error_m']:.3g}"
    text = format_table(rows, "text")
    assert all(cell in text for cell in cells)
    with pytest.raises(ValueError, match="fmt"):
        format_table(rows, "latex")
    brief = format_table(rows, "markdown", "brief").splitlines()
    header = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", brief[0])[1:-1]]
    titles = {key: title for title, key, _ in SUMMARY_COLUMNS}
    assert header == [titles[key] for key in BRIEF_COLUMNS]
    brief_cells = [c.strip() for c in re.split(r"(?<!\\)\|", brief[2])[1:-1]]
    assert brief_cells == [cells[i] for i, (_, key, _) in enumerate(SUMMARY_COLUMNS) if key in BRIEF_COLUMNS]
    with pytest.raises(ValueError, match="columns"):
        format_table(rows, "text", "some")


def test_the_error_table_has_one_cell_per_scenario_and_controller():
    rows = [{"scenario": "a", "controller": "x", "rms_position_error_after_2s_m": 1.5e-3},
            {"scenario": "a", "controller": "y", "rms_position_error_after_2s_m": float("nan")},
            {"scenario": "b", "controller": "y", "rms_position_error_after_2s_m": 2.25e-2}]
    lines = format_error_table(rows, "markdown").splitlines()
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    assert cells[0] == ["scenario (RMS err >2s [mm])", "x", "y"]
    assert cells[2:] == [["a", "1.5", "-"], ["b", "-", "22.5"]]
    with pytest.raises(ValueError, match="numeric summary column"):
        format_error_table(rows, "text", key="controller")


def test_render_table_aligns_escapes_and_checks_its_arguments():
    table = render_table(["name", "value"], [["a", "1.50"], ["long name", "10.25"]], "text", ["left", "right"])
    lines = table.splitlines()
    assert lines[2].startswith("a ") and lines[2].endswith(" 1.50") and len({len(line) for line in lines}) == 1
    markdown = render_table(["|x|"], [["a|b"]], "markdown").splitlines()
    assert markdown[0].replace(" ", "") == "|\\|x\\||" and markdown[2].replace(" ", "") == "|a\\|b|"
    assert "<table>" in render_table(["a"], [["<b>"]], "html") and "&lt;b&gt;" in render_table(["a"], [["<b>"]],
                                                                                            "html")
    assert set(TABLE_FORMATS) == {"text", "markdown", "html"}
    with pytest.raises(ValueError, match="align"):
        render_table(["a", "b"], [["1", "2"]], "text", ["left"])


def test_the_bench_tables_come_in_markdown():
    from experiments.bench.controllers import BENCH_COLUMNS, format_rows
    from experiments.bench.estimation import format_table as estimation_table

    row = {"variant": "rti", "horizon": 20, "median_ms": 0.1234, "p95_ms": 0.2, "max_ms": 1.0,
           "iterations_median": 1.0, "failures": 0, "rms_position_error_after_2s_m": 4.3e-6, "cost_vs_ipopt": 1.0032,
           "median_vs_N20": 1.0}
    lines = format_rows([row], "markdown").splitlines()
    assert [c.strip() for c in lines[0].strip("|").split("|")] == [t for t, _, _ in BENCH_COLUMNS]
    assert [c.strip() for c in lines[2].strip("|").split("|")][:4] == ["rti", "20", "0.123", "0.200"]
    assert "0.0043" in lines[2] and "1.0032" in lines[2]
    est = {"estimator": "ekf", "median_ms": 0.02, "p95_ms": 0.03, "max_ms": 0.1, "rms_position_mm": 0.3,
           "rms_heading_mrad": 2.0, "rms_disturbance_mNm": 0.05, "bounded_qp_samples": 0, "fallback_samples": 0}
    assert estimation_table([est], "markdown").splitlines()[2].startswith("| ekf")


def test_the_campaign_report_holds_its_summary_settings_and_figures(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = {"fingerprint": "abc", "name": "tiny", "description": "two controllers, three samples",
            "samples": 3, "seed": 7, "parameters": {"plant.m": {"dist": "uniform", "low": 0.7, "high": 1.3}}}
    (tmp_path / "campaign.json").write_text(json.dumps(spec))
    summary = [{"controller": "open_loop", "runs": 3, "finished": 3, "success_rate": 0.0, "rms_error_median_m": 1.2,
                "rms_error_p95_m": 2.0, "rms_error_worst_m": 2.5, "rms_error_after_2s_median_m": 1.3,
                "rms_error_after_2s_p95_m": 2.1, "rms_error_after_2s_worst_m": 2.6, "p_beats_open_loop": None,
                "fallback_steps": 0, "solve_time_median_ms": 0.02, "solve_time_p95_ms": 0.05,
                "solve_time_max_ms": 1.0},
               {"controller": "nmpc", "runs": 3, "finished": 2, "success_rate": 2 / 3, "rms_error_median_m": 0.0095,
                "rms_error_p95_m": 0.016, "rms_error_worst_m": 0.024, "rms_error_after_2s_median_m": 8.3e-4,
                "rms_error_after_2s_p95_m": 1.8e-3, "rms_error_after_2s_worst_m": 2.3e-3, "p_beats_open_loop": 1.0,
                "fallback_steps": 0, "solve_time_median_ms": 0.05, "solve_time_p95_ms": 0.18,
                "solve_time_max_ms": 178.0}]
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    with (tmp_path / "results.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["sample", "controller", "status"])
        writer.writerows([[0, "open_loop", "ok"], [0, "nmpc", "ok"], [1, "nmpc", "error"]])
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    fig.savefig(tmp_path / "ecdf_rms_error.png")
    plt.close(fig)
    report = write_campaign_report(tmp_path)
    text = report.read_text()
    assert report == tmp_path / "report.html"
    assert base64.b64encode((tmp_path / "ecdf_rms_error.png").read_bytes()).decode() in text
    assert "Campaign tiny" in text and "two controllers, three samples" in text
    assert "9.5 / 16 / 24" in text  # the nmpc's RMS errors in mm
    assert "66.7%" in text and "100.0%" in text
    assert "error 1, ok 2" in text  # runs by status
    assert "plant.m" in text and "uniform" in text  # the settings
    with pytest.raises(ValueError, match="campaign.json"):
        write_campaign_report(tmp_path / "elsewhere")


def test_the_front_page_has_at_most_200_lines_and_what_the_readme_tests_read():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    assert "<!-- loop-example -->\n```python" in text and "<!-- run -->\n```python" in text
    assert "[heavy_circle]" in text.split("```toml\n", 1)[1]
    for image in re.findall(r"!\[[^]]*\]\(([^)]+)\)", text):
        assert (ROOT / image).is_file(), image


def test_the_readme_tables_are_the_generated_ones():
    """Each table in the README is a copy of its docs/generated/ file (docs/generate_tables.py copies it)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("generate_tables", ROOT / "docs" / "generate_tables.py")
    assert spec is not None and spec.loader is not None
    tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tables)
    found = tables.readme_tables((ROOT / "README.md").read_text())
    assert "compare_front" in found  # the comparison table on the front page
    for name, table in found.items():
        assert table == tables.table_of(name), f"README's {name} table: run python docs/generate_tables.py"
