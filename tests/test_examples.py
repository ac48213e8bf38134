"""Every script in examples/ runs and does what it says."""

import runpy
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def load(name: str) -> dict:
    return runpy.run_path(str(EXAMPLES / name), run_name="example")


def test_every_example_is_covered_here():
    assert {p.name for p in EXAMPLES.glob("*.py")} == {"own_loop.py", "own_model_incline.py"}


def test_own_loop_returns_to_the_reference(capsys):
    error = load("own_loop.py")["main"](seconds=5.0)
    assert error < 1e-6  # from 7 cm off to below a micrometre in 5 s
    assert "axle-midpoint error after 5 s" in capsys.readouterr().out


def test_own_model_on_an_incline_is_tracked_and_open_loop_is_not():
    example = load("own_model_incline.py")
    robot = example["incline_robot"]()
    assert robot.nx == 5 and not robot.rotation_invariant
    errors = example["main"](seconds=6.0)
    assert errors["nmpc"] < 1e-4
    assert errors["open_loop"] > 1000 * errors["nmpc"]


@pytest.mark.parametrize("name", ["own_loop.py", "own_model_incline.py"])
def test_examples_run_as_scripts_from_the_command_line(name):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(EXAMPLES / name)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip()


def test_own_path_tracks_the_timed_path_and_follows_it_near_the_least_time(tmp_path, capsys):
    """examples/more/own_path.py: the figure it writes, and the numbers it prints."""
    example = load("more/own_path.py")
    figure = tmp_path / "speed.png"
    result = example["main"](figure=str(figure), waypoints=example["WAYPOINTS"][:3])  # (shorter: cheaper)
    assert figure.stat().st_size > 20_000
    assert result["contour_max_m"] < 1e-3  # tracking the timed path, after 2 s
    assert 0.9 < result["lap_over_optimal"] <= 1.1  # the MPCC at its full limit against the least time
    assert "least time" in capsys.readouterr().out


def test_the_paths_guide_block_runs_as_printed(capsys):
    """The first python block of "Your own path" in docs/guide/paths.md, as printed."""
    import re

    text = (EXAMPLES.parent / "docs" / "guide" / "paths.md").read_text()
    section = text.split("## Your own path", 1)[1]
    code = re.search(r"^```python\n(.*?)^```", section, flags=re.S | re.M).group(1)
    namespace: dict = {"__name__": "guide_example"}
    exec(compile(code, "paths.md", "exec"), namespace)
    assert namespace["contour"].max() < 1e-3
    assert "largest distance to the path after 2 s" in capsys.readouterr().out
