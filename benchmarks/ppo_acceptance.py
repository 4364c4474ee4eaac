"""PPO acceptance: train with the default budget, evaluate over 5 seeds.

Trains :func:`snnctl.baselines.ppo.train_ppo` with the default :class:`PPOConfig` (or loads a saved
model with ``--load``), then rolls out one 5000-step deterministic episode per evaluation seed
on the unmodified default env (``BallOnPlateVectorEnv``, plate i seeded ``seed_base + i``,
the same as a single env reset with that seed) and prints, per seed and as the median, the
fraction of the last half of the episode with the ball inside the target region
(``info["in_target"]``: both axes within ``d_target_m``; a ball that left the plate counts as
outside for the rest of the episode). Acceptance: median >= 0.90.

    python benchmarks/ppo_acceptance.py [--run-dir runs/ppo_acceptance] [--load MODEL.zip]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from snnctl.common.io import atomic_write_json
from snnctl.envs import BallOnPlateVectorEnv, DecisionParams, PlantParams

EPISODE_STEPS = 5000
"""Evaluation episode length (control periods)."""
N_SEEDS = 5
"""Evaluation seeds."""
SEED_BASE = 1000
"""First evaluation seed (distinct from the training seed 42 and its plates 42..49)."""
ACCEPT_FRACTION = 0.90
"""Acceptance threshold on the median fraction of the last half in target."""


def rollout_in_target(controller, plant: PlantParams, decision: DecisionParams,
                      seeds: Sequence[int], steps: int = EPISODE_STEPS,
                      init_pos_m: np.ndarray | None = None):
    """Run ``controller`` on ``len(seeds)`` plates at once (consecutive seeds).

    Returns ``(in_target (S, steps) bool, pos_m (S, steps, 2), failed (S,) bool)``; after a
    failure a plate counts as out of target.
    """
    seeds = list(seeds)
    if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise ValueError(f"seeds={seeds!r} must be consecutive integers")
    env = BallOnPlateVectorEnv(num_envs=len(seeds), max_episode_steps=None, params=plant,
                               decision=decision)
    options = None if init_pos_m is None else {"init_pos_m": np.asarray(init_pos_m)}
    obs, info = env.reset(seed=seeds[0], options=options)
    controller.reset(batch=len(seeds), seed=seeds[0])
    in_target = np.zeros((len(seeds), steps), dtype=bool)
    pos = np.zeros((len(seeds), steps, 2))
    dead = np.zeros(len(seeds), dtype=bool)
    for k in range(steps):
        action = controller.predict(obs)
        obs, _, term, _, info = env.step(action)
        controller.observe(obs, info["axis_reward"], info, term)
        dead |= term
        in_target[:, k] = info["in_target"] & ~dead
        pos[:, k] = info["pos_m"]
    return in_target, pos, dead


def main(argv: Sequence[str] | None = None) -> int:
    from snnctl.baselines.ppo import PPOConfig, PPOController, train_ppo
    from snnctl.baselines.ppo_config import MODEL_FILE

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", type=Path, default=Path("runs/ppo_acceptance"))
    ap.add_argument("--load", type=Path, default=None, help="evaluate a saved model instead")
    ap.add_argument("--total-timesteps", type=int, default=None,
                    help="override the default training budget")
    ap.add_argument("--reward", default=None, help="override PPOConfig.reward")
    ap.add_argument("--progress-bar", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    plant, decision = PlantParams(), DecisionParams()
    config = PPOConfig()
    if args.total_timesteps is not None:
        config = config.replace(total_timesteps=args.total_timesteps)
    if args.reward is not None:
        config = config.replace(reward=args.reward)
    train_s = None
    if args.load is None:
        t0 = time.perf_counter()
        controller = train_ppo(plant, decision, config, args.run_dir, args.progress_bar)
        train_s = time.perf_counter() - t0
        print(f"trained {config.total_timesteps} steps in {train_s:.1f} s "
              f"({config.total_timesteps / train_s:.0f} steps/s); model "
              f"{args.run_dir / MODEL_FILE}")
        curve = controller.training_curve
        for ts, err_mm, frac in curve[::max(1, len(curve) // 10)]:
            print(f"  train t={ts:8d}  pos_error={err_mm:6.2f} mm  in_target={frac:.3f}")
        controller = PPOController.load(args.run_dir / MODEL_FILE)
    else:
        controller = PPOController.load(args.load, config=config)  # config: an older zip
    seeds = list(range(SEED_BASE, SEED_BASE + N_SEEDS))
    in_target, pos, failed = rollout_in_target(controller, plant, decision, seeds)
    frac = in_target[:, EPISODE_STEPS // 2:].mean(axis=1)
    err = pos[:, EPISODE_STEPS // 2:] - np.asarray(plant.target_m)
    std_mm = 1000.0 * err.std(axis=1)
    for s, f, sd, dead in zip(seeds, frac, std_mm, failed):
        print(f"seed {s}: in target {f:.3f} of the last half; error std x {sd[0]:.2f} mm, "
              f"y {sd[1]:.2f} mm; failed={bool(dead)}")
    median = float(np.median(frac))
    ok = median >= ACCEPT_FRACTION
    print(f"median fraction in target (last half): {median:.3f}  "
          f"(acceptance >= {ACCEPT_FRACTION}: {'PASS' if ok else 'FAIL'})")
    if args.load is None:
        atomic_write_json(args.run_dir / "acceptance.json", {
            "config": dataclasses.asdict(config),
            "train_wall_s": train_s, "seeds": seeds, "fraction_in_target": frac.tolist(),
            "error_std_mm": std_mm.tolist(), "failed": failed.tolist(), "median": median,
            "pass": ok})
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
