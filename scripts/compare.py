#!/usr/bin/env python
"""Compare run folders (thin wrapper of ``snnctl-compare``; see snnctl.evaluation.compare).

Usage: python scripts/compare.py RUN_OR_SWEEP_DIR... --out DIR [--group-by KEY ...]
"""

from snnctl.evaluation.compare import main

if __name__ == "__main__":
    raise SystemExit(main())
