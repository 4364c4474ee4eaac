"""Speed of the BDM-SNN controller: prints latency and throughput (never asserts on time).

* latency: one decision for one plate (both axes, R-STDP update included: ``predict`` +
  ``observe``), p50 / p99 / max in microseconds;
* throughput: axis-decisions per second (learning included) at 1, 64, 1024, 4096 plates;
* peak memory: the process's peak resident set size after each batch size.

Observations and rewards come from a pre-recorded run of the simulated plate, so only the
controller is timed.

    python benchmarks/bench_snn.py
    python benchmarks/bench_snn.py --batches 1,64 --latency-n 500
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from typing import List

import numpy as np
import torch

from snnctl.controllers.snn import BDMSNNController
from snnctl.envs import BallOnPlateVectorEnv
from snnctl.snn import BDMSNNConfig

RECORD_STEPS = 200
"""Steps of the recorded run the timed loops cycle through."""


def record(batch: int, steps: int, seed: int = 0):
    """(obs, reward, info t_s) of a run of ``batch`` plates under a learning controller."""
    env = BallOnPlateVectorEnv(num_envs=batch, init_pos_min_m=0.05)
    ctl = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=seed)
    ctl.reset(batch)
    obs, info = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        a = ctl.predict(obs)
        nxt, _, term, _, info = env.step(a)
        out.append((obs, info["axis_reward"], {"t_s": info["t_s"]}, term))
        ctl.observe(info["axis_reward"], info, term)
        obs = nxt
    return env, out


def timed_loop(ctl, data, n: int) -> np.ndarray:
    """Wall time (s) of each of ``n`` predict+observe calls."""
    times = np.empty(n)
    for i in range(n):
        obs, r, info, term = data[i % len(data)]
        t0 = time.perf_counter()
        ctl.predict(obs)
        ctl.observe(r, info, term)
        times[i] = time.perf_counter() - t0
    return times


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv: List[str] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,64,1024,4096")
    ap.add_argument("--latency-n", type=int, default=2000)
    ap.add_argument("--seconds", type=float, default=3.0, help="time per throughput point")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    env, data = record(1, RECORD_STEPS)
    ctl = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=1)
    ctl.reset(1)
    timed_loop(ctl, data, 200)
    lat = timed_loop(ctl, data, args.latency_n) * 1e6
    print(f"latency, 1 plate (2 axis-decisions, learning included): p50 {np.median(lat):.0f} us, "
          f"p99 {np.percentile(lat, 99):.0f} us, max {lat.max():.0f} us "
          f"(n={args.latency_n})")
    print(f"{'plates':>7} {'axis-dec/s':>12} {'us/call':>9} {'net steps':>9} {'peak RSS MB':>11}")
    for b in (int(x) for x in args.batches.split(",")):
        env, data = record(b, 20)
        ctl = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=1)
        ctl.reset(b)
        timed_loop(ctl, data, 3)
        n, total, steps = 0, 0.0, 0.0
        while total < args.seconds:
            total += float(timed_loop(ctl, data[n % len(data):], 1).sum())
            steps += float(ctl.last_decision_steps().mean())
            n += 1
        rate = 2 * b * n / total
        print(f"{b:>7} {rate:>12.0f} {total / n * 1e6:>9.0f} {steps / n:>9.2f} "
              f"{peak_rss_mb():>11.0f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
