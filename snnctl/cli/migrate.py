"""``snnctl-migrate-checkpoint``: convert a format-1 checkpoint (:mod:`snnctl.runs.migrate`)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from snnctl.runs.checkpoint import CHECKPOINT_VERSION, checkpoint_path
from snnctl.runs.migrate import WARNING, migrate_checkpoint


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``snnctl-migrate-checkpoint OLD NEW``."""
    parser = argparse.ArgumentParser(
        prog="snnctl-migrate-checkpoint",
        description="Convert a format-1 snnctl checkpoint (a pickle) into format "
                    f"{CHECKPOINT_VERSION} (plain data). WARNING: reading a format-1 "
                    "checkpoint unpickles it, which runs any code the file names; use this "
                    "only on checkpoints from a source you trust.")
    parser.add_argument("old", help="format-1 checkpoint.pt, or its run folder")
    parser.add_argument("new", help="where to write the converted checkpoint (a new file)")
    args = parser.parse_args(argv)
    print(WARNING, file=sys.stderr)
    try:
        out = migrate_checkpoint(args.old, args.new)
    except ValueError as exc:
        print(f"snnctl-migrate-checkpoint: error: {exc}", file=sys.stderr)
        return 2
    print(f"snnctl-migrate-checkpoint: wrote {out} (format {CHECKPOINT_VERSION}, plain data) "
          f"from {checkpoint_path(args.old)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
