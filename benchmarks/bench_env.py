"""Simulator throughput, memory and observer accuracy (prints figures, never asserts).

    python benchmarks/bench_env.py [--steps N] [--repeats R]

Every rate is printed for the compiled plate (the numba kernels) and, in the same process, for
the reference path (the same envs on the kernels' NumPy twins, ``compiled.numpy_twins``), with
their ratio; each is the best of R interleaved runs (this machine's speed drifts).

* single env: ``gymnasium.make("snnctl/BallOnPlate-v0")`` (its wrappers included) and the raw
  env, stepped with random actions drawn from the action space beforehand, resets included;
* vector env at N = 1, 64, 1024, 4096 plates, policy excluded: the actions come from the
  reference region policy closed loop, but only ``step`` is timed; and at 4096 plates with
  random actions (plates fail and reset all the time);
* the peak resident memory and each observer's RMS velocity error at the default noise.
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import snnctl  # noqa: F401  (registers the env)
from snnctl.controllers.region_policy import RegionPolicyController
from snnctl.envs import ENV_ID, BallOnPlateEnv, BallOnPlateVectorEnv
from snnctl.physics.batch import BATCH_GROUP, THREADED_GROUP
from snnctl.physics.compiled import kernels_ready, numpy_twins

VECTOR_SIZES = (1, 64, 1024, 4096)
PLATE_STEPS_PER_RUN = 400_000
"""Runs of the vector env take about this many plate-steps..."""
MAX_STEPS_PER_RUN = 4000
"""... in at most this many steps (the same steps for the kernels and the twins)."""
RANDOM_STEPS = 60
"""Steps of the random-action run at 4096 plates."""


def single_env_rate(make_env: Callable[[], gym.Env], steps: int) -> float:
    """Steps/s of ``steps`` random actions (drawn before the clock starts), resets included."""
    env = make_env()
    env.action_space.seed(0)
    actions = np.array([env.action_space.sample() for _ in range(steps)])
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def vector_rate(n: int, steps: int, policy: bool) -> float:
    """Plate-steps/s of ``venv.step`` alone: the region policy's actions (computed off the
    clock) or random actions in [-1, 1]."""
    venv = BallOnPlateVectorEnv(num_envs=n)
    ctrl = RegionPolicyController(venv.params, venv.decision)
    rng = np.random.default_rng(0)
    obs, _ = venv.reset(seed=0)
    elapsed = 0.0
    for _ in range(steps):
        a = ctrl.predict(obs) if policy else rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        t0 = time.perf_counter()
        obs, *_ = venv.step(a)
        elapsed += time.perf_counter() - t0
    return n * steps / elapsed


def compare(label: str, unit: str, repeats: int, run: Callable[[], float]) -> None:
    """Print ``run()`` on the kernels against ``run()`` on the twins, best of ``repeats``."""
    fast = ref = 0.0
    for _ in range(repeats):  # interleaved, so that a slow spell hits both
        fast = max(fast, run())
        with numpy_twins():
            ref = max(ref, run())
    print(f"{label:44s} {fast:12,.0f} {unit}  (NumPy twins {ref:11,.0f}, ratio {fast / ref:5.1f})")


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
    parser.add_argument("--steps", type=int, default=3000, help="single-env steps per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per figure (best kept)")
    args = parser.parse_args()
    t0 = time.perf_counter()
    if not (kernels_ready(BATCH_GROUP) and kernels_ready(THREADED_GROUP)):
        print("numba cannot run here: both columns are the NumPy twins")
    print(f"kernels ready (compiled or loaded from numba's cache) in "
          f"{time.perf_counter() - t0:.1f} s; load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores")
    steps = args.steps

    def single(make: Callable[[], gym.Env]) -> Callable[[], float]:
        return lambda: single_env_rate(make, steps)

    compare("single env, gymnasium.make, random actions", "steps/s", args.repeats,
            single(lambda: gym.make(ENV_ID)))
    compare("single env, raw BallOnPlateEnv", "steps/s", args.repeats, single(BallOnPlateEnv))
    for n in VECTOR_SIZES:
        runs = min(MAX_STEPS_PER_RUN, max(20, PLATE_STEPS_PER_RUN // n))
        compare(f"vector env N={n:4d}, policy excluded", "plate-steps/s", args.repeats,
                lambda n=n, runs=runs: vector_rate(n, runs, policy=True))
    compare("vector env N=4096, random actions", "plate-steps/s", args.repeats,
            lambda: vector_rate(4096, RANDOM_STEPS, policy=False))
    print(f"load average {os.getloadavg()[0]:.1f}")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory: {peak_mb:.0f} MB")
    for obs in ("kalman", "lowpass"):
        print(f"observer {obs:8s}: RMS velocity error {1e3 * observer_error(obs):.2f} mm/s "
              f"(default 0.5 mm position noise)")


if __name__ == "__main__":
    main()
