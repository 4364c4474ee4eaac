"""Speed of the BDM-SNN controller: prints latency and throughput (never asserts on time).

* latency: one decision for one plate (both axes, R-STDP update included: ``predict`` +
  ``observe``), p50 / p99 / max in microseconds, on ``--threads`` torch threads (default 1:
  one core);
* throughput: axis-decisions per second (learning included) at 1, 64, 1024, 4096 plates, on
  each of ``--tp-threads`` (default 1 and 2: this machine's cores);
* peak memory: the process's peak resident set size after each point;
* every figure for each registered backend in the same process (``numba``, the default, and
  the step-by-step ``reference``; :mod:`snnctl.snn.backends`), with the speed-up over the
  reference, so that the ratios do not depend on how loaded the machine is;
* a check that each backend made the reference's decisions on the timed sequence;
* ``--layouts``: the cost of one decision (the network call with learning: forward + reward)
  of each task's network layout on each backend, and its ratio to the paper's (9 states x 2
  actions, two networks: one plate): the robust task (10 x 2), CartPole (162 x 2, one
  network), a large grid (63 x 7); and per control step of the robust task's controller
  (it decides every ``hold_steps`` steps).

Observations and rewards come from a pre-recorded run of the simulated plate, so only the
controller is timed.

    python benchmarks/bench_snn.py
    python benchmarks/bench_snn.py --batches 1,64 --latency-n 500 --tp-threads 1
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import numpy as np
import torch

from snnctl.controllers.bdm_snn import BDMSNNController
from snnctl.envs import BallOnPlateVectorEnv
from snnctl.snn import BDMSNNConfig
from snnctl.snn.backends import numba as numba_backend
from snnctl.snn.backends import registered

RECORD_STEPS = 200
"""Steps of the recorded run the timed loops cycle through."""
WARMUP_CALLS = 3
"""Untimed predict+observe calls before each throughput point."""
PATHS = tuple((name, {"backend": name}) for name in registered() if name != "auto")
"""(label, BDMSNNConfig fields) of the backends timed (the reference last)."""
PATHS = tuple(sorted(PATHS, key=lambda p: p[0] == "reference"))


def record(batch: int, steps: int, seed: int = 0):
    """(env, [(obs, next obs, reward, info t_s, terminated)]) of a run of ``batch`` plates under a
    learning controller (:func:`record_with` on the paper task's vector env)."""
    env = BallOnPlateVectorEnv(num_envs=batch, init_pos_min_m=0.05)
    return env, record_with(env, steps, seed)


def timed_loop(ctl, data, n: int, actions: list[np.ndarray] = None) -> np.ndarray:
    """Wall time (s) of each of ``n`` predict+observe calls (actions appended if a list)."""
    times = np.empty(n)
    for i in range(n):
        obs, nxt, r, info, term = data[i % len(data)]
        t0 = time.perf_counter()
        a = ctl.predict(obs)
        ctl.observe(nxt, r, info, term)
        times[i] = time.perf_counter() - t0
        if actions is not None:
            actions.append(a)
    return times


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def controller(env, batch: int, fields: dict) -> BDMSNNController:
    ctl = BDMSNNController(env.params, env.decision, BDMSNNConfig(**fields), seed=1)
    ctl.reset(batch)
    return ctl


def throughput(env, data, batch: int, fields: dict, seconds: float
               ) -> tuple[float, float, float, list[np.ndarray]]:
    """(axis-decisions/s, us per call, mean network steps, actions) over ~``seconds``."""
    ctl = controller(env, batch, fields)
    acts: list[np.ndarray] = []
    timed_loop(ctl, data, WARMUP_CALLS, acts)
    n, total, steps = 0, 0.0, 0.0
    while total < seconds:
        i = (WARMUP_CALLS + n) % len(data)
        total += float(timed_loop(ctl, data[i:i + 1], 1, acts).sum())
        steps += float(ctl.last_decision_steps().mean())
        n += 1
    return 2 * batch * n / total, total / n * 1e6, steps / n, acts


LAYOUTS = (("paper (9x2, 2 networks)", 9, 2, 2), ("robust (10x2, 2 networks)", 10, 2, 2),
           ("cartpole (162x2, 1 network)", 162, 2, 1), ("grid (63x7, 2 networks)", 63, 7, 2))
"""(label, states, actions, networks) of the decision-cost comparison."""


def decision_cost_us(ns: int, na: int, batch: int, backend: str, n: int) -> np.ndarray:
    """Wall time (us) of ``n`` decisions with learning (forward + TD reward) of ``batch``
    networks of ``ns`` states and ``na`` actions, on random states and rewards."""
    from snnctl.snn import BDMSNN, make_rule

    net = BDMSNN(BDMSNNConfig(backend=backend), ns, na, batch=batch, seeds=range(batch))
    rule = make_rule(net)
    g = np.random.default_rng(0)
    states = [torch.as_tensor(g.integers(0, ns, batch)) for _ in range(64)]
    rewards = [g.normal(size=batch).astype(np.float32) for _ in range(64)]
    out = np.empty(n)
    for i in range(n + WARMUP_CALLS):
        t0 = time.perf_counter()
        net(states[i % 64])
        rule.reward(rewards[i % 64])
        if i >= WARMUP_CALLS:
            out[i - WARMUP_CALLS] = time.perf_counter() - t0
    return out * 1e6


def layouts(n: int) -> None:
    """Print the decision cost of every layout of :data:`LAYOUTS` per backend (p50, ratio to
    the paper layout's on the same backend), then the robust task's cost per control step."""
    from snnctl.cli.schemas import preset

    print(f"\n{'layout':<30} {'backend':>9} {'p50 us':>8} {'p99 us':>8} {'vs paper':>8}")
    for backend, _ in PATHS:
        base = None
        for label, ns, na, b in LAYOUTS:
            t = decision_cost_us(ns, na, b, backend, n if backend != "reference" else n // 10)
            p50 = float(np.median(t))
            base = base or p50
            print(f"{label:<30} {backend:>9} {p50:>8.0f} {np.percentile(t, 99):>8.0f} "
                  f"{p50 / base:>7.2f}x", flush=True)
    env_r = BallOnPlateVectorEnv(num_envs=1, init_pos_min_m=0.05, decision=preset("task", "robust"))
    env_p, data_p = record(1, RECORD_STEPS)
    _, data_r = env_r, record_with(env_r, RECORD_STEPS)
    for label, env, data in (("paper", env_p, data_p), ("robust", env_r, data_r)):
        ctl = controller(env, 1, {})
        lat = timed_loop(ctl, data, n) * 1e6
        print(f"per control step, {label:<7} task, 1 plate, learning: p50 {np.median(lat):.0f} "
              f"us (a decision every {env.decision.hold_steps} steps)")


def record_with(env, steps: int, seed: int = 0):
    """:func:`record` on a given env."""
    ctl = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=seed)
    ctl.reset(env.num_envs)
    obs, info = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        a = ctl.predict(obs)
        nxt, _, term, _, info = env.step(a)
        out.append((obs, nxt, info["axis_reward"], {"t_s": info["t_s"]}, term))
        ctl.observe(nxt, info["axis_reward"], info, term)
        obs = nxt
    return out


def main(argv: list[str] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,64,1024,4096")
    ap.add_argument("--latency-n", type=int, default=2000)
    ap.add_argument("--seconds", type=float, default=3.0, help="time per throughput point")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (latency)")
    ap.add_argument("--tp-threads", default="1,2",
                    help=f"comma-separated torch thread counts for throughput (this machine "
                         f"has {os.cpu_count()} cores; the numba backend splits batches of "
                         f"{numba_backend.PARALLEL_MIN_BATCH}+ networks over them)")
    ap.add_argument("--layouts", action="store_true",
                    help="only the decision cost per task layout (see the module docstring)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.layouts:
        layouts(args.latency_n)
        return 0
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()} (latency), "
          f"{args.tp_threads} (throughput); backends: {[p[0] for p in PATHS]}")
    env, data = record(1, RECORD_STEPS)
    p50 = {}
    for label, fields in PATHS:
        ctl = controller(env, 1, fields)
        timed_loop(ctl, data, 200)
        lat = timed_loop(ctl, data, args.latency_n) * 1e6
        p50[label] = float(np.median(lat))
        print(f"latency {label:>9}, 1 plate (2 axis-decisions, learning included): "
              f"p50 {np.median(lat):.0f} us, p99 {np.percentile(lat, 99):.0f} us, "
              f"max {lat.max():.0f} us (n={args.latency_n})", flush=True)
    for label, _ in PATHS[:-1]:
        print(f"latency p50 ratio reference/{label}: {p50['reference'] / p50[label]:.1f}x")
    print(f"{'plates':>7} {'threads':>7} {'path':>9} {'axis-dec/s':>12} {'us/call':>10} "
          f"{'net steps':>9} {'peak RSS MB':>11} {'speed-up':>8} {'same actions':>12}")
    for b in (int(x) for x in args.batches.split(",")):
        env, data = record(b, 20)
        for nt in (int(x) for x in args.tp_threads.split(",")):
            torch.set_num_threads(nt)
            res = {label: throughput(env, data, b, fields, args.seconds)
                   for label, fields in PATHS}
            ref = res["reference"]
            for label, _ in PATHS:
                rate, us, steps, acts = res[label]
                extra = ""
                if label != "reference":
                    n = min(len(acts), len(ref[3]))
                    same = all(np.array_equal(x, y) for x, y in zip(acts[:n], ref[3][:n]))
                    extra = f"{rate / ref[0]:>7.1f}x {str(same) + f' ({n})':>12}"
                print(f"{b:>7} {nt:>7} {label:>9} {rate:>12.0f} {us:>10.0f} {steps:>9.2f} "
                      f"{peak_rss_mb():>11.0f} {extra}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
