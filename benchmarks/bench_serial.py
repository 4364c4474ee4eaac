"""Host-side loop time per iteration over a pseudo-terminal, lock-step.

Starts the plate emulator (``python -m snnctl.hardware.emulator``) as a subprocess, runs the
serial env with a controller for ``--steps`` lock-step iterations and prints, in ms:

* ``loop``: one iteration as the host sees it: decision (``predict``) + CMD out + wait for
  the POS + parse + observer + reward + learning (``observe``); it includes the emulator's
  physics step (on a real plate: the plate's own sample/servo time);
* ``decision``: ``predict`` alone;
* ``rtt``: CMD written -> POS parsed (link + emulator);
* ``host``: loop minus rtt, the host's own work per iteration.

Usage: ``python benchmarks/bench_serial.py [--steps 2000] [--controller region|snn]``.
The paper reports 6-10 ms per iteration on its rig; the aim here is p50 <= 1 ms.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np
import torch


def percentiles(name: str, values_s: np.ndarray) -> str:
    ms = np.asarray(values_s) * 1e3
    return (f"{name:>9}: p50 {np.percentile(ms, 50):7.3f} ms   p99 {np.percentile(ms, 99):7.3f}"
            f" ms   mean {ms.mean():7.3f} ms   max {ms.max():7.3f} ms")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--controller", choices=("region", "snn"), default="region",
                        help="region: the fixed reference policy; snn: a BDM-SNN learning "
                             "online (default BDMSNNConfig)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    from snnctl.controllers import RegionPolicyController
    from snnctl.envs import DecisionParams, PlantParams
    from snnctl.hardware import SerialConfig, SerialPlateEnv

    plant, dec = PlantParams(), DecisionParams()
    if args.controller == "snn":
        from snnctl.controllers.snn import BDMSNNController
        from snnctl.snn import BDMSNNConfig

        ctl = BDMSNNController(plant, dec, BDMSNNConfig(), seed=0)
    else:
        ctl = RegionPolicyController(plant, dec)
    ctl.reset(batch=1)
    emu = subprocess.Popen([sys.executable, "-m", "snnctl.hardware.emulator",
                            "--exit-after-s", "600"], stdout=subprocess.PIPE, text=True)
    try:
        path = emu.stdout.readline().strip()
        config = SerialConfig(url=path, max_episode_steps=args.steps + args.warmup + 1)
        loop, decision, rtt = [], [], []
        with SerialPlateEnv(config, params=plant, decision=dec) as env:
            obs, _ = env.reset(seed=0)
            for k in range(args.steps + args.warmup):
                t0 = time.perf_counter()
                action = ctl.predict(obs)[0]
                t1 = time.perf_counter()
                obs, reward, term, trunc, info = env.step(action)
                ctl.observe(info["axis_reward"][None], info, np.array([term]))
                t2 = time.perf_counter()
                if k >= args.warmup:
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
    loop, decision, rtt = map(np.asarray, (loop, decision, rtt))
    print(f"serial lock-step over {path}, controller={ctl.name}, {len(loop)} iterations")
    print(percentiles("loop", loop))
    print(percentiles("decision", decision))
    print(percentiles("rtt", rtt))
    print(percentiles("host", loop - rtt))
    print(f"link: frames_sent={stats['frames_sent']} discards={stats['discards_total']} "
          f"resends={stats['resends']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
