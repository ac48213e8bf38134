"""``python -m experiments campaign``: its options and the command."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..campaign import EXAMPLES, example_path, format_summary, load_campaign, run_campaign
from ..campaign.run import WORKER_WAIT_S
from ..errors import CampaignError, ConfigError, UsageError
from .args import check_output_folder, positive_int, positive_seconds


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``python -m experiments campaign``."""
    parser.add_argument("config", nargs="?", type=Path, metavar="CONFIG.toml",
                        help="campaign file (keys: see experiments/campaign/spec.py)")
    parser.add_argument("--example", choices=tuple(EXAMPLES),
                        help="run a built-in example campaign instead of CONFIG.toml")
    parser.add_argument("--samples", type=positive_int, metavar="N", help="number of samples (default: the file's)")
    parser.add_argument("--workers", type=positive_int, metavar="K",
                        help="worker processes of the local Dask cluster (default: one per core)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on an existing Dask cluster (e.g. tcp://10.0.0.5:8786) instead of a local one")
    parser.add_argument("--timeout", type=positive_seconds, default=10.0, metavar="SECONDS",
                        help="how long to wait for the scheduler and its first worker (default: 10)")
    parser.add_argument("--worker-wait", type=positive_seconds, default=WORKER_WAIT_S, metavar="SECONDS",
                        help="how long to wait for a worker to join when the cluster has none left (every worker "
                             f"killed) before stopping with an error, the finished rows kept (default: "
                             f"{WORKER_WAIT_S:g})")
    parser.add_argument("--out", type=Path, metavar="DIR", help="output folder (default: results/campaign_<name>)")
    parser.add_argument("--resume", action="store_true",
                        help="keep the rows already in --out and run only the missing (sample, controller) pairs")
    parser.add_argument("--quiet", action="store_true", help="print nothing (no progress bar, no table)")


def run(args: argparse.Namespace) -> int:
    """``python -m experiments campaign``: returns the exit code (2 for bad input, 130 when interrupted)."""
    if (args.config is None) == (args.example is None):
        raise UsageError("give a campaign file CONFIG.toml or --example NAME (one of them)")
    try:
        spec = load_campaign(args.config if args.example is None else example_path(args.example))
        if args.samples is not None:
            spec = spec.with_samples(args.samples)
    except ConfigError as err:
        raise UsageError(str(err)) from None
    out = args.out if args.out is not None else Path("results") / f"campaign_{spec.name}"
    check_output_folder(out)
    say = (lambda *a: None) if args.quiet else print
    where = f"the Dask scheduler at {args.scheduler}" if args.scheduler else \
        f"a local Dask cluster ({f'{args.workers} worker(s)' if args.workers else 'one worker per core'})"
    say(f"campaign {spec.name}: {spec.samples} samples x {len(spec.controllers)} controllers "
        f"({', '.join(spec.controller_names)}) on scenario {spec.base_scenario!r}, plant {spec.plant.label}, "
        f"on {where}; results in {out}")
    try:
        result = run_campaign(spec, out, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                              progress=not args.quiet, timeout=args.timeout, worker_wait=args.worker_wait)
    except (CampaignError, ConfigError) as err:
        raise UsageError(str(err)) from None
    except KeyboardInterrupt:
        print(f"\ninterrupted: the finished rows are in {out}; run again with --resume to complete them",
              file=sys.stderr)
        return 130
    say("")
    say(format_summary(result.summary))
    failed = [r for r in result.rows if r["status"] != "ok"]
    if failed:
        say(f"\n{len(failed)} run(s) did not finish, e.g. sample {failed[0]['sample']} / {failed[0]['controller']}: "
            f"{failed[0]['status']}: {failed[0]['error']}")
    say(f"\n{result.ran} run(s) in {result.elapsed_s:.1f} s ({len(result.rows)} rows in the table); "
        f"wrote {len(result.files)} files to {out}")
    return 0
