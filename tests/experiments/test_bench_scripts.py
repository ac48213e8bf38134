"""The benchmark scripts of experiments/bench run end to end at their smallest sizes (a horizon of 5, one
scenario, a few steps): each prints its table with the columns it names and positive, finite, ordered
timings (median <= p95 <= max), and its ratios agree with the timings it prints beside them.

(``python -m experiments bench``, experiments/bench/controllers.py, is tests/experiments/test_bench.py's.)
Timing is not judged here: only that the numbers are there and consistent.
"""

from __future__ import annotations

import json
import math
import re

import pytest

from experiments.bench import campaign, drive_cost, estimation, export, path_following


def _text_table(out: str, first_title: str) -> tuple[list[str], list[list[str]]]:
    """The titles and rows of the text table (tabulate's "simple": columns two spaces apart, a rule of
    dashes under the titles) whose title line starts with ``first_title``."""
    lines = out.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith(first_title))
    assert set(lines[at + 1]) <= {"-", " "}, lines[at + 1]
    titles = re.split(r"\s{2,}", lines[at].strip())
    rows = []
    for line in lines[at + 2:]:
        if not line.strip():
            break
        rows.append(re.split(r"\s{2,}", line.strip()))
        assert len(rows[-1]) == len(titles), line
    return titles, rows


def _ratio_agrees(ratio: float, a: float, b: float, half: float) -> bool:
    """Whether ``ratio`` printed to 2 decimals is a / b for a and b printed to within ``half`` (half their last
    digit): the interval of a / b, widened by the ratio's own rounding, holds it."""
    return (a - half) / (b + half) - 0.005 <= ratio <= (a + half) / (b - half) + 0.005


def _ordered_times(median: float, p95: float, largest: float) -> bool:
    return all(math.isfinite(v) for v in (median, p95, largest)) and 0 < median <= p95 <= largest


def test_the_export_bench_of_the_lmpc_prints_its_table(tmp_path, capsys):
    """``python -m experiments.bench.export --controller lmpc``: the LMPC exported (N = 5), built, its example
    run 30 steps, the binding's loop equal to the Python LMPC's."""
    assert export.main(["--controller", "lmpc", "--scenarios", "offset", "--out", str(tmp_path), "--evict", "1",
                        "--horizon", "5", "--steps", "30"]) == 0
    titles, rows = _text_table(capsys.readouterr().out, "scenario")
    assert titles == ["scenario", "C median us", "C p95 us", "C max us", "C evicted (1 MB) median us",
                      "binding median us",
                      "Python LMPC median us", "C / Python", "binding / Python", "max |du| N m",
                      "failures (Python / C)"]
    assert len(rows) == 1 and rows[0][0] == "offset"
    c_median, c_p95, c_max, evicted, binding, python, c_ratio, binding_ratio, du = (
        float(v) for v in rows[0][1:10])
    assert _ordered_times(c_median, c_p95, c_max)
    assert all(math.isfinite(v) and v > 0 for v in (evicted, binding, python))
    assert _ratio_agrees(c_ratio, c_median, python, 0.05) and _ratio_agrees(binding_ratio, binding, python, 0.05)
    assert du <= 1e-9  # the compiled loop's torques are the Python LMPC's
    assert rows[0][10] == "0 / 0"
    manifest = json.loads((tmp_path / "offset_lmpc" / "export.json").read_text())
    assert manifest["controller_name"] == "lmpc-c" and manifest["horizon"] == 5


def test_the_export_bench_refuses_bad_sizes(tmp_path):
    with pytest.raises(SystemExit):
        export.main(["--controller", "lmpc", "--scenarios", "offset", "--out", str(tmp_path), "--steps", "0"])
    with pytest.raises(ValueError, match="horizon=0"):
        export.bench_export(["offset"], tmp_path, controller="lmpc", horizon=0)
    assert not list(tmp_path.iterdir())  # (refused before anything was exported)


def test_the_campaign_bench_prints_the_throughput_of_one_lmpc_run(tmp_path, capsys):
    out_file = tmp_path / "bench.json"
    assert campaign.main(["--parts", "throughput", "--samples", "1", "--controller", "lmpc",
                          "--out", str(out_file)]) == 0
    out = capsys.readouterr().out
    for label in ("controller step [ms]:", "closed-loop time per step [ms]:"):
        line = next(row for row in out.splitlines() if row.strip().startswith(label))
        numbers = re.search(r"median (\S+)  p95 (\S+)  max (\S+)", line)
        assert numbers and _ordered_times(*(float(v) for v in numbers.groups())), line
    rate = float(re.search(r"(\d+) closed-loop steps/s per worker", out).group(1))
    data = json.loads(out_file.read_text())["throughput"]
    assert data["runs"] == 1 and data["controller"] == "lmpc"
    assert len(data["controller_step_ms"]) == data["steps"] > 0
    # one run: its closed-loop time per step is the inverse of the steps per second
    assert data["closed_loop_step_ms"][0] == pytest.approx(1e3 / data["steps_per_s"], rel=1e-12)
    assert rate == pytest.approx(data["steps_per_s"], abs=0.51)
    assert max(data["controller_step_ms"]) <= 1e3 * data["steps"] / data["steps_per_s"]  # (inside the loop's)


@pytest.mark.slow
def test_the_drive_cost_bench_prints_its_five_variants(capsys):
    assert drive_cost.main(["--horizon", "5", "--duration", "2.5", "--rounds", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("variant"))
    for title in ("median ms", "p95 ms", "max ms", "x plain", "fail", "rate viol", "rms>2s mm"):
        assert title in lines[at]
    rows = {cells[0]: cells[1:] for cells in (line.split() for line in lines[at + 1:at + 6])}
    assert list(rows) == [name for name, *_ in drive_cost.VARIANTS]
    plain = float(rows["plain"][0])
    for name, (median, p95, largest, vs_plain, failures, violations, rms) in rows.items():
        assert _ordered_times(float(median), float(p95), float(largest)), name
        assert _ratio_agrees(float(vs_plain), float(median), plain, 0.0005), name
        assert int(failures) >= 0 and (violations == "-" or int(violations) >= 0)
        assert math.isfinite(float(rms)) and float(rms) > 0
    assert rows["plain"][3] == "1.00"


def test_the_estimation_bench_prints_the_ekf_and_the_mhe(capsys):
    assert estimation.main(["--duration", "1.5", "--horizon", "5"]) == 0
    titles, rows = _text_table(capsys.readouterr().out, "estimator")
    assert titles == ["estimator", "median ms", "p95 ms", "max ms", "pos mm", "head mrad", "d mNm", "QP", "fallb."]
    assert [row[0] for row in rows] == ["ekf", "mhe (M = 5)"]
    for row in rows:
        assert _ordered_times(*(float(v) for v in row[1:4])), row
        assert all(math.isfinite(float(v)) and float(v) >= 0 for v in row[4:7]), row


def test_the_path_following_bench_prints_both_controllers_and_their_ratio(capsys):
    assert path_following.main(["--duration", "2.5", "--horizon", "5"]) == 0
    out = capsys.readouterr().out
    medians = {}
    for name in ("mpcc", "nmpc"):
        found = re.search(rf"^{name} \(rti\): step median (\S+) ms, p95 (\S+) ms, max (\S+) ms$", out, re.M)
        assert found and _ordered_times(*(float(v) for v in found.groups())), out
        medians[name] = float(found.group(1))
    ratio = float(re.search(r"median ratio mpcc / nmpc: (\S+)", out).group(1))
    assert _ratio_agrees(ratio, medians["mpcc"], medians["nmpc"], 0.0005)
    contour = float(re.search(r"largest contouring error after 2 s (\S+) mm", out).group(1))
    assert math.isfinite(contour) and contour >= 0
    assert "lap nan s" in out  # (2.5 s is shorter than the lap)
