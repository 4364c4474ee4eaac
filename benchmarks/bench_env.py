"""Simulator throughput, memory and observer accuracy (prints figures, never asserts).

    python benchmarks/bench_env.py [--steps N]

Prints single-env steps/s (raw env and through ``gymnasium.make``'s wrappers), vector-env
plate-steps/s at N = 1, 64, 1024, 4096 with the default 20 physics sub-steps per control step,
the peak resident memory, and each observer's RMS velocity error at the default noise. The
reference run in the same process is one numpy elementwise pass over the same arrays, so the
ratio shows how far the step is from the cost of touching the data once per sub-step.
"""

from __future__ import annotations

import argparse
import resource
import time

import gymnasium as gym
import numpy as np

import snnctl  # noqa: F401
from snnctl.controllers import RegionPolicyController
from snnctl.envs import ENV_ID, BallOnPlateEnv, BallOnPlateVectorEnv


def single_env_rate(env, steps: int) -> float:
    ctrl = RegionPolicyController(env.unwrapped.params, env.unwrapped.decision)
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(ctrl.predict(obs)[0].astype(np.float32))
        if term or trunc:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - t0)


def vector_rate(n: int, steps: int) -> float:
    venv = BallOnPlateVectorEnv(num_envs=n)
    ctrl = RegionPolicyController(venv.params, venv.decision)
    obs, _ = venv.reset(seed=0)
    actions = [ctrl.predict(obs)]
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, *_ = venv.step(actions[-1])
        actions.append(ctrl.predict(obs))
    elapsed = time.perf_counter() - t0
    return n * steps / elapsed


def reference_pass_rate(n: int, steps: int, substeps: int) -> float:
    """Plate-steps/s of one fused multiply-add per sub-step over (n, 2) arrays."""
    x = np.zeros((n, 2))
    v = np.ones((n, 2))
    t0 = time.perf_counter()
    for _ in range(steps * substeps):
        x = x + v * 1e-3
    return n * steps / (time.perf_counter() - t0)


def observer_error(observer: str, plates: int = 16, steps: int = 2000) -> float:
    venv = BallOnPlateVectorEnv(num_envs=plates, observer=observer, init_pos_min_m=0.05)
    ctrl = RegionPolicyController(venv.params, venv.decision)
    obs, info = venv.reset(seed=0)
    err = []
    for k in range(steps):
        obs, _, _, _, info = venv.step(ctrl.predict(obs))
        if k >= 50:
            err.append(obs[:, 2:] - info["vel_m_s"])
    return float(np.sqrt(np.mean(np.square(err))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="single-env steps to time")
    args = parser.parse_args()
    print(f"single env (raw):            {single_env_rate(BallOnPlateEnv(), args.steps):10.0f} steps/s")
    print(f"single env (gymnasium.make): {single_env_rate(gym.make(ENV_ID), args.steps):10.0f} steps/s")
    substeps = BallOnPlateEnv().params.substeps
    for n in (1, 64, 1024, 4096):
        steps = max(20, int(200_000 / n) // 10)
        rate = vector_rate(n, steps)
        ref = reference_pass_rate(n, steps, substeps)
        print(f"vector env N={n:5d}: {rate:12.0f} plate-steps/s  "
              f"(reference pass {ref:12.0f}, ratio {rate / ref:5.2f})")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory: {peak_mb:.0f} MB")
    for obs in ("kalman", "lowpass"):
        print(f"observer {obs:8s}: RMS velocity error {1e3 * observer_error(obs):.2f} mm/s "
              f"(default 0.5 mm position noise)")


if __name__ == "__main__":
    main()
