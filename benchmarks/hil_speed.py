"""Speed of the hardware-in-the-loop plate (``hil://``, the firmware in simavr): simulated
seconds per wall second, and per CPU second (this process and the harness together), of the
serial env with LQR in lock-step and in streaming.

Usage: ``python benchmarks/hil_speed.py [--steps 1500] [--rounds 3]`` after ``make -C
firmware && make -C firmware/hil``. Prints one line per run and the medians. The machine's
other load slows the wall-clock figure; the CPU figure is the cost of the co-simulation.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
from pathlib import Path

from snnctl.baselines.classical import LQRConfig, LQRController
from snnctl.hardware.config import SerialConfig
from snnctl.hardware.serial_env import SerialPlateEnv
from snnctl.physics.decision import DecisionParams
from snnctl.physics.params import PlantParams

ROOT = Path(__file__).resolve().parent.parent
ELF = {t: ROOT / "firmware" / "build" / f"snnctl_plate_{t}.elf"
       for t in ("lockstep", "streaming")}


def cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its finished children."""
    me, kids = (resource.getrusage(w) for w in (resource.RUSAGE_SELF,
                                                  resource.RUSAGE_CHILDREN))
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def run(timing: str, steps: int, seed: int) -> tuple[float, float, float]:
    """(simulated s, wall s, CPU s) of ``steps`` LQR steps over hil://."""
    plant, dec = PlantParams(), DecisionParams()
    cfg = SerialConfig(url=f"hil://{ELF[timing]}?seed={seed}", timing=timing,
                       max_episode_steps=steps)
    env = SerialPlateEnv(cfg, params=plant, decision=dec)
    ctl = LQRController(plant, dec, LQRConfig())
    env.warm_up()
    obs, _ = env.reset(seed=seed)
    ctl.reset(1)
    port = env.link.port
    sim0, wall0, cpu0 = port.clock(), time.perf_counter(), cpu_s()
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(ctl.predict(obs[None])[0])
        if term or trunc:
            break
    sim = port.clock() - sim0
    wall = time.perf_counter() - wall0
    env.close()                                   # (the harness exits: its CPU is counted)
    return sim, wall, cpu_s() - cpu0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    for timing in ("lockstep", "streaming"):
        per_wall, per_cpu = [], []
        for r in range(args.rounds):
            sim, wall, cpu = run(timing, args.steps, r)
            per_wall.append(sim / wall)
            per_cpu.append(sim / cpu)
            print(f"{timing:9s} round {r}: {sim:.1f} simulated s in {wall:.1f} wall s "
                  f"({sim / wall:.2f} x real time), {cpu:.1f} CPU s ({sim / cpu:.2f} simulated "
                  f"s per CPU s)", flush=True)
        print(f"{timing:9s} median: {statistics.median(per_wall):.2f} simulated s per wall s, "
              f"{statistics.median(per_cpu):.2f} per CPU s")


if __name__ == "__main__":
    main()
