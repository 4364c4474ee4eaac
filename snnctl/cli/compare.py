"""``snnctl-compare``: the comparison report of run folders and learning-curve jobs
(:mod:`snnctl.experiments.compare`)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from snnctl.experiments.compare import CONFIDENCE, MAX_LISTED, compare
from snnctl.experiments.records import STATUS_OK


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``snnctl-compare``."""
    ap = argparse.ArgumentParser(
        prog="snnctl-compare",
        description="Compare run folders: mean ± CI table, verdicts and figures per group.")
    ap.add_argument("paths", nargs="+", type=Path, metavar="RUN_OR_SWEEP_DIR",
                    help="run folders (with metrics.json) or folders searched recursively")
    ap.add_argument("--out", required=True, type=Path, metavar="DIR",
                    help="output folder (summary.md, summary.csv, runs.csv, figures)")
    ap.add_argument("--group-by", nargs="+", action="extend", default=[], metavar="KEY",
                    help="extra grouping keys: a metrics.json key or a Hydra override key "
                         "(always grouped by controller first)")
    ap.add_argument("--confidence", type=float, default=CONFIDENCE,
                    help=f"confidence level of the intervals (default {CONFIDENCE})")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``snnctl-compare``; returns 0 if at least one run was averaged, else 1."""
    args = build_parser().parse_args(argv)
    command = "snnctl-compare " + " ".join(sys.argv[1:] if argv is None else list(argv))
    try:
        groups, records = compare(args.paths, args.out, args.group_by, args.confidence,
                                  command)
    except ValueError as exc:
        print(f"snnctl-compare: error: {exc}", file=sys.stderr)
        return 1
    n_ok = sum(r.status == STATUS_OK for r in records)
    print(f"{len(records)} run(s) found, {n_ok} averaged in {len(groups)} group(s); "
          f"report: {Path(args.out) / 'summary.md'}")
    bad = [r for r in records if r.status != STATUS_OK]
    for r in bad[:MAX_LISTED]:
        print(f"  not averaged: {r.path}: {r.status}: {r.reason}")
    if len(bad) > MAX_LISTED:
        print(f"  ... and {len(bad) - MAX_LISTED} more (summary.md lists them)")
    return 0 if n_ok else 1


if __name__ == "__main__":
    sys.exit(main())
