"""Soak test of the serial link: how many lock-step runs on a noisy line are aborted, and what
the resends cost, with resends paced by the measured round trip against the fixed timeout.

For each seed, starts the plate emulator with that seed and the fault flags (default 5 % of
POS lines corrupted and 2 % lost, independently), runs ``--steps`` lock-step steps of the
reference policy over the pseudo-terminal and records whether the run finished or was
aborted by a dead-link error. Each seed runs under two resend policies, in turn, in child
processes of this one:

* ``paced``: the defaults, the resend timeout (RTO) from the measured round trip (RFC 6298:
  ``rto_min_s`` 5 ms .. ``rto_max_s`` 0.1 s, backoff x2 up to x4 per timeout of a request);
* ``fixed``: the reference, a fixed 0.1 s resend timeout (``rto_min_s = rto_max_s =
  read_timeout_s = 0.1``, no backoff): the pacing of protocol revision 1.1 before.

Both have the default link timeout (0.5 s). Prints one line per run (wall time, resends per
1000 steps, the most resends of one request, the longest gap between valid answers, the
resend timer's SRTT / RTTVAR / RTO at the end and the largest RTO in force), then per policy
the aborted runs, resends per 1000 steps, the longest gap, the RTO and the wall time a step,
the ratios paced / fixed (from the steps each ran: an aborted run counts up to its abort),
and what a model of independent faults expects (:func:`abort_probability`; bursts, which
chain, are worse than it).

Usage: ``python benchmarks/serial_soak.py [--seeds 20] [--steps 10000] [--jobs 2]
[--faults "--corrupt-rate 0.05 --drop-rate 0.02"] [--no-resend-on-discard]
[--policies paced,fixed]``. The review's line: ``--faults "--corrupt-rate 0.01 --drop-rate
0.01 --burst-len 4" --steps 6000``. A fixed-timeout run takes about 25 s per 10,000 steps
on the default faults (each lost line costs 0.1 s), a paced one a few.
``--no-resend-on-discard`` resends only after timeouts (the protocol text's minimum).
"""

from __future__ import annotations

import argparse
import functools
import json
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

DEFAULT_FAULTS = "--corrupt-rate 0.05 --drop-rate 0.02"
EMULATOR_LIFETIME_S = 3600
"""The emulator child exits by itself after this long (a crashed soak leaves nothing)."""
FIXED_TIMEOUT_S = 0.1
"""The reference policy's fixed resend timeout (revision 1.1's read timeout)."""
POLICIES = ("paced", "fixed")
"""``paced``: the RTO from the measured round trip (the defaults); ``fixed``: the reference."""
PER_STEPS = 1000
"""Resends are reported per this many steps."""
MS_PER_S = 1e3


def policy_config(policy: str) -> dict[str, Any]:
    """The ``SerialConfig`` changes of a resend policy (:data:`POLICIES`)."""
    if policy == "paced":
        return {}
    if policy == "fixed":
        return {"read_timeout_s": FIXED_TIMEOUT_S, "rto_min_s": FIXED_TIMEOUT_S,
                "rto_max_s": FIXED_TIMEOUT_S, "rto_backoff": 1.0}
    raise SystemExit(f"policy {policy!r} is unknown; allowed: {POLICIES}")


def soak_one(seed: int, steps: int, faults: list[str], resend_on_discard: bool,
             policy: str) -> dict:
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
    try:
        path = emu.stdout.readline().strip()
        config = SerialConfig(url=path, max_episode_steps=steps + 1,
                              resend_on_discard=resend_on_discard, **policy_config(policy))
        with SerialPlateEnv(config, params=plant, decision=dec) as env:
            obs, _ = env.reset(seed=seed)
            t0 = time.monotonic()  # (after the handshake and the first-call costs)
            try:
                while done < steps:
                    obs, _, term, trunc, _ = env.step(ctl.predict(obs)[0])
                    done += 1
                    if term or trunc:
                        obs, _ = env.reset()
                        episodes += 1
            except SerialLinkError as err:
                error = str(err)
            wall_s = time.monotonic() - t0
            env.level("completed" if error is None else "link_timeout")
            stats = env.link_stats()
    finally:
        emu.terminate()
        emu.wait(timeout=10)
    return {"seed": seed, "policy": policy, "steps": done, "episodes": episodes,
            "aborted": error is not None, "error": error, "wall_s": wall_s, "link": stats,
            "rtt_p50_ms": stats["rtt_p50_ms"], "rtt_p99_ms": stats["rtt_p99_ms"],
            "mean_step_ms": MS_PER_S * wall_s / max(done, 1)}


MODEL_TICK_S = 1e-3
"""Time grid of :func:`abort_probability` (and the round trip it assumes for an answer)."""


def abort_probability(corrupt_rate: float, drop_rate: float,
                      wait_s: Callable[[int], float], link_timeout_s: float,
                      resend_on_discard: bool) -> float:
    """Probability that one lock-step exchange dies, for independent faults per answer line:
    each send's answer is lost (``drop_rate``: the wait runs out), damaged (``corrupt_rate``:
    the wait runs out, or, with ``resend_on_discard``, ends after a round trip of
    :data:`MODEL_TICK_S` when no early resend happened within the current wait) or good; the
    exchange dies when a send would start at the link timeout. ``wait_s(n)``: a send's wait
    after ``n`` timeouts of its request (s)."""

    link = round(link_timeout_s / MODEL_TICK_S)
    waits = [max(1, round(wait_s(0) / MODEL_TICK_S))]
    while len(waits) < link:  # until the backoff stops growing
        waits.append(max(1, round(wait_s(len(waits)) / MODEL_TICK_S)))
        if waits[-1] == waits[-2]:
            break
    last_n = len(waits) - 1

    @functools.cache
    def dies(t: int, n: int, last_early: int) -> float:
        if t >= link:
            return 1.0
        w, after = waits[n], min(n + 1, last_n)
        p = drop_rate * dies(t + w, after, last_early)
        if resend_on_discard and t + 1 - last_early >= w:
            return p + corrupt_rate * dies(t + 1, n, t + 1)
        return p + corrupt_rate * dies(t + w, after, last_early)

    return dies(0, 0, -link)


def _rates(faults: list[str]) -> tuple:
    """(corrupt_rate, drop_rate) of the emulator flags."""
    from snnctl.cli.emulator import build_parser

    args = build_parser().parse_args(faults)
    return args.corrupt_rate, args.drop_rate


def _child(args: argparse.Namespace) -> int:
    print(json.dumps(soak_one(args.seed, args.steps, shlex.split(args.faults),
                              not args.no_resend_on_discard, args.policy)))
    return 0


def _run_child(seed: int, policy: str, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--seed", str(seed),
           "--steps", str(args.steps), "--faults", args.faults, "--policy", policy]
    if args.no_resend_on_discard:
        cmd.append("--no-resend-on-discard")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"serial_soak: seed {seed} ({policy}) failed to run:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _per_k(resends: int, steps: int) -> float:
    return PER_STEPS * resends / max(steps, 1)


def _ms(value: float | None) -> str:
    return "   -  " if value is None else f"{value * MS_PER_S:6.2f}"


def _summary(results: list[dict]) -> dict[str, float]:
    steps = sum(r["steps"] for r in results)
    return {"runs": len(results), "aborted": sum(r["aborted"] for r in results),
            "steps": steps,
            "resends_per_k": _per_k(sum(r["link"]["resends"] for r in results), steps),
            "longest_gap_s": max(r["link"]["longest_gap_s"] for r in results),
            "max_consecutive": max(r["link"]["max_consecutive_resends"] for r in results),
            "rto_peak_s": max(r["link"]["rto_peak_s"] for r in results),
            "rto_s": sum(r["link"]["rto_s"] for r in results) / len(results),
            "wall_s": sum(r["wall_s"] for r in results),
            "step_ms": MS_PER_S * sum(r["wall_s"] for r in results) / max(steps, 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    parser.add_argument("--faults", default=DEFAULT_FAULTS, help="emulator fault flags")
    parser.add_argument("--no-resend-on-discard", action="store_true",
                        help="serial.resend_on_discard=false: resend only after timeouts")
    parser.add_argument("--policies", default=",".join(POLICIES),
                        help="resend policies to run, comma-separated (default: %(default)s)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--policy", default="paced", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        return _child(args)
    for name in ("seeds", "steps", "jobs"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name}={getattr(args, name)} must be >= 1")
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    for p in policies:
        policy_config(p)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    early = "timeouts only" if args.no_resend_on_discard else "resend on discard"
    print(f"serial soak: {args.seeds} seeds x {args.steps} lock-step steps, faults "
          f"'{args.faults}', {early}, policies {policies}, default link timeout", flush=True)
    jobs = [(s, p) for s in seeds for p in policies]  # the policies in turn: drift hits both
    results: dict[str, list[dict]] = {p: [] for p in policies}
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for r in pool.map(lambda job: _run_child(job[0], job[1], args), jobs):
            link = r["link"]
            print(f"seed {r['seed']:3d} {r['policy']:>5}: "
                  f"{'ABORTED' if r['aborted'] else 'finished'} {r['steps']:6d} steps in "
                  f"{r['wall_s']:6.1f} s; resends/{PER_STEPS} "
                  f"{_per_k(link['resends'], r['steps']):6.2f} (most in a row "
                  f"{link['max_consecutive_resends']:2d}), discards {link['discards_total']:4d}"
                  f", longest gap {link['longest_gap_ms']:6.1f} ms; srtt/rttvar/rto "
                  f"{_ms(link['srtt_s'])}/{_ms(link['rttvar_s'])}/{_ms(link['rto_s'])} ms, "
                  f"rto peak {_ms(link['rto_peak_s'])} ms; rtt p50/p99 "
                  f"{r['rtt_p50_ms']:.2f}/{r['rtt_p99_ms']:.2f} ms", flush=True)
            if r["aborted"]:
                print(f"          {r['error']}", flush=True)
            results[r["policy"]].append(r)
    summaries = {p: _summary(rs) for p, rs in results.items()}
    for p, s in summaries.items():
        print(f"{p:>5}: aborted runs {s['aborted']} / {s['runs']}; {s['steps']} steps; "
              f"resends per {PER_STEPS} steps {s['resends_per_k']:.2f}; most in a row "
              f"{s['max_consecutive']}; longest gap {s['longest_gap_s'] * MS_PER_S:.1f} ms; "
              f"rto at the end (mean) {s['rto_s'] * MS_PER_S:.2f} ms, peak "
              f"{s['rto_peak_s'] * MS_PER_S:.2f} ms; steps' wall time {s['wall_s']:.1f} s "
              f"({s['step_ms']:.2f} ms a step)")
    if "paced" in summaries and "fixed" in summaries:
        a, b = summaries["paced"], summaries["fixed"]

        def ratio(key: str) -> str:
            return f"{a[key] / b[key]:.3g}" if b[key] else "-"

        print(f"paced / fixed: resends per {PER_STEPS} steps {ratio('resends_per_k')}, longest "
              f"gap {ratio('longest_gap_s')}, wall time a step {ratio('step_ms')}, aborted "
              f"runs {a['aborted']} vs {b['aborted']}")
    from snnctl.envs import PlantParams
    from snnctl.hardware import SerialConfig
    from snnctl.hardware.link import ResendTimer

    period_s = PlantParams().control_period_s
    corrupt, drop = _rates(shlex.split(args.faults))
    for policy in policies:
        config = SerialConfig(**policy_config(policy))
        timer = ResendTimer(config)
        timer.sample(MODEL_TICK_S)  # the model's round trip: RTO at its floor on a pty
        for discard in (True, False):
            p = abort_probability(corrupt, drop, timer.wait_s, config.link_timeout_s, discard)
            runs = 1.0 - (1.0 - p) ** args.steps
            print(f"model ({policy}, {'resend on discard' if discard else 'timeouts only'}, "
                  f"independent faults): P(dead link) per step {p:.3g}, per run {runs:.3g}, "
                  f"P(any of {args.seeds} runs aborted) {1.0 - (1.0 - runs) ** args.seeds:.3g}"
                  f", one dead link per {period_s / max(p, 1e-300) / 3600:.3g} h of steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
