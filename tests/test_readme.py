"""The README's examples run as printed (blocks after ``<!-- loop-example -->`` and ``<!-- run -->``).

Also the loop example as it was printed before the generic controller layer:
public names keep working.
"""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
MARKER = "<!-- loop-example -->"
RUN = "<!-- run -->"

#: The README loop example before the controller layer became generic (offsets the mass-centre state).
OLD_LOOP_EXAMPLE = '''
import numpy as np
from models import Plant, diff_drive, figure_eight
from mpc import MPCConfig, NonlinearMPC

model, reference = diff_drive(), figure_eight()      # Example 2.11 robot, mass-centre coordinates
config = MPCConfig(horizon=20, dt=0.033, torque_limit=2e-3)
controller = NonlinearMPC(model, reference, config, solver="ipopt")
plant = Plant(model, config.dt)                      # CVODES; the torque is held over each sample
x = np.asarray(model.state_from_axle(reference.sample([0.0])[0, :5])).ravel()
x[:3] += [0.05, -0.05, 0.2]                          # start off the reference
for k in range(150):                                 # 5 s
    result = controller.step(x, k * config.dt)       # time goes in with each call
    if not result.status.ok:
        raise RuntimeError(f"t = {result.t:.3f} s: {result.message}")
    x = plant.step(x, result.u)
error = np.asarray(model.axle_from_state(x)).ravel()[:2] - reference.sample([150 * config.dt])[0, :2]
print(f"axle-midpoint error after 5 s: {np.hypot(*error):.2e} m")
'''


def blocks_after(text: str, marker: str) -> list[str]:
    """The first ```python block after each line holding ``marker``."""
    out = []
    for tail in text.split(marker)[1:]:
        match = re.search(r"^```python[ \t]*\n(.*?)^```", tail, flags=re.S | re.M)
        if match is None:
            raise LookupError(f"no ```python block after {marker!r} in README.md")
        out.append(match.group(1))
    return out


def loop_example(text: str) -> str:
    """The first ```python block after the loop-example marker line."""
    found = blocks_after(text, MARKER)
    if not found:
        raise LookupError(f"README.md has no line {MARKER!r}")
    return found[0]


def run(code: str, where: str) -> dict:
    namespace: dict = {"__name__": "readme_example"}
    exec(compile(code, where, "exec"), namespace)
    return namespace


def test_extraction_finds_the_block_after_the_marker():
    text = f"```python\nfirst = 1\n```\n{MARKER}\nSome words.\n\n```python\nx = 2\ny = x + 1\n```\n"
    assert loop_example(text) == "x = 2\ny = x + 1\n"
    with pytest.raises(LookupError):
        loop_example("```python\nx = 1\n```\n")


def test_readme_loop_example_runs(capsys):
    run(loop_example(README.read_text()), f"{README}:{MARKER}")
    out = capsys.readouterr().out
    assert "axle-midpoint error after 5 s" in out
    assert float(out.split(":")[1].split("m")[0]) < 1e-5


def test_the_loop_example_of_before_still_runs(capsys):
    run(OLD_LOOP_EXAMPLE, "old loop example")
    assert float(capsys.readouterr().out.split(":")[1].split("m")[0]) < 1e-5


def test_readme_run_blocks_run(tmp_path, monkeypatch, capsys):
    blocks = blocks_after(README.read_text(), RUN)
    assert blocks, "the README marks its runnable examples"
    monkeypatch.chdir(tmp_path)
    (tmp_path / "results").mkdir()
    for i, code in enumerate(blocks):
        run(code, f"{README}:{RUN}#{i}")
    assert capsys.readouterr().out.strip()
    assert (tmp_path / "results" / "my_paths.png").exists()


def test_readme_scenario_file_loads_and_runs(tmp_path):
    from experiments.scenario_files import load_scenarios
    from experiments.scenarios import run_scenario

    text = README.read_text()
    block = text.split("```toml\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "my_scenarios.toml"
    path.write_text(block)
    scenario = load_scenarios(path)["heavy_circle"]
    assert scenario.sensor == "pose+encoders" and scenario.estimator == "mhe"
    assert scenario.make_estimator().horizon == 15
    record = run_scenario(scenario, "lmpc", duration=1.0)
    assert record.estimator == "mhe" and record.measurement.shape == (30, 5) and record.failures == 0
