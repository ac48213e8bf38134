"""The README's loop example (the python block after ``<!-- loop-example -->``) runs as printed."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
MARKER = "<!-- loop-example -->"


def loop_example(text: str) -> str:
    """The first ```python block after the marker line."""
    head, marker, tail = text.partition(MARKER)
    if not marker:
        raise LookupError(f"README.md has no line {MARKER!r}")
    match = re.search(r"^```python[ \t]*\n(.*?)^```", tail, flags=re.S | re.M)
    if match is None:
        raise LookupError(f"no ```python block after {MARKER!r} in README.md")
    return match.group(1)


def test_extraction_finds_the_block_after_the_marker():
    text = f"```python\nfirst = 1\n```\n{MARKER}\nSome words.\n\n```python\nx = 2\ny = x + 1\n```\n"
    assert loop_example(text) == "x = 2\ny = x + 1\n"
    with pytest.raises(LookupError):
        loop_example("```python\nx = 1\n```\n")


def test_readme_loop_example_runs(capsys):
    code = loop_example(README.read_text())
    namespace: dict = {"__name__": "readme_example"}
    exec(compile(code, f"{README}:{MARKER}", "exec"), namespace)
    assert capsys.readouterr().out.strip(), "the example should print its result"
