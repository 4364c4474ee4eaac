"""Write (or rewrite) the plots/ of run folders:  python scripts/plot.py RUN_DIR [RUN_DIR ...]"""

import sys

from snnctl.experiments.plots import plot_run

if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for run_dir in sys.argv[1:]:
        for path in plot_run(run_dir):
            print(path)
