"""The command line's argument types (argparse ``type=`` callables) and its check of an output folder."""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

from ..errors import UsageError


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer; got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer; got {text!r}")
    return value


def positive_seconds(text: str) -> float:
    """argparse type: a positive finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds; got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds; got {text!r}")
    return value


def name_list(text: str) -> list[str]:
    """argparse type: comma-separated names, without repeats, at least one."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected one or more comma-separated names")
    return list(dict.fromkeys(names))


def check_output_folder(out: Path) -> None:
    """Create ``out`` (with its parents) and write and remove a probe file in it, or raise a UsageError."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-probe-") as probe:
            probe.write(b"probe")
            probe.flush()
    except OSError as err:
        raise UsageError(f"--out {str(out)!r}: cannot create or write the output folder: "
                         f"{err.strerror or err}") from None
