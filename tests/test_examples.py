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
