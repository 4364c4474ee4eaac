"""Soak test of the serial link: how many lock-step runs on a noisy line are aborted.

For each seed, starts the plate emulator with that seed and the fault flags (default 5 % of
POS lines corrupted and 2 % lost, independently), runs ``--steps`` lock-step steps of the
reference policy over the pseudo-terminal with the default link timeouts (read 0.1 s, link
0.5 s) and records whether the run finished or was aborted by a dead-link error. Prints one
line per seed (wall time, resends, gaps, the longest gap), the count of aborted runs and what a
model of independent faults expects (:func:`abort_probability`, for both resend policies).

Usage: ``python benchmarks/serial_soak.py [--seeds 20] [--steps 10000] [--jobs 2]
[--faults "--corrupt-rate 0.05 --drop-rate 0.02"] [--no-resend-on-discard]``
(about 25 s per 10,000-step run on an idle machine: the lost lines cost a read timeout each).
``--no-resend-on-discard`` resends only after read timeouts (the protocol text's minimum).
"""

from __future__ import annotations

import argparse
import functools
import json
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

DEFAULT_FAULTS = "--corrupt-rate 0.05 --drop-rate 0.02"
EMULATOR_LIFETIME_S = 3600
"""The emulator child exits by itself after this long (a crashed soak leaves nothing)."""


def soak_one(seed: int, steps: int, faults: list[str], resend_on_discard: bool) -> dict:
    """One run; returns its outcome and link statistics."""
    from snnctl.controllers.region_policy import RegionPolicyController
    from snnctl.envs import DecisionParams, PlantParams
    from snnctl.hardware import SerialConfig, SerialLinkError, SerialPlateEnv

    plant, dec = PlantParams(), DecisionParams()
    ctl = RegionPolicyController(plant, dec)
    emu = subprocess.Popen([sys.executable, "-m", "snnctl.cli.emulator", "--seed",
                            str(seed), "--exit-after-s", str(EMULATOR_LIFETIME_S), *faults],
                           stdout=subprocess.PIPE, text=True)
    error, done, episodes = None, 0, 1
    t0 = time.monotonic()
    try:
        path = emu.stdout.readline().strip()
        config = SerialConfig(url=path, max_episode_steps=steps + 1,
                              resend_on_discard=resend_on_discard)
        with SerialPlateEnv(config, params=plant, decision=dec) as env:
            try:
                obs, _ = env.reset(seed=seed)
                while done < steps:
                    obs, _, term, trunc, _ = env.step(ctl.predict(obs)[0])
                    done += 1
                    if term or trunc:
                        obs, _ = env.reset()
                        episodes += 1
            except SerialLinkError as err:
                error = str(err)
            stats = env.link_stats()
    finally:
        emu.terminate()
        emu.wait(timeout=10)
    return {"seed": seed, "steps": done, "episodes": episodes, "aborted": error is not None,
            "error": error, "wall_s": time.monotonic() - t0, "link": stats,
            "rtt_p50_ms": stats["rtt_p50_ms"], "rtt_p99_ms": stats["rtt_p99_ms"],
            "mean_step_ms": 1e3 * (time.monotonic() - t0) / max(done, 1)}


MODEL_TICK_S = 1e-3
"""Time grid of :func:`abort_probability` (and the round trip it assumes for an answer)."""


def abort_probability(corrupt_rate: float, drop_rate: float, read_timeout_s: float,
                      link_timeout_s: float, resend_on_discard: bool) -> float:
    """Probability that one lock-step exchange dies, for independent faults per answer line:
    each send's answer is lost (``drop_rate``: the wait runs the read timeout), damaged
    (``corrupt_rate``: the wait runs the read timeout, or, with ``resend_on_discard``, ends
    after a round trip of :data:`MODEL_TICK_S` when no early resend happened within the last
    read timeout) or good; the exchange dies when a send would start at the link timeout."""

    read, link = round(read_timeout_s / MODEL_TICK_S), round(link_timeout_s / MODEL_TICK_S)

    @functools.cache
    def dies(t: int, last_early: int) -> float:
        if t >= link:
            return 1.0
        p = drop_rate * dies(t + read, last_early)
        if resend_on_discard and t + 1 - last_early >= read:
            return p + corrupt_rate * dies(t + 1, t + 1)
        return p + corrupt_rate * dies(t + read, last_early)

    return dies(0, -read)


def _rates(faults: list[str]) -> tuple:
    """(corrupt_rate, drop_rate) of the emulator flags."""
    from snnctl.cli.emulator import build_parser

    args = build_parser().parse_args(faults)
    return args.corrupt_rate, args.drop_rate


def _child(args: argparse.Namespace) -> int:
    print(json.dumps(soak_one(args.seed, args.steps, shlex.split(args.faults),
                              not args.no_resend_on_discard)))
    return 0


def _run_child(seed: int, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--seed", str(seed),
           "--steps", str(args.steps), "--faults", args.faults]
    if args.no_resend_on_discard:
        cmd.append("--no-resend-on-discard")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"serial_soak: seed {seed} failed to run:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    parser.add_argument("--faults", default=DEFAULT_FAULTS, help="emulator fault flags")
    parser.add_argument("--no-resend-on-discard", action="store_true",
                        help="serial.resend_on_discard=false: resend only after timeouts")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        return _child(args)
    for name in ("seeds", "steps", "jobs"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name}={getattr(args, name)} must be >= 1")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    policy = "timeouts only" if args.no_resend_on_discard else "resend on discard"
    print(f"serial soak: {args.seeds} seeds x {args.steps} lock-step steps, faults "
          f"'{args.faults}', {policy}, default read/link timeouts", flush=True)
    results = []
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for r in pool.map(lambda s: _run_child(s, args), seeds):
            link = r["link"]
            print(f"seed {r['seed']:3d}: {'ABORTED' if r['aborted'] else 'finished'} "
                  f"{r['steps']:6d} steps in {r['wall_s']:6.1f} s; resends {link['resends']:4d}"
                  f", discards {link['discards_total']:4d}, silent gaps "
                  f"{link['gaps']['silent']:4d}, longest gap {link['longest_gap_ms']:6.1f} ms"
                  f", rtt p50/p99 {r['rtt_p50_ms']:.2f}/{r['rtt_p99_ms']:.2f} ms", flush=True)
            if r["aborted"]:
                print(f"          {r['error']}", flush=True)
            results.append(r)
    aborted = sum(r["aborted"] for r in results)
    longest = max(r["link"]["longest_gap_ms"] for r in results)
    resends = sum(r["link"]["resends"] for r in results)
    print(f"aborted runs: {aborted} / {len(results)}; {sum(r['steps'] for r in results)} steps,"
          f" {resends} resends, the longest gap {longest:.1f} ms")
    from snnctl.envs import PlantParams
    from snnctl.hardware import SerialConfig

    config, period_s = SerialConfig(), PlantParams().control_period_s
    corrupt, drop = _rates(shlex.split(args.faults))
    for early in (True, False):
        p = abort_probability(corrupt, drop, config.read_timeout_s, config.link_timeout_s, early)
        runs = 1.0 - (1.0 - p) ** args.steps
        print(f"model ({'resend on discard' if early else 'timeouts only'}, independent "
              f"faults): P(dead link) per step {p:.3g}, per run {runs:.3g}, P(any of "
              f"{args.seeds} runs aborted) {1.0 - (1.0 - runs) ** args.seeds:.3g}, one dead "
              f"link per {period_s / max(p, 1e-300) / 3600:.3g} h of steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
