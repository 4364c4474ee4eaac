"""Learning figures of the BDM-SNN: prints them.

Each seed is one plate of a vector env (plate i of a run with seed s is the single env reset
with seed s + i) with its own two networks.

* ``--task paper``: learning online from fresh weights for ``--steps`` steps with
  random starts in the far regions (``init_pos_min_m=0.05``). Per condition and rule: the
  fraction of seeds that reach the target (time to target as in ``shared/spec/metrics.md``:
  inside the target and staying for ``hold_s``) and the median / quartiles over seeds of the
  time in target over the last half of the run.
* ``--task robust`` (``conf/task/robust.yaml``): the recipe of
  ``+experiment=train_robust`` — ``--train`` steps (100,000) in ``--episode``-step episodes
  (250) on the condition's plate — then an evaluation of ``--steps`` (5000) steps, learning
  on (``--frozen``: off), on env seeds no training saw; LQR runs on the same evaluation seeds.
  Printed per condition: the mean over seeds of the error std (last half, both axes), its
  ratio to LQR's, the median time in target, falls per run, the fraction of seeds without a
  fall and the fraction that reach the target. ``--train 0``: online from fresh weights.

    python benchmarks/snn_learning.py                 # paper: 100 seeds x 5000 steps
    python benchmarks/snn_learning.py --seeds 10 --steps 2000 --conditions default
    python benchmarks/snn_learning.py --task robust --seeds 32 --conditions turbulence
    python benchmarks/snn_learning.py --task robust --train 0 --conditions turbulence
    python benchmarks/snn_learning.py --set learning_rate=0.05 --set explore_std=0.2

``--set`` overrides BDMSNNConfig fields, ``--env`` env keywords (PlantParams /
DecisionParams fields). ``correct/state`` is a diagnostic: per state, the fraction of the
networks whose larger D1 weight picks :func:`~snnctl.physics.decision.correct_action` (the
learner never sees it).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from copy import deepcopy

import numpy as np
import torch

from snnctl.baselines.classical import LQRController
from snnctl.cli.schemas import preset
from snnctl.common.io import atomic_write_json
from snnctl.controllers.bdm_snn import BDMSNNController
from snnctl.envs import BallOnPlateVectorEnv
from snnctl.envs.ball_on_plate import make_params
from snnctl.metrics import (
    REFLEX_GRACE_STEPS,
    in_target_mask,
    time_in_target_frac,
    time_to_target_s,
)
from snnctl.physics.decision import correct_action
from snnctl.snn import BDMSNNConfig

HOLD_S = 1.0
"""Hold time of the time-to-target metric (metrics.md default)."""
INIT_POS_MIN_M = 0.05
"""Random starts in the far regions (|e| >= 0.05 m per axis)."""

D1_PROJECTION = "DLPFC_StrD1"
"""Name of the plastic Go projection in :meth:`BDMSNN.weights`."""

CONDITIONS: dict[str, dict] = {
    "default": dict(env={}, snn={}),
    "turbulence": dict(env=dict(turbulence_rate_hz=0.5, turbulence_std_m_s=0.05), snn={}),
    "frictionless10": dict(env=dict(rolling_resistance=0.0, viscous_friction=0.0,
                                    observer="kalman"), snn=dict(state_space=10)),
    "frictionless9": dict(env=dict(rolling_resistance=0.0, viscous_friction=0.0,
                                   observer="kalman"), snn=dict(state_space=9)),
    "frictionless": dict(env=dict(rolling_resistance=0.0, viscous_friction=0.0), snn={}),
    "beam": dict(env=dict(axes=1), snn={}),
}


def _parse_value(text: str):
    if text.startswith("[") and text.endswith("]"):
        return tuple(_parse_value(t.strip()) for t in text[1:-1].split(",") if t.strip())
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    if text in ("true", "false", "True", "False"):
        return text.lower() == "true"
    return text


def greedy_policy(ctl: BDMSNNController) -> np.ndarray:
    """(B, 2, ns) action of each state with the larger DLPFC->StrD1 weight (ties: 0).

    A diagnostic of what was learned (D1 dominates the choice); the learner never sees it.
    """
    w = ctl.network.weights()[D1_PROJECTION].detach().double().numpy()
    return (w[..., 1] > w[..., 0]).astype(np.int64).reshape(-1, ctl.n_networks, w.shape[1])


def run_condition(cond: str, rule: str, seeds: int, steps: int, seed0: int,
                  overrides: dict, env_overrides: dict = None) -> dict:
    """Learn on ``seeds`` plates at once; returns the figures and the settings.

    ``overrides`` replace BDMSNNConfig fields, ``env_overrides`` env keywords (PlantParams /
    DecisionParams fields) on top of the condition's.
    """
    spec = CONDITIONS[cond]
    env_kw = dict(spec["env"], **(env_overrides or {}))
    env = BallOnPlateVectorEnv(num_envs=seeds, max_episode_steps=steps,
                               init_pos_min_m=INIT_POS_MIN_M, **env_kw)
    cfg = BDMSNNConfig().replace(rule=rule, **spec["snn"], **overrides)
    ctl = BDMSNNController(env.params, env.decision, cfg, seed=seed0)
    ctl.reset(seeds)
    obs, info = env.reset(seed=seed0)
    target = np.asarray(env.params.target_m)
    inside = np.zeros((steps, seeds), dtype=bool)
    t_s = np.arange(steps) * env.params.control_period_s
    silent = 0
    dec_steps = 0.0
    t0 = time.perf_counter()
    for k in range(steps):
        action = ctl.predict(obs)
        silent += int(ctl.silent_decisions().sum())
        dec_steps += float(ctl.last_decision_steps().mean())
        obs, _, term, trunc, info = env.step(action)
        ctl.observe(obs, info["axis_reward"], info, term)
        inside[k] = in_target_mask(info["pos_m"] - target, ctl.decision.d_target_m)
    wall = time.perf_counter() - t0
    fs = 1.0 / env.params.control_period_s
    reach = [time_to_target_s(inside[:, i], t_s, HOLD_S, fs) for i in range(seeds)]
    hold = np.array([time_in_target_frac(inside[steps // 2:, i]) for i in range(seeds)])
    reached = np.array([r is not None for r in reach])
    states = np.arange(ctl.decision.n_states)
    agree = (greedy_policy(ctl) == correct_action(states, ctl.decision)).mean(axis=(0, 1))
    return {
        "condition": cond, "rule": rule, "seeds": seeds, "steps": steps, "seed0": seed0,
        "reach_frac": float(reached.mean()),
        "median_time_to_target_s": (float(np.median([r for r in reach if r is not None]))
                                    if reached.any() else None),
        "hold_median": float(np.median(hold)),
        "hold_q25": float(np.quantile(hold, 0.25)), "hold_q75": float(np.quantile(hold, 0.75)),
        "silent_decisions": silent, "mean_network_steps": dec_steps / steps,
        "correct_by_state": [round(float(a), 3) for a in agree],
        "wall_s": wall, "env": env_kw, "config": dataclasses.asdict(cfg),
        "decision": dataclasses.asdict(ctl.decision),
    }


EVAL_SEED_OFFSET = 1_000_000
"""Evaluation env seeds are the training seeds plus this (no training episode saw them)."""


def _errors(ctl, env, steps: int, seed: int):
    """(steps, B, 2) true position errors, (B,) falls and (steps, B, N) reflex overrides
    (None without a reflex) of a closed loop of ``ctl`` on ``env`` from
    ``env.reset(seed)``. ``observe()`` is called on every step whether the controller learns
    or not (its own ``learn`` flag decides): a BDM-SNN counts the steps of its holds there,
    and without it would never decide again."""
    target = np.asarray(env.params.target_m)
    obs, info = env.reset(seed=seed)
    err = np.zeros((steps, env.num_envs, 2))
    falls = np.zeros(env.num_envs)
    over = None
    for k in range(steps):
        obs, _, term, _, info = env.step(ctl.predict(obs))
        record = ctl.last_step() if hasattr(ctl, "last_step") else {}
        if "reflex" in record:
            if over is None:
                over = np.zeros((steps, env.num_envs, record["reflex"].shape[1]), dtype=bool)
            over[k] = record["reflex"]
        ctl.observe(obs, info["axis_reward"], info, term)
        err[k] = info["pos_m"] - target
        falls += term
    return err, falls, over


EVAL_MODES = ("frozen", "learning")
"""How an evaluation runs the trained networks: weights fixed and no exploration
(``learn=false``), or learning on (as the learning curves evaluate)."""


def _closed_loop(ctl, env, obs, steps: int):
    """Continue the closed loop of ``ctl`` on ``env`` from ``obs`` for ``steps`` steps (no
    reset); returns the last observation."""
    for _ in range(steps):
        obs, _, term, _, info = env.step(ctl.predict(obs))
        ctl.observe(obs, info["axis_reward"], info, term)
    return obs


def _evaluation(ctl, ev, steps: int, seed: int, lqr_sigma: np.ndarray) -> dict:
    """The figures of one evaluation of ``ctl`` on ``ev`` from ``ev.reset(seed)``."""
    t0 = time.perf_counter()
    err, falls, over = _errors(ctl, ev, steps, seed)
    half = slice(steps // 2, None)
    fs = 1.0 / ev.params.control_period_s
    t_s = np.arange(steps) / fs
    inside = np.all(np.abs(err) <= ev.decision.d_target_m, axis=2)
    reach = np.array([time_to_target_s(inside[:, i], t_s, HOLD_S, fs) is not None
                      for i in range(ev.num_envs)])
    std = err[half].std(axis=0)
    sigma = std.mean(axis=1)
    hold = inside[half].mean(axis=0)
    rms = np.sqrt((err[half] ** 2).sum(axis=2).mean(axis=0))
    return {
        "sigma_mm": float(sigma.mean() * 1e3), "sigma_x_mm": float(std[:, 0].mean() * 1e3),
        "sigma_y_mm": float(std[:, 1].mean() * 1e3), "sigma_by_seed_mm": (sigma * 1e3).tolist(),
        "rms_radial_mm": float(rms.mean() * 1e3),
        "lqr_sigma_mm": float(lqr_sigma.mean() * 1e3),
        "sigma_ratio": float(sigma.mean() / lqr_sigma.mean()),
        "in_target_median": float(np.median(hold)), "in_target_mean": float(hold.mean()),
        "falls_per_run": float(falls.mean()), "falls_median": float(np.median(falls)),
        "no_fall_frac": float((falls == 0).mean()), "reach_frac": float(reach.mean()),
        "falls_by_seed": falls.tolist(),
        "reflex_overrides": None if over is None else over.sum(axis=(0, 2)).tolist(),
        "reflex_override_frac": (None if over is None
                                 else over[REFLEX_GRACE_STEPS:].mean(axis=(0, 2)).tolist()),
        "eval_wall_s": time.perf_counter() - t0,
    }


def run_trained(cond: str, rule: str, seeds: int, budgets: list[int], episode: int, steps: int,
                seed0: int, overrides: dict, env_overrides: dict, modes: tuple[str, ...],
                task_name: str = "robust", report=None) -> list[dict]:
    """A task's training recipe on ``seeds`` plates (one network pair each): train in
    ``episode``-step episodes, and at every budget of ``budgets`` (training steps per seed,
    increasing) evaluate a copy of the controller on env seeds no training saw, in each of
    ``modes``, beside LQR on the same seeds. ``report`` (optional) is called with each
    result as it comes."""
    spec = CONDITIONS[cond]
    env_kw = dict(spec["env"], **(env_overrides or {}))
    task = preset("task", task_name)
    cfg = BDMSNNConfig().replace(rule=rule, **overrides)
    env = BallOnPlateVectorEnv(num_envs=seeds, max_episode_steps=episode, decision=task,
                               **env_kw)
    ctl = BDMSNNController(env.params, env.decision, cfg, seed=seed0)
    ctl.reset(seeds)
    ev = BallOnPlateVectorEnv(num_envs=seeds, max_episode_steps=None, decision=task, **env_kw)
    lqr = LQRController(ev.params, ev.decision)
    lqr.reset(seeds)
    lqr_err, _, _ = _errors(lqr, ev, steps, seed0 + EVAL_SEED_OFFSET)
    lqr_sigma = lqr_err[steps // 2:].std(axis=0).mean(axis=1)
    obs, _ = env.reset(seed=seed0)
    done, t_train, out = 0, 0.0, []
    states = np.arange(ev.decision.n_states)
    for budget in budgets:
        t0 = time.perf_counter()
        obs = _closed_loop(ctl, env, obs, budget - done)
        done, t_train = budget, t_train + time.perf_counter() - t0
        agree = ((greedy_policy(ctl) == correct_action(states, ev.decision)).mean(axis=(0, 1))
                 if ev.decision.n_actions == 2 else np.full(len(states), np.nan))
        for mode in modes:
            c = deepcopy(ctl)
            c.set_learning(mode == "learning")
            c.reset(seeds)
            r = {"task": task_name, "condition": cond, "rule": rule, "seeds": seeds,
                 "train": budget, "episode": episode, "steps": steps, "seed0": seed0,
                 "mode": mode, "train_wall_s": t_train,
                 **_evaluation(c, ev, steps, seed0 + EVAL_SEED_OFFSET, lqr_sigma),
                 "correct_by_state": [round(float(a), 3) for a in agree], "env": env_kw,
                 "config": dataclasses.asdict(cfg),
                 "decision": dataclasses.asdict(ev.decision)}
            out.append(r)
            if report is not None:
                report(r)
    return out


def main(argv: list[str] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=100, help="plates (seeds) per condition")
    ap.add_argument("--steps", type=int, default=5000, help="control steps per run")
    ap.add_argument("--seed0", type=int, default=0, help="first seed")
    ap.add_argument("--conditions", default=",".join(CONDITIONS),
                    help=f"comma-separated subset of {list(CONDITIONS)}")
    ap.add_argument("--rules", default="snnctl,braincog", help="comma-separated rules")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a BDMSNNConfig field (repeatable)")
    ap.add_argument("--env", action="append", default=[], metavar="FIELD=VALUE",
                    help="override an env keyword: PlantParams / DecisionParams field "
                         "(repeatable; on top of the condition's)")
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    ap.add_argument("--task", default="paper",
                    help="paper (online from fresh weights), or a task of conf/task/ with its "
                         "training recipe (robust, ...)")
    ap.add_argument("--train", default="100000",
                    help="trained tasks: training steps per seed before an evaluation; several "
                         "comma-separated, increasing: one training, evaluated at each (0: none)")
    ap.add_argument("--episode", type=int, default=250,
                    help="trained tasks: training episode steps")
    ap.add_argument("--modes", default="learning",
                    help=f"trained tasks: comma-separated evaluation modes of {list(EVAL_MODES)}")
    ap.add_argument("--frozen", action="store_true",
                    help="trained tasks: evaluate frozen only (--modes frozen)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    overrides = {}
    for item in args.set:
        key, _, val = item.partition("=")
        if key not in BDMSNNConfig.__dataclass_fields__:
            ap.error(f"--set {item!r}: unknown BDMSNNConfig field {key!r}")
        overrides[key] = _parse_value(val)
    env_overrides = {}
    for item in args.env:
        key, _, val = item.partition("=")
        env_overrides[key] = _parse_value(val)
    try:
        make_params(env_overrides,
                    decision=None if args.task == "paper" else preset("task", args.task))
    except ValueError as exc:
        ap.error(f"--env: {exc}")
    results = []
    if args.task != "paper":
        print(f"{'condition':<15} {'rule':<9} {'seeds':>5} {'train':>7} {'mode':<8} "
              f"{'sigma mm':>8} {'sx':>5} {'sy':>5} {'RMS mm':>6} {'LQR mm':>6} {'ratio':>5} "
              f"{'in tgt':>6} {'mean':>5} {'falls':>5} {'no fall':>7} {'reach':>5} "
              f"{'train s':>7}", flush=True)

        def show(r: dict) -> None:
            print(f"{r['condition']:<15} {r['rule']:<9} {r['seeds']:>5} {r['train']:>7} "
                  f"{r['mode']:<8} {r['sigma_mm']:>8.2f} {r['sigma_x_mm']:>5.2f} "
                  f"{r['sigma_y_mm']:>5.2f} {r['rms_radial_mm']:>6.2f} "
                  f"{r['lqr_sigma_mm']:>6.2f} {r['sigma_ratio']:>5.2f} "
                  f"{r['in_target_median']:>6.3f} {r['in_target_mean']:>5.3f} "
                  f"{r['falls_per_run']:>5.2f} {r['no_fall_frac']:>7.2f} "
                  f"{r['reach_frac']:>5.2f} {r['train_wall_s']:>7.0f}  falls median "
                  f"{r['falls_median']:g} max {max(r['falls_by_seed']):g}"
                  + ("" if r["reflex_override_frac"] is None else
                     f"  reflex after {REFLEX_GRACE_STEPS}: median "
                     f"{np.median(r['reflex_override_frac']):.4f} max "
                     f"{max(r['reflex_override_frac']):.4f}")
                  + f"  correct/state {r['correct_by_state']}", flush=True)

        budgets = [int(b) for b in args.train.split(",")]
        if any(b < 0 for b in budgets) or budgets != sorted(budgets):
            ap.error(f"--train {args.train!r}: budgets must be increasing and >= 0")
        modes = ("frozen",) if args.frozen else tuple(args.modes.split(","))
        if not set(modes) <= set(EVAL_MODES):
            ap.error(f"--modes {args.modes!r}: allowed {list(EVAL_MODES)}")
        for cond in args.conditions.split(","):
            if cond not in CONDITIONS:
                ap.error(f"unknown condition {cond!r}; allowed: {list(CONDITIONS)}")
            for rule in args.rules.split(","):
                results += run_trained(cond, rule, args.seeds, budgets, args.episode,
                                       args.steps, args.seed0, overrides, env_overrides, modes,
                                       task_name=args.task, report=show)
        if args.out:
            atomic_write_json(args.out, {"overrides": overrides, "results": results})
        return 0
    print(f"{'condition':<15} {'rule':<9} {'seeds':>5} {'steps':>5} {'reach':>6} "
          f"{'hold med':>8} {'q25':>6} {'q75':>6} {'net steps':>9} {'silent':>6} {'wall s':>7}")
    for cond in args.conditions.split(","):
        if cond not in CONDITIONS:
            ap.error(f"unknown condition {cond!r}; allowed: {list(CONDITIONS)}")
        for rule in args.rules.split(","):
            res = run_condition(cond, rule, args.seeds, args.steps, args.seed0, overrides,
                                env_overrides)
            results.append(res)
            print(f"{cond:<15} {rule:<9} {res['seeds']:>5} {res['steps']:>5} "
                  f"{res['reach_frac']:>6.2f} {res['hold_median']:>8.3f} {res['hold_q25']:>6.3f} "
                  f"{res['hold_q75']:>6.3f} {res['mean_network_steps']:>9.2f} "
                  f"{res['silent_decisions']:>6d} {res['wall_s']:>7.1f}  correct/state "
                  f"{res['correct_by_state']}", flush=True)
    if args.out:
        atomic_write_json(args.out, {"overrides": overrides, "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
