"""Barto, Sutton & Anderson's (1983) tabular ASE/ACE on CartPole-v1, and what its success hangs
on: prints the fraction of seeds solved per setting.

The BDM-SNN's CartPole task is the spiking form of this actor-critic: the same 162
BOXES (:func:`snnctl.tasks.cartpole.boxes`), the same failure signal, a TD critic, and an
actor whose weights move by the TD error times an eligibility trace. This script runs the
tabular original on the unmodified Gymnasium env and varies one ingredient at a time, to tell
which of the spiking version's differences matter:

* ``--delta``: the actor's eligibility decay per decision (1983: 0.9). The BDM-SNN's
  eligibility decays by exp(-steps / tau_elig_steps) per decision (about 10 network steps a
  decision on CartPole: 0.62 at tau 20, 0.82 at tau 50);
* ``--clip``: bound the actor's weights to [-clip, clip] (1983: unbounded; R-STDP's weights
  are bounded), with ``--alpha`` the actor's rate (1983: 1000; with a bound it sets the step
  as a fraction of the range);
* ``--sigma`` / ``--noise-half``: the exploration noise's std, decaying as
  sigma / sqrt(1 + visits / noise_half) per box when ``--noise-half`` > 0 (the BDM-SNN's
  ``explore_half_visits`` schedule);
* ``--lam``: the critic's trace (1983: 0.8; the BDM-SNN's critic is TD(0), lam = 0);
* ``--actor per_action``: one bounded weight per (box, action) in [0, clip], starting at
  clip / 2, the action with the larger weight plus noise, and the eligibility on the chosen
  action's weight only: the BDM-SNN's layout (a striatal pathway per action, R-STDP's
  eligibility on the synapses of the action that fired), where the 1983 actor has one signed
  weight per box whose sign is the action (``signed``); ``--init`` where its weights start.

The equations (per step t, box x(t) one-hot, action y in {-1, +1}, failure r = -1)::

    y      = +1 if w . x + N(0, sigma) >= 0 else -1
    r_hat  = r + gamma * p(t) - p(t-1),  p = v . x  (p = 0 after a failure)
    w     += alpha * r_hat * e;     e <- delta * e + (1 - delta) * y * x
    (per_action: W[., a] += alpha * r_hat * E[., a];  E <- delta * E + (1 - delta) * x * [a = y])
    v     += beta * r_hat * xbar;   xbar <- lam * xbar + (1 - lam) * x

Every comma-separated value of an option is one setting (the others at their values).

    python benchmarks/cartpole_ase.py                                  # the 1983 parameters
    python benchmarks/cartpole_ase.py --delta 0.6,0.8,0.9              # the trace's length
    python benchmarks/cartpole_ase.py --clip 1 --alpha 2 --sigma 0.5 --noise-half 20 \
        --lam 0 --beta 0.2 --actor signed,per_action       # the BDM-SNN's actor layout
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from dataclasses import dataclass, fields, replace

import gymnasium as gym
import numpy as np

from snnctl.envs.cartpole import CartPoleEnvParams
from snnctl.tasks.cartpole import CartPoleParams, boxes, solved_at_episode

ACTORS = ("signed", "per_action")


@dataclass(frozen=True)
class ASEParams:
    """The actor-critic's constants (defaults: Barto, Sutton & Anderson 1983)."""

    alpha: float = 1000.0
    """Actor (ASE) learning rate."""
    delta: float = 0.9
    """Actor eligibility decay per step."""
    sigma: float = 0.01
    """Std of the exploration noise added to the actor's sum."""
    noise_half: float = 0.0
    """> 0: the noise std decays as sigma / sqrt(1 + visits / noise_half) per box."""
    clip: float = 0.0
    """> 0: actor weights bounded to [-clip, clip] (``per_action``: [0, clip])."""
    beta: float = 0.5
    """Critic (ACE) learning rate."""
    lam: float = 0.8
    """Critic trace decay per step."""
    gamma: float = 0.95
    """Critic discount per step."""
    init: float = 0.5
    """``per_action``: the initial weights as a fraction of ``clip`` (1: every action starts
    at the bound, and a failure can only lower the one that was chosen)."""
    actor: str = "signed"
    """"signed": one weight per box, its sign the action (1983); "per_action": one bounded
    weight per box and action, eligibility on the chosen one (needs ``clip`` > 0)."""

    def __post_init__(self) -> None:
        if self.actor not in ACTORS:
            raise ValueError(f"actor={self.actor!r} is not allowed; allowed: {ACTORS}")
        if self.actor == "per_action" and self.clip <= 0:
            raise ValueError(f"actor='per_action' needs a weight bound clip > 0; got "
                             f"clip={self.clip!r}")


def run_seed(seed: int, p: ASEParams, episodes: int, task: CartPoleParams) -> int | None:
    """Learn online from fresh weights (0; ``per_action``: init * clip) for up to ``episodes``
    episodes; the episode at which the env counts as solved (``solved_at_episode``), or
    None."""
    env = gym.make(CartPoleEnvParams().env_id)
    rng = np.random.default_rng(seed)
    n = task.n_states
    per_action = p.actor == "per_action"
    w = np.full((n, 2), p.init * p.clip) if per_action else np.zeros(n)   # actor
    v, visits = np.zeros(n), np.zeros(n)
    returns: list[float] = []
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        e, xbar = np.zeros_like(w), np.zeros(n)
        p_prev, ret, first = 0.0, 0.0, True
        while True:
            box = int(boxes(obs[None], task)[0])
            p_now = v[box]                              # p(t), before this step's update
            if not first:
                _update(w, v, e, xbar, p.gamma * p_now - p_prev, p)
            sd = p.sigma / np.sqrt(1.0 + visits[box] / p.noise_half) if p.noise_half > 0 \
                else p.sigma
            visits[box] += 1
            if per_action:
                noisy = w[box] + rng.normal(size=2) * sd
                y = 1.0 if noisy[1] >= noisy[0] else -1.0
            else:
                y = 1.0 if w[box] + rng.normal() * sd >= 0 else -1.0
            e *= p.delta
            if per_action:
                e[box, 1 if y > 0 else 0] += 1.0 - p.delta
            else:
                e[box] += (1.0 - p.delta) * y
            xbar *= p.lam
            xbar[box] += 1.0 - p.lam
            p_prev, first = p_now, False
            obs, r, term, trunc, _ = env.step(1 if y > 0 else 0)
            ret += float(r)
            if term:                                    # failure: r = -1, p(after) = 0
                _update(w, v, e, xbar, -1.0 - p_prev, p)
            if term or trunc:
                break
        returns.append(ret)
        obs, _ = env.reset()
        solved = solved_at_episode(np.asarray(returns), task)
        if solved is not None:
            return solved
    return None


def _update(w: np.ndarray, v: np.ndarray, e: np.ndarray, xbar: np.ndarray, r_hat: float,
            p: ASEParams) -> None:
    w += p.alpha * r_hat * e
    if p.clip > 0:
        np.clip(w, 0.0 if p.actor == "per_action" else -p.clip, p.clip, out=w)
    v += p.beta * r_hat * xbar


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="seeds 100 .. 100 + N - 1")
    ap.add_argument("--episodes", type=int, default=500)
    for f in fields(ASEParams):
        ap.add_argument("--" + f.name.replace("_", "-"), default=str(f.default),
                        help=f"comma-separated values (default {f.default})")
    args = ap.parse_args(argv)
    names = [f.name for f in fields(ASEParams)]
    grid: dict[str, list] = {"actor": str(args.actor).split(",")}
    try:
        grid.update({k: [float(x) for x in str(getattr(args, k)).split(",")]
                     for k in names if k != "actor"})
    except ValueError as err:
        raise SystemExit(f"an option's values must be comma-separated numbers: {err}") from None
    grid = {k: grid[k] for k in names}
    task = CartPoleParams()
    print(f"{'solved':>7} {'median episode':>14} {'wall s':>6}  setting")
    for values in itertools.product(*grid.values()):
        p = replace(ASEParams(), **dict(zip(names, values)))
        t0 = time.perf_counter()
        res = [run_seed(100 + k, p, args.episodes, task) for k in range(args.seeds)]
        ok = [r for r in res if r is not None]
        varied = " ".join(f"{k}={getattr(p, k)}" for k in names if len(grid[k]) > 1
                          or getattr(p, k) != getattr(ASEParams(), k)) or "1983 parameters"
        med = f"{np.median(ok):.0f}" if ok else "-"
        print(f"{len(ok):>3}/{len(res):<3} {med:>14} {time.perf_counter() - t0:>6.0f}  {varied}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
