"""How much a per-state learner can learn from the reward in one run: prints it per state.

The BDM-SNN is asked to learn, online in one 5000-step run, a state->action policy good
enough to reach the target under turbulence and to hold it on a frictionless plate. This
script measures the learning signal any per-state learner gets from the shaped reward, to
tell a weak learner from a weak signal.

The reference policy (:func:`~snnctl.physics.decision.correct_action`, a diagnostic; no learner
uses it) runs on ``--plates`` plates, with the action of each *sojourn* (the steps the
discretised state stays the same) replaced by a random one with probability
``--explore``. For every sojourn in state s the semi-MDP TD target is recorded,

    y = sum_{j<k} (1-g) g^j r_j + g^k V(s')        (k steps in s, then s'; 0 at a failure)

with V(s) the mean return from the sojourns' starts (discount g per step). Per state it
prints the mean y after the correct and after the other action, their difference d, the
pooled standard deviation sd, d/sd, the sojourns a network (one axis of one plate) sees in
``--run-steps`` steps, and P(ideal) = Phi(d/sd * sqrt(n)/2): the probability that a learner
which compares the two actions' sample means over those n sojourns (n/2 each) picks the
correct one. The product over the non-target states estimates how often such a learner gets
the whole table right.

``--task robust`` (``conf/task/robust.yaml``) measures the same for the robust
task: a sojourn is then a decision, held for ``hold_steps`` steps; states are the task's
encoding (the Smith-predicted sliding variable) and rewards its potential-based reward.

    python benchmarks/credit_snr.py                            # all conditions
    python benchmarks/credit_snr.py --conditions turbulence --plates 400
    python benchmarks/credit_snr.py --task robust --conditions turbulence,frictionless
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.stats import norm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy_search import INIT_POS_MIN_M, reset_with_seeds  # noqa: E402
from snn_learning import _parse_value  # noqa: E402

from snnctl.cli.schemas import preset  # noqa: E402
from snnctl.envs import BallOnPlateVectorEnv  # noqa: E402
from snnctl.metrics import in_target_mask, time_in_target_frac, time_to_target_s  # noqa: E402
from snnctl.physics import decision as dp  # noqa: E402
from snnctl.tasks.plate import PlateTask  # noqa: E402

HOLD_S = 1.0
"""Hold time of the time-to-target metric (as in benchmarks/snn_learning.py)."""

CONDITIONS: dict[str, dict] = {
    "default": dict(state_space=9),
    "turbulence": dict(state_space=9, turbulence_rate_hz=0.5, turbulence_std_m_s=0.05),
    "frictionless10": dict(state_space=10, rolling_resistance=0.0, viscous_friction=0.0,
                           observer="kalman"),
    "frictionless": dict(rolling_resistance=0.0, viscous_friction=0.0),
}
"""The conditions of benchmarks/snn_learning.py (env keywords)."""


def sojourn_targets(kw: dict, plates: int, steps: int, explore: float, discount: float,
                    seed: int, task: str = "paper") -> dict[str, np.ndarray]:
    """Run the reference policy with per-sojourn random actions; per-sojourn TD targets.

    ``task="paper"``: a sojourn is a stay in one discretised state; ``"robust"``: a decision
    of the robust task, held ``hold_steps`` steps (states and rewards the task's).
    Returns arrays over sojourns: ``state``, ``correct`` (the action was the reference's),
    ``y`` (the TD target) and the number of (plate, axis) ``networks`` and ``steps``."""
    decision = preset("task", "robust") if task == "robust" else None
    env = BallOnPlateVectorEnv(num_envs=plates, max_episode_steps=steps,
                               init_pos_min_m=INIT_POS_MIN_M, decision=decision, **kw)
    dec, plant = env.decision, env.params
    ref = dp.correct_action(np.arange(dec.n_states), dec)
    rng = np.random.default_rng(seed)
    obs = reset_with_seeds(env, seed + np.arange(plates))
    coder = PlateTask(plant, dec)
    coder.reset(plates)
    held_s = np.full((plates, 2), -1)
    held_a = np.zeros((plates, 2), dtype=np.int64)
    S = np.zeros((steps, plates, 2), dtype=np.int64)
    A = np.zeros_like(S)
    R = np.zeros((steps, plates, 2))
    fail = np.zeros((steps, plates), dtype=bool)
    new = np.zeros((steps, plates, 2), dtype=bool)
    phi_prev = None
    for k in range(steps):
        st, phi = coder.encode(obs)
        if coder.shaped and phi_prev is not None:     # the last step's reward completes now
            R[k - 1] = np.where(fail[k - 1][:, None], R[k - 1],
                                coder.shaped_reward(phi_prev, phi, discount))
        phi_prev = phi
        start = st != held_s if task == "paper" else np.full(st.shape, k % dec.hold_steps == 0)
        a = np.where(rng.random(st.shape) < explore, rng.integers(0, 2, size=st.shape), ref[st])
        held_a = np.where(start, a, held_a)
        held_s = np.where(start, st, held_s)
        cmd = coder.act(held_a, held_s if task == "robust" else st, np.ones(plates, bool))
        obs, _, term, trunc, info = env.step(cmd)
        r = coder.reward(info["axis_reward"], info, term, phi, discount)
        S[k], A[k], R[k], fail[k], new[k] = held_s, held_a, r, term, start
        if (term | trunc).any():
            coder.reset(plates, term | trunc)
    # Normalised discounted return from every step (cut at failures).
    G = np.zeros((steps + 1, plates, 2))
    for k in range(steps - 1, -1, -1):
        G[k] = (1 - discount) * R[k] + discount * G[k + 1] * (~fail[k])[:, None]
    V = np.array([G[:steps][new & (S == s)].mean() if (new & (S == s)).any() else 0.0
                  for s in range(dec.n_states)])
    states, correct, ys = [], [], []
    for p in range(plates):
        for ax in range(2):
            starts = np.flatnonzero(new[:, p, ax])
            for i0, i1 in zip(starts[:-1], starts[1:]):
                f = np.flatnonzero(fail[i0:i1, p])
                k = (f[0] + 1) if f.size else i1 - i0
                y = ((1 - discount) * discount ** np.arange(k) * R[i0:i0 + k, p, ax]).sum()
                if not f.size:
                    y += discount ** k * V[S[i1, p, ax]]
                s = S[i0, p, ax]
                states.append(s)
                correct.append(A[i0, p, ax] == ref[s])
                ys.append(y)
    return {"state": np.array(states), "correct": np.array(correct), "y": np.array(ys),
            "networks": plates * 2, "steps": steps, "n_states": dec.n_states, "task": task}


def report(name: str, res: dict, run_steps: int) -> np.ndarray:
    """Print the per-state table; returns P(ideal) per state."""
    if res.get("task") == "robust":
        regions = np.full(res["n_states"], -1)       # no target state: every state counts
    else:
        dec = dp.DecisionParams(state_space=res["n_states"])
        regions = dp.state_region(np.arange(res["n_states"]), dec)
    print(f"\n{name}: {res['networks']} networks x {res['steps']} steps")
    print(f"{'state':>5} {'y correct':>10} {'y other':>9} {'d':>7} {'sd':>6} {'d/sd':>6} "
          f"{'n/run':>6} {'P(ideal)':>9}")
    prod = 1.0
    p_states = np.full(res["n_states"], 0.5)
    for s in range(res["n_states"]):
        m = res["state"] == s
        y1, y0 = res["y"][m & res["correct"]], res["y"][m & ~res["correct"]]
        if y1.size < 2 or y0.size < 2:
            print(f"{s:>5}  (too few sojourns)")
            continue
        d = y1.mean() - y0.mean()
        sd = float(np.sqrt((y1.var() + y0.var()) / 2))
        n_run = m.sum() / res["networks"] * run_steps / res["steps"]
        p_ideal = float(norm.cdf(d / sd * np.sqrt(n_run) / 2)) if sd > 0 else 1.0
        p_states[s] = p_ideal
        if regions[s] != dp.TARGET:
            prod *= p_ideal
        print(f"{s:>5} {y1.mean():>+10.3f} {y0.mean():>+9.3f} {d:>+7.3f} {sd:>6.3f} "
              f"{d / sd:>+6.2f} {n_run:>6.1f} {p_ideal:>9.2f}")
    print(f"P(ideal) over the non-target states, product: {prod:.3f}")
    return p_states


def ideal_learner_figures(kw: dict, p_states: np.ndarray, plates: int, steps: int,
                          seed: int) -> dict[str, float]:
    """Reach and hold of the policies an ideal learner ends a run with, played from the start.

    Every network (axis of a plate) gets its own table: state s takes the reference action
    with probability ``p_states[s]``, else the other. This is optimistic (no learning phase).
    """
    env = BallOnPlateVectorEnv(num_envs=plates, max_episode_steps=steps,
                               init_pos_min_m=INIT_POS_MIN_M, **kw)
    dec, plant = env.decision, env.params
    ref = dp.correct_action(np.arange(dec.n_states), dec)
    rng = np.random.default_rng(seed + 1)
    right = rng.random((plates, 2, dec.n_states)) < p_states[None, None, :]
    table = np.where(right, ref[None, None, :], 1 - ref[None, None, :])
    obs = reset_with_seeds(env, seed + np.arange(plates))
    target = np.asarray(plant.target_m)
    inside = np.zeros((steps, plates), dtype=bool)
    rows, axes = np.arange(plates)[:, None], np.arange(2)[None, :]
    for k in range(steps):
        st = dp.discretise(obs[:, :2] - target, obs[:, 2:], dec)
        tilt = dp.decode_action(table[rows, axes, st], st, dec)
        obs, _, _, _, info = env.step(np.clip(tilt / plant.max_tilt_rad, -1.0, 1.0))
        inside[k] = in_target_mask(info["pos_m"] - target, dec.d_target_m)
    t_s = np.arange(steps) * plant.control_period_s
    fs = 1.0 / plant.control_period_s
    reach = np.mean([time_to_target_s(inside[:, i], t_s, HOLD_S, fs) is not None
                     for i in range(plates)])
    hold = np.median([time_in_target_frac(inside[steps // 2:, i]) for i in range(plates)])
    return {"reach_frac": float(reach), "hold_median": float(hold)}


def main(argv: list[str] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--conditions", default=",".join(CONDITIONS),
                    help=f"comma-separated subset of {list(CONDITIONS)}")
    ap.add_argument("--plates", type=int, default=200, help="plates (2 networks each)")
    ap.add_argument("--steps", type=int, default=3000, help="control steps per plate")
    ap.add_argument("--explore", type=float, default=0.3,
                    help="probability of a random action per sojourn")
    ap.add_argument("--discount", type=float, default=0.98, help="discount per step")
    ap.add_argument("--run-steps", type=int, default=5000,
                    help="steps of the learning run the sojourn counts are scaled to")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--task", default="paper", choices=("paper", "robust"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override an env keyword (PlantParams / DecisionParams field)")
    args = ap.parse_args(argv)
    extra = {key: _parse_value(val) for key, _, val in (a.partition("=") for a in args.set)}
    for name in args.conditions.split(","):
        if name not in CONDITIONS:
            raise ValueError(f"condition {name!r} is unknown; allowed: {list(CONDITIONS)}")
        if not 0 <= args.explore <= 1 or not 0 < args.discount < 1:
            raise ValueError(f"need 0 <= explore <= 1 and 0 < discount < 1; got "
                             f"{args.explore!r}, {args.discount!r}")
        kw = dict(CONDITIONS[name], **extra)
        if args.task == "robust":
            kw.pop("state_space", None)
        res = sojourn_targets(kw, args.plates, args.steps, args.explore,
                              args.discount, args.seed, args.task)
        p_states = report(f"{name} ({args.task})", res, args.run_steps)
        if args.task == "robust":
            continue        # (the ideal learner's tables are the paper's region policies)
        ideal = ideal_learner_figures(kw, p_states, args.plates, args.run_steps, args.seed)
        print(f"ideal learner's final tables played for {args.run_steps} steps: reach "
              f"{ideal['reach_frac']:.2f}, median hold {ideal['hold_median']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
