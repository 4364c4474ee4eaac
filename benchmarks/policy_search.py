"""Exhaustive search over the per-axis state->action policies on the vector env: prints the best.

Every one of the 2^n_states policies (n_states = 9 or 10) is run on ``--seeds`` plates of one
:class:`~snnctl.envs.BallOnPlateVectorEnv` (one plate per (policy, seed), plate
``p * seeds + i`` is policy ``p`` with seed ``seed0 + i``); both axes of a plate follow the same
policy table. A policy's score is the fraction of the last half of the run that each axis
spends in its target region (|e| <= d_target), averaged over the two axes and the seeds (the
one-axis figure of ``shared/spec/plant.md``, "What a 2-action state policy can reach"); the
both-axes fraction and the fraction of seeds that reach the target (enter and stay
``HOLD_S``, both axes) are printed as well. This is what a learner can at best find.

    python benchmarks/policy_search.py                                # 9 states, defaults
    python benchmarks/policy_search.py --states 10 --set rolling_resistance=0 \\
        --set viscous_friction=0
    python benchmarks/policy_search.py --set turbulence_rate_hz=0.5 --top 5

``--set`` takes any PlantParams / DecisionParams field (the env's keywords). Policies are
printed as one action per state, in state order (0: toward -, 1: toward +).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from gymnasium.utils import seeding
from snn_learning import _parse_value  # noqa: E402  (benchmarks/ is this script's folder)

from snnctl.envs import BallOnPlateVectorEnv
from snnctl.metrics import time_to_target_s
from snnctl.physics import decision as dp

HOLD_S = 1.0
"""Hold time of the time-to-target metric (metrics.md default)."""
INIT_POS_MIN_M = 0.05
"""Random starts in the far regions (|e| >= 0.05 m per axis)."""
MAX_PLATES_PER_CHUNK = 4096
"""Plates simulated at once (bounds memory; the result does not depend on it)."""


def all_policies(n_states: int) -> np.ndarray:
    """(2^n_states, n_states) int64: every binary state->action table, policy p's bits."""
    p = np.arange(2 ** n_states, dtype=np.int64)[:, None]
    return (p >> np.arange(n_states, dtype=np.int64)[None, :]) & 1


def run_policies(policies: np.ndarray, seeds: int, steps: int, seed0: int,
                 env_kwargs: dict) -> dict[str, np.ndarray]:
    """Run each policy (P, n_states) on ``seeds`` plates; per-policy scores over seeds.

    Returns ``axis_hold`` (P,) mean per-axis fraction of the last half in target,
    ``both_hold`` (P,) the same for both axes at once, ``reach`` (P,) fraction of seeds that
    reach the target (both axes, hold ``HOLD_S``) and ``fails`` (P,) mean episodes ended by the
    ball leaving the plate, per seed.
    """
    n_pol = policies.shape[0]
    plates = n_pol * seeds
    axis_hold = np.zeros(plates)
    both_hold = np.zeros(plates)
    reached = np.zeros(plates, dtype=bool)
    fails = np.zeros(plates)
    per_chunk = max(1, MAX_PLATES_PER_CHUNK // seeds) * seeds
    for start in range(0, plates, per_chunk):
        n = min(per_chunk, plates - start)
        env = BallOnPlateVectorEnv(num_envs=n, max_episode_steps=steps,
                                   init_pos_min_m=INIT_POS_MIN_M, **env_kwargs)
        dec, plant = env.decision, env.params
        if policies.shape[1] != dec.n_states:
            raise ValueError(f"policies have {policies.shape[1]} states; the env's decision "
                             f"problem has {dec.n_states}")
        idx = start + np.arange(n)
        table = policies[idx // seeds]                       # (n, n_states)
        plate_seeds = seed0 + (idx % seeds)
        target = np.asarray(plant.target_m)
        obs = reset_with_seeds(env, plate_seeds)
        inside_axis = np.zeros((steps, n, 2), dtype=bool)
        rows = np.arange(n)[:, None]
        for k in range(steps):
            state = dp.discretise(obs[:, :2] - target, obs[:, 2:], dec)
            action = table[rows, state]
            tilt = dp.decode_action(action, state, dec)
            obs, _, term, _, info = env.step(np.clip(tilt / plant.max_tilt_rad, -1.0, 1.0))
            inside_axis[k] = np.abs(info["pos_m"] - target) <= dec.d_target_m
            fails[idx] += term
        half = inside_axis[steps // 2:]
        axis_hold[idx] = half.mean(axis=(0, 2))
        both_hold[idx] = half.all(axis=2).mean(axis=0)
        fs = 1.0 / plant.control_period_s
        t_s = np.arange(steps) * plant.control_period_s
        both = inside_axis.all(axis=2)
        reached[idx] = [time_to_target_s(both[:, j], t_s, HOLD_S, fs) is not None
                        for j in range(n)]
    shape = (n_pol, seeds)
    return {"axis_hold": axis_hold.reshape(shape).mean(axis=1),
            "both_hold": both_hold.reshape(shape).mean(axis=1),
            "reach": reached.reshape(shape).mean(axis=1),
            "fails": fails.reshape(shape).mean(axis=1)}


def reset_with_seeds(env: BallOnPlateVectorEnv, plate_seeds: np.ndarray) -> np.ndarray:
    """Reset every plate, plate j seeded as the single env reset with ``plate_seeds[j]``.

    (``env.reset(seed=s)`` seeds plate j with s + j; the search needs the same seeds for every
    policy, so it hands each plate its generator.) Returns the observations (n, 4).
    """
    env.reset(seed=int(plate_seeds[0]))
    gens = [seeding.np_random(int(s))[0] for s in plate_seeds]
    env.batch.reset(np.arange(env.num_envs), generators=gens)
    return env.batch.observation()


def main(argv: list[str] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=9, choices=dp.STATE_SPACES,
                    help="per-axis state space")
    ap.add_argument("--seeds", type=int, default=8, help="plates (seeds) per policy")
    ap.add_argument("--steps", type=int, default=2500, help="control steps per run")
    ap.add_argument("--seed0", type=int, default=0, help="first seed")
    ap.add_argument("--top", type=int, default=10, help="how many best policies to print")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a PlantParams / DecisionParams field (repeatable)")
    args = ap.parse_args(argv)
    env_kwargs = {"state_space": args.states}
    for item in args.set:
        key, _, val = item.partition("=")
        env_kwargs[key] = _parse_value(val)
    policies = all_policies(args.states)
    t0 = time.perf_counter()
    res = run_policies(policies, args.seeds, args.steps, args.seed0, env_kwargs)
    wall = time.perf_counter() - t0
    order = np.argsort(-res["axis_hold"], kind="stable")
    correct = dp.correct_action(np.arange(args.states), dp.DecisionParams(state_space=args.states))
    corr_id = int((correct << np.arange(args.states)).sum())
    print(f"{len(policies)} policies x {args.seeds} seeds x {args.steps} steps, "
          f"env {env_kwargs}, {wall:.1f} s")
    print(f"{'rank':>4} {'policy':<12} {'axis hold':>9} {'both hold':>9} {'reach':>6} "
          f"{'fails':>6}")
    for rank, p in enumerate(order[:args.top]):
        print(f"{rank + 1:>4} {''.join(map(str, policies[p])):<12} {res['axis_hold'][p]:>9.3f} "
              f"{res['both_hold'][p]:>9.3f} {res['reach'][p]:>6.2f} {res['fails'][p]:>6.2f}")
    rank = int(np.flatnonzero(order == corr_id)[0]) + 1
    print(f"correct_action {''.join(map(str, correct)):<12} {res['axis_hold'][corr_id]:>9.3f} "
          f"{res['both_hold'][corr_id]:>9.3f} {res['reach'][corr_id]:>6.2f} "
          f"{res['fails'][corr_id]:>6.2f}  (rank {rank})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
