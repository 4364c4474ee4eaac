#!/usr/bin/env python
"""Compare run folders (thin wrapper of ``snnctl-compare``; see snnctl.experiments.compare).

Usage: python scripts/compare.py RUN_OR_SWEEP_DIR... --out DIR [--group-by KEY ...]
"""

from snnctl.experiments.compare import main

if __name__ == "__main__":
    raise SystemExit(main())
