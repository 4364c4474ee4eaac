"""``snnctl-export``: a trained BDM-SNN as a NIR graph (:mod:`snnctl.experiments.export`)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from snnctl.experiments.export import EXACT, INTEGRATIONS, NETWORK_STEP_S, export_run


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``snnctl-export RUN --out controller.nir``."""
    parser = argparse.ArgumentParser(
        prog="snnctl-export",
        description="Write the trained BDM-SNN of a run (both axes' networks, learned weights "
                    "and all) as a NIR graph for other simulators and neuromorphic hardware. "
                    "The graph's metadata says what NIR cannot express and how to treat it.")
    parser.add_argument("run", help="run folder of a controller=bdm_snn run (or its "
                                    "checkpoint.pt)")
    parser.add_argument("--out", required=True, help="the NIR file to write (HDF5)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing --out")
    parser.add_argument("--plate", type=int, default=0,
                        help="which plate's networks of a batched run (default 0)")
    parser.add_argument("--integration", choices=INTEGRATIONS, default=EXACT,
                        help="the integration the time constants are for: exact (default) "
                             "or euler (forward-Euler readers such as snnTorch, Norse)")
    parser.add_argument("--dt-s", type=float, default=NETWORK_STEP_S,
                        help=f"seconds per network step (default {NETWORK_STEP_S:g})")
    args = parser.parse_args(argv)
    try:
        out = export_run(args.run, args.out, force=args.force, plate=args.plate,
                         integration=args.integration, dt_s=args.dt_s)
    except ValueError as exc:
        print(f"snnctl-export: error: {exc}", file=sys.stderr)
        return 2
    print(f"snnctl-export: wrote {out} (NIR graph of {args.run}, integration="
          f"{args.integration}, dt_s={args.dt_s:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
