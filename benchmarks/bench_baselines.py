"""Baselines benchmark: PPO training throughput and decision latencies (prints only).

    python benchmarks/bench_baselines.py [--ppo-steps 50000] [--full] [--decisions 2000]

1. Training-env throughput: the project's vector backend through the SB3 adapter
   (:class:`snnctl.baselines.ppo.PlateVecEnv`) against SB3's ``make_vec_env`` (a ``DummyVecEnv`` of
   single ``BallOnPlateEnv``), both with ``n_envs`` of the default :class:`PPOConfig`.
2. PPO training: steps/s of the default config on ``--ppo-steps`` steps (a measured fraction
   of the default budget; the wall time of the default budget is extrapolated and labelled
   so), or the full budget with ``--full``.
3. Decision latency (one decision for both axes of one plate, wall time of ``predict``):
   p50 / p99 / max in microseconds for PPO, LQR, PD, and the SNN when
   ``snnctl.controllers.bdm_snn`` exists.

``torch.set_num_threads(1)``; the machine's cores may be shared, so numbers vary run to run.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

import snnctl  # noqa: F401  (registers the env)
from snnctl.baselines.classical import LQRController, PDController
from snnctl.baselines.ppo import PlateVecEnv, PPOConfig, train_ppo
from snnctl.envs import BallOnPlateEnv, BallOnPlateVectorEnv, DecisionParams, PlantParams
from snnctl.metrics import latency_stats_us

LATENCY_PERCENTILES = (50.0, 99.0)
"""Reported latency percentiles."""
ENV_BENCH_STEPS = 2000
"""Vector steps of the env-throughput comparison."""


def env_throughput(plant: PlantParams, decision: DecisionParams, n_envs: int,
                   steps: int) -> dict[str, float]:
    """Plate-steps/s of the SB3 adapter and of SB3's make_vec_env, random actions."""
    from stable_baselines3.common.env_util import make_vec_env

    out = {}
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.2, 0.2, size=(steps, n_envs, 2)).astype(np.float32)
    makers = {
        "PlateVecEnv (adapter)": lambda: PlateVecEnv(plant, decision, n_envs, 500),
        "make_vec_env (DummyVecEnv)": lambda: make_vec_env(
            BallOnPlateEnv, n_envs=n_envs, seed=0,
            env_kwargs=dict(params=plant, decision=decision)),
    }
    for label, make in makers.items():
        venv = make()
        venv.seed(0)
        venv.reset()
        t0 = time.perf_counter()
        for a in actions:
            venv.step(a)
        out[label] = steps * n_envs / (time.perf_counter() - t0)
    return out


def decision_latency_us(controller, plant: PlantParams, decision: DecisionParams,
                        n: int) -> dict[str, float]:
    """Latency of ``n`` single-plate decisions taken in closed loop on the default env."""
    env = BallOnPlateVectorEnv(num_envs=1, max_episode_steps=None, params=plant,
                               decision=decision)
    obs, _ = env.reset(seed=0)
    controller.reset(batch=1, seed=0)
    lat = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter_ns()
        action = controller.predict(obs)
        lat[k] = (time.perf_counter_ns() - t0) / 1000.0
        obs, _, term, _, info = env.step(action)
        controller.observe(obs, info["axis_reward"], info, term)
    return latency_stats_us(lat, LATENCY_PERCENTILES)


def snn_controller(plant: PlantParams, decision: DecisionParams) -> Any | None:
    """The SNN controller with its default config (as ``snnctl.runs.session`` builds it), if
    ``snnctl.controllers.bdm_snn`` exists; None (with a printed reason) otherwise."""
    try:
        from snnctl.controllers.bdm_snn import BDMSNNController
        from snnctl.snn.config import BDMSNNConfig
    except ImportError as err:
        print(f"  (no SNN controller to compare: {err})")
        return None
    try:
        return BDMSNNController(plant, decision, BDMSNNConfig(), seed=0)
    except Exception as err:  # report, do not hide
        print(f"  (the SNN controller did not build: {err!r})")
        return None


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ppo-steps", type=int, default=50_000,
                    help="training steps to measure (a fraction of the default budget)")
    ap.add_argument("--full", action="store_true", help="train the full default budget")
    ap.add_argument("--decisions", type=int, default=2000, help="timed decisions each")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    plant, decision = PlantParams(), DecisionParams()
    default = PPOConfig()

    print(f"== training env throughput, n_envs={default.n_envs}, {ENV_BENCH_STEPS} steps")
    for label, rate in env_throughput(plant, decision, default.n_envs, ENV_BENCH_STEPS).items():
        print(f"  {label:28s} {rate:9.0f} plate-steps/s")

    steps = default.total_timesteps if args.full else min(args.ppo_steps,
                                                          default.total_timesteps)
    config = default.replace(total_timesteps=steps)
    print(f"== PPO training (default config, {steps} of the default {default.total_timesteps} "
          f"steps)")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ppo = train_ppo(plant, decision, config, Path(tmp), progress_bar=False)
        wall = time.perf_counter() - t0
    rate = steps / wall
    label = "measured" if steps == default.total_timesteps else "extrapolated"
    print(f"  {steps} steps in {wall:.1f} s = {rate:.0f} steps/s")
    print(f"  default budget {default.total_timesteps} steps: "
          f"{default.total_timesteps / rate:.0f} s ({label})")

    print(f"== decision latency, one plate (both axes), {args.decisions} decisions, µs")
    controllers: list[Any] = [ppo, LQRController(plant, decision), PDController(plant, decision)]
    snn = snn_controller(plant, decision)
    if snn is not None:
        controllers.append(snn)
    for c in controllers:
        stats = decision_latency_us(c, plant, decision, args.decisions)
        print(f"  {c.name:8s} p50 {stats['p50']:8.1f}  p99 {stats['p99']:8.1f}  "
              f"max {stats['max']:8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
