"""CartPole-v1: the BDM-SNN learning online against SB3 PPO, over seeds: prints it.

Each (method, seed) is one ``snnctl +experiment=cartpole controller=METHOD seed=S`` run (the
command the README gives), in a run folder under ``--out``; ``--jobs`` run at once. Per method
it prints the fraction of seeds solved within the run's 500 episodes (the mean return of 100
consecutive episodes >= 475), the median ``solved_at_episode`` and the median env steps it took
(over the seeds that solved), and the wall time per run. Run again with the same ``--out``, it
reuses the completed runs and resumes the interrupted ones.

    python benchmarks/cartpole.py --seeds 100-119 --jobs 2
    python benchmarks/cartpole.py --seeds 100-103 --methods bdm_snn
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from snnctl.common.io import atomic_write_json
from snnctl.plants.cartpole import METRIC_KEYS as CARTPOLE_METRIC_KEYS
from snnctl.runfiles import METRICS_FILE, read_metrics_json


def seed_range(text: str) -> list[int]:
    """``"100-119"`` or ``"1,5,9"`` as a list of seeds."""
    if "-" in text:
        lo, hi = (int(x) for x in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(x) for x in text.split(",")]


def _previous(run_dir: Path) -> dict | None:
    """The metrics of an earlier run in ``run_dir`` (None when there is none, or unreadable)."""
    try:
        return read_metrics_json(run_dir / METRICS_FILE, CARTPOLE_METRIC_KEYS)
    except (OSError, ValueError):
        return None


def one_run(method: str, seed: int, out: Path) -> tuple[str, int, dict | None, float]:
    """Run one (method, seed); returns its metrics (None if the run failed) and wall time.
    A run already completed in ``out`` is reused (runs are deterministic); one that was
    interrupted is resumed from its checkpoint (``snnctl resume=``), so an interrupted table
    loses nothing."""
    run_dir = out / f"{method}_s{seed}"
    previous = _previous(run_dir)
    if previous is not None and previous.get("completed"):
        return method, seed, previous, _wall(previous, float("nan"))
    if previous is not None and (run_dir / "checkpoint.pt").is_file():
        args = [f"resume={run_dir}"]
    else:
        args = ["+experiment=cartpole",
                f"controller={'ppo' if method == 'ppo' else 'bdm_snn_cartpole'}",
                f"seed={seed}", f"hydra.run.dir={run_dir}", "progress=none", "plots=false"]
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "snnctl.cli", *args], capture_output=True,
                          text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        print(f"{method} seed {seed}: failed: {proc.stderr[-500:]}", file=sys.stderr)
        return method, seed, None, wall
    metrics = read_metrics_json(run_dir / METRICS_FILE, CARTPOLE_METRIC_KEYS)
    return method, seed, metrics, _wall(metrics, wall)


def _wall(metrics: dict, measured_s: float) -> float:
    """The run's own wall time (``wall_s``: every segment of a resumed run), else
    ``measured_s`` (NaN for a reused run that predates the record)."""
    wall = metrics.get("wall_s")
    return float(wall) if isinstance(wall, (int, float)) else measured_s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="100-119", help='e.g. "100-119" or "1,2,3"')
    ap.add_argument("--methods", default="bdm_snn,ppo")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="runs/cartpole_table")
    args = ap.parse_args(argv)
    seeds, methods = seed_range(args.seeds), args.methods.split(",")
    out = Path(args.out)
    jobs = [(m, s) for m in methods for s in seeds]
    results: dict[str, list] = {m: [] for m in methods}
    with cf.ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for method, seed, metrics, wall in pool.map(lambda j: one_run(*j, out), jobs):
            results[method].append((seed, metrics, wall))
            solved = None if metrics is None else metrics["solved_at_episode"]
            print(f"{method:<8} seed {seed:>4}: solved at episode {solved} "
                  f"({wall:.0f} s)" if np.isfinite(wall) else
                  f"{method:<8} seed {seed:>4}: solved at episode {solved} (reused)",
                  flush=True)
    print(f"\n{'method':<8} {'seeds':>5} {'solved':>6} {'median episode':>14} "
          f"{'median env steps':>16} {'wall s/run':>10}")
    table = {}
    for m in methods:
        runs = [(s, r, w) for s, r, w in results[m] if r is not None]
        solved = [r for _, r, _ in runs if r["solved_at_episode"] is not None]
        ep = [r["solved_at_episode"] for r in solved]
        steps = [r["env_steps_to_solve"] for r in solved]
        walls = np.array([w for _, _, w in results[m] if np.isfinite(w)])
        row = {"seeds": len(results[m]), "completed": len(runs),
               "solved_frac": len(solved) / max(len(results[m]), 1),
               "median_solved_at_episode": float(np.median(ep)) if ep else None,
               "median_env_steps_to_solve": float(np.median(steps)) if steps else None,
               "wall_s_per_run": float(np.nanmean(walls)) if walls.size else None,
               "solved_at_episode": {s: r["solved_at_episode"] for s, r, _ in runs}}
        table[m] = row
        med_ep = "-" if not ep else f"{row['median_solved_at_episode']:.0f}"
        med_st = "-" if not steps else f"{row['median_env_steps_to_solve']:.0f}"
        wall = "-" if row["wall_s_per_run"] is None else f"{row['wall_s_per_run']:.0f}"
        print(f"{m:<8} {row['seeds']:>5} {row['solved_frac']:>6.2f} {med_ep:>14} "
              f"{med_st:>16} {wall:>10}")
    atomic_write_json(out / "cartpole_table.json", table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
