"""``snnctl-migrate-checkpoint``: convert a format-1 checkpoint (:mod:`snnctl.runs.migrate`).

Exit status 0: converted (the new file reads back as plain data); 2: refused or failed, with
one line on stderr naming the file and what is wrong, and no new file. Nothing in the old
file is run; the converted checkpoint holds its values, so the command warns to resume it
only from a trusted source.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from snnctl.common.io import one_line
from snnctl.runs.checkpoint import CHECKPOINT_VERSION, checkpoint_path
from snnctl.runs.migrate import WARNING, migrate_checkpoint

PROG = "snnctl-migrate-checkpoint"
"""The command's name (its messages start with it)."""
EXIT_REFUSED = 2
"""Exit status of a refused or failed conversion."""
INTERNAL_ERROR = "internal error"
"""Words of the message of a failure the tool did not foresee (a bug: please report it)."""


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``snnctl-migrate-checkpoint OLD NEW``."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Convert a format-1 snnctl checkpoint (a pickle) into format "
                    f"{CHECKPOINT_VERSION} (plain data). The pickle is read without building "
                    "any object it names; a file that is not a genuine format-1 checkpoint "
                    "is refused (exit 2). The result holds the old file's values (paths, "
                    "ports, weights): resume it only if you trust where the file came from.")
    parser.add_argument("old", help="format-1 checkpoint.pt, or its run folder")
    parser.add_argument("new", help="where to write the converted checkpoint (a new file)")
    args = parser.parse_args(argv)
    try:
        out = migrate_checkpoint(args.old, args.new)
    except ValueError as exc:
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_REFUSED
    except Exception as exc:  # noqa: BLE001 - never a traceback for a file a user hands in
        print(f"{PROG}: error: checkpoint {checkpoint_path(args.old)}: refused: "
              f"{INTERNAL_ERROR} ({type(exc).__name__}: {one_line(exc)[:200]}) while "
              f"converting it; nothing was written", file=sys.stderr)
        return EXIT_REFUSED
    print(WARNING, file=sys.stderr)
    print(f"{PROG}: wrote {out} (format {CHECKPOINT_VERSION}, plain data) "
          f"from {checkpoint_path(args.old)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
