"""The benchmark runs end to end on a short horizon and reports consistent numbers."""

import json

from experiments.bench.controllers import add_arguments, format_rows, run, run_benchmark


def test_benchmark_rows_and_json(tmp_path, capsys):
    rows = run_benchmark(["ipopt", "rti"], [5], duration=1.0)
    assert [r["variant"] for r in rows] == ["ipopt", "rti"]
    for r in rows:
        assert r["steps"] == 30 and r["failures"] == 0
        assert 0 < r["median_ms"] <= r["p95_ms"] <= r["max_ms"]
    assert rows[0]["cost_vs_ipopt"] == 1.0
    assert abs(rows[1]["cost_vs_ipopt"] - 1.0) < 0.05  # RTI close to the full solve
    assert "median ms" in format_rows(rows)

    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert run(parser.parse_args(["--variants", "rti", "--horizons", "5", "--duration", "0.5",
                                  "--out", str(tmp_path)])) == 0
    data = json.loads((tmp_path / "bench.json").read_text())
    assert data[0]["variant"] == "rti" and data[0]["horizon"] == 5
    assert "rti" in capsys.readouterr().out


def test_benchmark_rejects_unknown_variant():
    import argparse

    import pytest

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args(["--variants", "snopt"])
