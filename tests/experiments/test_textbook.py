"""The textbook's experiment (Example 2.11) reproduced, and the CLI that runs it."""

import csv

import numpy as np
import pytest

from experiments.cli.commands import main
from experiments.textbook import CSV_HEADER, run_openloop


def test_book_mode_reproduces_listing_2_3():
    run = run_openloop("book")
    assert run.t.size == 910
    # the seed's numbers, printed to 4 significant digits
    assert run.final_error == pytest.approx(3.625e-3, abs=0.5e-6)
    assert run.max_error == pytest.approx(12.044e-3, abs=0.5e-6)
    assert np.abs(run.torque).max() == pytest.approx(1.260e-3, abs=0.5e-6)
    assert np.abs(run.state[:, 2]).max() <= np.pi  # wrapToPi as printed


def test_exact_mode_tracks_to_integration_error():
    run = run_openloop("exact")
    assert run.max_error < 1e-8
    assert run.zoh_max_error < 1e-4


def test_cli_writes_csv_and_figures(tmp_path, capsys):
    assert main(["openloop", "--mode", "book", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "final position error 3.62" in out and "max position error   12.04" in out
    with (tmp_path / "openloop_book.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == CSV_HEADER
    assert len(rows) == 911
    last = np.array(rows[-1], dtype=float)
    assert np.hypot(last[6] - last[1], last[7] - last[2]) == pytest.approx(3.6246e-3, rel=1e-4)
    for name in ("openloop_book_path.png", "openloop_book_torques.png"):
        assert (tmp_path / name).stat().st_size > 10_000


def test_cli_rejects_unknown_mode(capsys):
    with pytest.raises(SystemExit):
        main(["openloop", "--mode", "fancy"])
    assert "invalid choice: 'fancy'" in capsys.readouterr().err
