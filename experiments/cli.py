"""Command line: ``python -m experiments <command>`` (alias ``wmr-mpc``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence


def _openloop(args: argparse.Namespace) -> int:
    from .openloop import run_openloop, write_openloop

    run = run_openloop(args.mode)
    files = write_openloop(run, Path(args.out))
    if not args.quiet:
        print(f"open loop ({args.mode}): {run.t.size} samples, t = 0..{run.t[-1]:.3f} s")
        print(f"  final position error {1e3 * run.final_error:.6g} mm")
        print(f"  max position error   {1e3 * run.max_error:.6g} mm")
        print(f"  max |torque|         {abs(run.torque).max():.6g} N m")
        if run.zoh_max_error is not None:
            print(f"  max position error with torques held over Ts (midpoint rule): "
                  f"{1e3 * run.zoh_max_error:.6g} mm")
        for f in files:
            print(f"  wrote {f}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the CLI."""
    from .openloop import OPENLOOP_MODES

    parser = argparse.ArgumentParser(prog="python -m experiments", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("openloop", help="the textbook's open-loop experiment (Example 2.11)")
    p.add_argument("--mode", choices=OPENLOOP_MODES, default="book")
    p.add_argument("--out", default="results", help="output folder (default: results/)")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=_openloop)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
