"""`hil campaign FILE.toml --out DIR`: a test campaign on Dask.

The file crosses axes (controller, contour, set, period, gains, pipeline, plant variants), draws
random plants within the paper's bounds (38), and states pass/fail criteria over the indexes; its
schema is in hil/experiments/campaigns/schema.py and docs/campaign.md. Results: one JSON per
case under DIR/cases/ (written as each finishes), DIR/table.csv and, with the 'parquet' extra, table.parquet (one row per
case), DIR/summary.md (criteria, worst cases, the command that reruns a case alone), and
DIR/distributions.png (sensitivity.png with draws).

Dask is imported only when a campaign runs, so `hil --help` stays quick.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from hil.extras import has


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="the campaign file (TOML), e.g. campaigns/robustness.toml")
    p.add_argument("--scheduler", default="local",
                   help="'local' (default: a cluster of worker processes on 127.0.0.1) or tcp://HOST:PORT of a "
                        "running `dask scheduler`")
    p.add_argument("--workers", type=int, default=None,
                   help="local: worker processes (default: one per core); with --scheduler: wait for this many")
    p.add_argument("--resume", action="store_true",
                   help="keep the cases already stored in --out and run only the missing (or failed) ones")
    p.add_argument("--dry-run", action="store_true", help="validate the file and list its cases; run nothing")
    p.add_argument("--out", required=True, help="output directory")


def run(args) -> int:
    from hil.experiments.campaigns.schema import load_campaign, plan

    campaign = load_campaign(args.file)
    cases = plan(campaign)
    if args.dry_run:
        from hil.experiments.campaigns.report import rerun_command

        for case in cases:
            print(f"{case.id}\t{rerun_command(case)}")
        print(f"{len(cases)} cases, kind {campaign.kind}, {len(campaign.criteria)} criteria: {args.file} is valid",
              file=sys.stderr)
        return 0
    from rich.console import Console

    from hil.experiments.campaigns.engine import run_campaign

    console = Console(stderr=True)
    command = shlex.join(["hil", "campaign", *sys.argv[2:]]) if sys.argv[1:2] == ["campaign"] else None
    try:
        result = run_campaign(campaign, Path(args.out), scheduler=args.scheduler, workers=args.workers,
                              resume=args.resume, console=console, command=command)
    except KeyboardInterrupt:
        stored = len(list((Path(args.out) / "cases").glob("*.json")))
        console.print(f"interrupted: {stored} of {len(cases)} cases are stored in {Path(args.out) / 'cases'}; "
                      f"the same command with --resume runs the rest")
        raise
    t = result.timing
    for c in result.criteria:
        print(f"{c.verdict:8s} {c.name}: {c.passed}/{c.evaluated} pass")
    parquet = "" if has("parquet") else " (no table.parquet: the 'parquet' extra is not installed, pip install -e '.[parquet]')"
    print(f"{len(result.rows)} of {len(cases)} cases in {Path(args.out) / 'table.csv'}{parquet} "
          f"({len(result.failed)} failed; ran {t['ran']} in {t['wall_s']:.1f} s, {t['skipped']} were done) "
          f"-> {Path(args.out) / 'summary.md'}")
    return 0 if result.ok else 1
