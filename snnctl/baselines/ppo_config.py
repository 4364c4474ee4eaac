"""The PPO baseline's configuration (:class:`PPOConfig`), apart from stable-baselines3.

Hydra's schema, checkpoints and run records read it; none of them needs SB3 (whose import costs
about 0.3 s), so it lives here and :mod:`snnctl.baselines.ppo` re-exports it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from snnctl.common import plaindata

MODEL_FILE = "ppo_model.zip"
"""Name of the trained PPO model in a run folder (and of a snapshot's model)."""
REWARDS = ("env", "error")
"""Training rewards: "env" = the env's shaped reward (sum of ``info["axis_reward"]``);
"error" = the env reward minus ``error_penalty_per_m`` times the true radial error (m) per step
(a dense term that rewards precision inside the target region too)."""
ACTIVATIONS = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}
"""Allowed ``PPOConfig.activation`` names."""


@dataclass(frozen=True)
class PPOConfig:
    """Every SB3 PPO hyperparameter this baseline sets, plus the training setup.

    SB3 defaults where they serve; the tuned values are marked "tuned" with the reason.
    """

    total_timesteps: int = 500_000
    """Training budget in environment steps (all plates together; SB3 completes the last
    rollout, so it trains ``ceil(total/rollout)*rollout`` steps). Tuned: the default trained in
    145 s (3400 steps/s, shared 2-core machine, ``benchmarks/ppo_acceptance.py``), well under
    10 minutes; about 100k steps already hold the ball in target >90 % of training steps."""
    seed: int = 42
    """Seed of SB3 (torch, numpy, action space) and of the training plates (plate i: seed+i)."""
    n_envs: int = 8
    """Training plates stepped together."""
    train_episode_steps: int = 500
    """Training episodes are truncated after this many control periods (10 s; tuned: more
    resets give more varied starting states than 5000-step episodes; SB3 bootstraps through
    the truncation). Evaluation episodes keep the env's 5000 steps."""
    reward: str = "env"
    """Training reward, one of :data:`REWARDS`."""
    error_penalty_per_m: float = 10.0
    """Weight of the radial error in the "error" reward, per metre per step."""
    learning_rate: float = 3e-4
    """Adam step size (SB3 default)."""
    n_steps: int = 256
    """Rollout length per plate; rollout = n_steps*n_envs = 2048 (SB3's default rollout)."""
    batch_size: int = 256
    """Minibatch size (tuned from SB3's 64: 4x fewer gradient steps per rollout, faster)."""
    n_epochs: int = 10
    """Passes over each rollout (SB3 default)."""
    gamma: float = 0.99
    """Discount (SB3 default; horizon about 100 steps = 2 s)."""
    gae_lambda: float = 0.95
    """GAE lambda (SB3 default)."""
    clip_range: float = 0.2
    """PPO clip range (SB3 default)."""
    ent_coef: float = 0.0
    """Entropy bonus (SB3 default)."""
    vf_coef: float = 0.5
    """Value loss weight (SB3 default)."""
    max_grad_norm: float = 0.5
    """Gradient clipping (SB3 default)."""
    log_std_init: float = -1.0
    """Initial log std of the Gaussian policy (tuned from 0: std 0.37 of full tilt instead of
    1.0 keeps the exploring ball on the plate)."""
    net_arch_pi: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the policy network (SB3 default)."""
    net_arch_vf: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the value network (SB3 default)."""
    activation: str = "tanh"
    """Hidden activation, one of :data:`ACTIVATIONS` (SB3 default tanh)."""
    obs_pos_scale_m: float = 0.05
    """Positions are divided by this before the MLP (inputs of order 1)."""
    obs_vel_scale_m_s: float = 0.2
    """Velocities are divided by this before the MLP."""
    torch_threads: int = 1
    """``torch.set_num_threads`` during training (the machine's cores are shared)."""
    log_interval: int = 1
    """SB3 logs every this many rollouts."""

    def __post_init__(self) -> None:
        for name in ("total_timesteps", "n_envs", "train_episode_steps", "n_steps",
                     "batch_size", "n_epochs", "torch_threads", "log_interval"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}={v!r} must be an integer >= 1")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"seed={self.seed!r} must be an integer")
        positive = ("learning_rate", "clip_range", "obs_pos_scale_m", "obs_vel_scale_m_s")
        for name in positive:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name}={v!r} must be a finite number > 0")
        for name in ("ent_coef", "vf_coef", "max_grad_norm", "error_penalty_per_m"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"{name}={v!r} must be a finite number >= 0")
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ValueError(f"{name}={v!r} must be in (0, 1]")
        if not np.isfinite(self.log_std_init):
            raise ValueError(f"log_std_init={self.log_std_init!r} must be finite")
        for name in ("net_arch_pi", "net_arch_vf"):
            arch = tuple(getattr(self, name))
            if not all(isinstance(n, int) and n >= 1 for n in arch):
                raise ValueError(f"{name}={arch!r} must be a tuple of layer sizes >= 1")
            object.__setattr__(self, name, arch)
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation={self.activation!r} is unknown; allowed: "
                             f"{sorted(ACTIVATIONS)}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward={self.reward!r} is unknown; allowed: {REWARDS}")
        if (self.n_steps * self.n_envs) % self.batch_size != 0:
            raise ValueError(f"batch_size={self.batch_size!r} must divide the rollout "
                             f"n_steps*n_envs={self.n_steps * self.n_envs}")

    def replace(self, **changes: Any) -> PPOConfig:
        return dataclasses.replace(self, **changes)


plaindata.register_dataclass(PPOConfig)
