"""Host-side loop time per iteration over a pseudo-terminal, lock-step, on a clean and a noisy
line, against a reference revision of the code in the same run.

Starts the plate emulator (``python -m snnctl.hardware.emulator``) as a subprocess, runs the
serial env with a controller for ``--steps`` lock-step iterations and prints, in ms:

* ``loop``: one iteration as the host sees it: decision (``predict``) + CMD out + wait for
  the POS + parse + observer + reward + learning (``observe``); it includes the emulator's
  physics step (on a real plate: the plate's own sample/servo time);
* ``decision``: ``predict`` alone;
* ``rtt``: CMD written -> POS parsed (link + emulator);
* ``host``: loop minus rtt, the host's own work per iteration.

Each measurement runs in a child process. ``--reference REV`` (a git revision, e.g. the
main branch before a change) exports that revision's ``snnctl`` and ``snnctl.baselines`` to a
temporary folder and measures its host code on the clean line too, in rounds alternating
with the current code (both against the current emulator), so that the machine's drift
hits both alike; the ratio of the pooled p50s is printed. The noisy line (``--noisy``, the
emulator's fault flags; default 5 % corrupted + 2 % lost POS lines) is measured with the
current code only.

Usage: ``python benchmarks/bench_serial.py [--steps 2000] [--rounds 3] [--controller
region|snn] [--reference main] [--noisy "--corrupt-rate 0.05 --drop-rate 0.02"]``.
The paper reports 6-10 ms per iteration on its rig; the aim here is p50 <= 1 ms on a clean
line with the reference policy.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_NOISY = "--corrupt-rate 0.05 --drop-rate 0.02"
EMULATOR_LIFETIME_S = 600
"""The emulator child exits by itself after this long (a crashed bench leaves nothing)."""


def percentiles(name: str, values_s: np.ndarray) -> str:
    ms = np.asarray(values_s) * 1e3
    return (f"{name:>9}: p50 {np.percentile(ms, 50):7.3f} ms   p99 {np.percentile(ms, 99):7.3f}"
            f" ms   mean {ms.mean():7.3f} ms   max {ms.max():7.3f} ms")


# --- the measurement (in a child process) ---------------------------------------------------
def measure(steps: int, warmup: int, controller: str, emulator_flags: list[str],
            emulator_path: str) -> dict[str, object]:
    """Run the loop; returns the per-iteration times (s) and the link statistics."""
    import torch

    torch.set_num_threads(1)
    from snnctl.controllers.region_policy import RegionPolicyController
    from snnctl.envs import DecisionParams, PlantParams
    from snnctl.hardware import SerialConfig, SerialPlateEnv

    plant, dec = PlantParams(), DecisionParams()
    if controller == "snn":
        from snnctl.controllers.bdm_snn import BDMSNNController
        from snnctl.snn import BDMSNNConfig

        ctl = BDMSNNController(plant, dec, BDMSNNConfig(), seed=0)
    else:
        ctl = RegionPolicyController(plant, dec)
    ctl.reset(batch=1)
    env_vars = {**os.environ, "PYTHONPATH": emulator_path}
    emu = subprocess.Popen([sys.executable, "-m", "snnctl.cli.emulator", "--exit-after-s",
                            str(EMULATOR_LIFETIME_S), *emulator_flags],
                           stdout=subprocess.PIPE, text=True, env=env_vars)
    try:
        path = emu.stdout.readline().strip()
        config = SerialConfig(url=path, max_episode_steps=steps + warmup + 1)
        loop, decision, rtt = [], [], []
        with SerialPlateEnv(config, params=plant, decision=dec) as env:
            obs, _ = env.reset(seed=0)
            for k in range(steps + warmup):
                t0 = time.perf_counter()
                action = ctl.predict(obs)[0]
                t1 = time.perf_counter()
                obs, reward, term, trunc, info = env.step(action)
                ctl.observe(obs[None], info["axis_reward"][None], info, np.array([term]))
                t2 = time.perf_counter()
                if k >= warmup:
                    loop.append(t2 - t0)
                    decision.append(t1 - t0)
                    rtt.append(info["rtt_s"])
                if term or trunc:
                    obs, _ = env.reset()
                    ctl.reset(batch=1)
            stats = env.link_stats()
    finally:
        emu.terminate()
        emu.wait(timeout=10)
    return {"path": path, "controller": ctl.name, "loop": loop, "decision": decision,
            "rtt": rtt, "link": stats}


def _child_main(args: argparse.Namespace) -> int:
    result = measure(args.steps, args.warmup, args.controller, shlex.split(args.emulator_flags),
                     args.emulator_path)
    print(json.dumps(result))
    return 0


# --- the parent: rounds, reference tree, report ------------------------------------------------
def export_revision(rev: str, into: Path) -> Path:
    """``snnctl/`` and ``snnctl.baselines/`` of git revision ``rev`` under ``into``."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev, "snnctl",
                              "snnctl.baselines"], capture_output=True, check=False)
    if archive.returncode != 0:
        raise SystemExit(f"bench_serial: cannot export revision {rev!r}: "
                         f"{archive.stderr.decode().strip()}")
    tar_path = into / "ref.tar"
    tar_path.write_bytes(archive.stdout)
    with tarfile.open(tar_path) as tar:
        tar.extractall(into, filter="data")
    return into


def run_child(code_path: Path, args: argparse.Namespace, emulator_flags: str) -> dict:
    env_vars = {**os.environ, "PYTHONPATH": str(code_path)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--steps", str(args.steps),
           "--warmup", str(args.warmup), "--controller", args.controller,
           "--emulator-flags", emulator_flags, "--emulator-path", str(ROOT)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env_vars,
                          cwd=tempfile.gettempdir())
    if proc.returncode != 0:
        raise SystemExit(f"bench_serial: the measurement in {code_path} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def report(title: str, runs: list[dict]) -> dict[str, np.ndarray]:
    pooled = {k: np.concatenate([np.asarray(r[k]) for r in runs]) for k in
              ("loop", "decision", "rtt")}
    pooled["host"] = pooled["loop"] - pooled["rtt"]
    print(title)
    for key in ("loop", "decision", "rtt", "host"):
        print(percentiles(key, pooled[key]))
    rounds = ", ".join(f"{np.percentile(r['loop'], 50) * 1e3:.3f}" for r in runs)
    link = runs[-1]["link"]
    gaps = link.get("gaps")
    gap_text = (f" gaps={link['gaps_total']} {({k: v for k, v in gaps.items() if v})} "
                f"longest_gap={link['longest_gap_ms']:.1f} ms" if gaps is not None else "")
    print(f"     link (last round): frames_sent={link['frames_sent']} "
          f"discards={link['discards_total']} resends={link['resends']}{gap_text}")
    print(f"     loop p50 per round: {rounds} ms")
    return pooled


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--rounds", type=int, default=3,
                        help="measurements per code path on the clean line (alternating)")
    parser.add_argument("--controller", choices=("region", "snn"), default="region",
                        help="region: the fixed reference policy; snn: a BDM-SNN learning "
                             "online (default BDMSNNConfig)")
    parser.add_argument("--reference", default=None, metavar="REV",
                        help="git revision whose host code is measured on the clean line too")
    parser.add_argument("--noisy", default=DEFAULT_NOISY, metavar="FLAGS",
                        help="emulator fault flags of the noisy line ('' to skip it)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--emulator-flags", default="", help=argparse.SUPPRESS)
    parser.add_argument("--emulator-path", default=str(ROOT), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        return _child_main(args)
    if args.steps < 1 or args.rounds < 1:
        raise SystemExit(f"--steps={args.steps} and --rounds={args.rounds} must be >= 1")

    with tempfile.TemporaryDirectory(prefix="bench_serial_ref_") as tmp:
        ref_path = export_revision(args.reference, Path(tmp)) if args.reference else None
        current, reference = [], []
        for _ in range(args.rounds):
            current.append(run_child(ROOT, args, ""))
            if ref_path is not None:
                reference.append(run_child(ref_path, args, ""))
        noisy = [run_child(ROOT, args, args.noisy)] if args.noisy else []
    print(f"serial lock-step over a pty, controller={current[0]['controller']}, "
          f"{args.steps} iterations x {args.rounds} rounds per code path")
    cur = report("clean line, current code:", current)
    if reference:
        ref = report(f"clean line, reference {args.reference}:", reference)
        for key in ("loop", "host"):
            a, b = np.percentile(cur[key], 50), np.percentile(ref[key], 50)
            print(f"clean {key} p50, current / reference: {a * 1e3:.3f} / {b * 1e3:.3f} ms "
                  f"= {a / b:.3f}")
    if noisy:
        report(f"noisy line ({args.noisy}), current code:", noisy)
    return 0


if __name__ == "__main__":
    sys.exit(main())
