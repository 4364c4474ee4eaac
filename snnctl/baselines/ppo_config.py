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

# Size limits. A PPOConfig comes from the command line, from a sweep, and from the record
# inside every model zip a user hands in or a cache holds; each of these sizes decides an
# allocation (a weight matrix, a rollout buffer, a list of envs), so each is checked in
# :meth:`PPOConfig.__post_init__`, before anything is built from it.
MAX_LAYER_WIDTH = 4096
"""Widest hidden layer of ``net_arch_pi`` / ``net_arch_vf``, units. The baseline's layers are
64 wide; a 4096-wide layer's weight matrix is already 64 MiB (float32), so wider is a typo or
a hostile file (a [100000, 100000] network is a 40 GB allocation)."""
MAX_LAYERS = 8
"""Most hidden layers of ``net_arch_pi`` / ``net_arch_vf`` (the baseline has 2)."""
MAX_PARAMETERS = 4_000_000
"""Most weights and biases of the policy and value networks together (:func:`parameter_count`;
the baseline has 9.2k). 4M float32 parameters are 16 MiB, and training holds about four
copies (weights, gradients, Adam's two moments): some 64 MiB."""
MAX_N_ENVS = 1024
"""Most training plates (or CartPole envs) stepped together (the baseline uses 8; every env
adds a Python info dict per step, and CartPole's are one gymnasium env each)."""
MAX_ROLLOUT_STEPS = 1 << 20
"""Longest rollout, ``n_steps * n_envs`` rows of SB3's rollout buffer (the baseline's is
2048); each row is some 60 bytes, so the buffer stays under 64 MiB. It also bounds
``n_steps`` and ``batch_size`` on their own (a minibatch is part of one rollout)."""
MAX_TOTAL_TIMESTEPS = 100_000_000
"""Largest training budget, env steps (the baseline's is 500k; 100M take about 8 h at the
measured 3400 steps/s, and a CartPole run keeps a trajectory row per training step)."""
MAX_TORCH_THREADS = 64
"""Most torch threads during training (each thread has its own stack; the baseline uses 1)."""
OBS_DIM = 4
"""Observation entries the MLPs take (the plate's ``[x, y, vx, vy]``; CartPole's 4 too), for
:func:`parameter_count`."""
ACTION_DIM = 2
"""Action outputs of the policy head (the plate's two tilts; CartPole's two logits)."""


def parameter_count(net_arch_pi: tuple[int, ...], net_arch_vf: tuple[int, ...]) -> int:
    """Weights and biases of SB3's ``MlpPolicy`` with these hidden layers on an
    :data:`OBS_DIM`-entry observation: the policy MLP and its :data:`ACTION_DIM`-output head,
    the value MLP and its one-output head, and the Gaussian's log std per action."""

    def mlp(arch: tuple[int, ...], outputs: int) -> int:
        n, width = 0, OBS_DIM
        for units in (*arch, outputs):
            n += (width + 1) * units
            width = units
        return n

    return mlp(net_arch_pi, ACTION_DIM) + mlp(net_arch_vf, 1) + ACTION_DIM


@dataclass(frozen=True)
class PPOConfig:
    """Every SB3 PPO hyperparameter this baseline sets, plus the training setup.

    SB3 defaults where they serve; the tuned values are marked "tuned" with the reason.
    """

    total_timesteps: int = 500_000
    """Training budget in environment steps, at most 100M (:data:`MAX_TOTAL_TIMESTEPS`; all
    plates together; SB3 completes the last
    rollout, so it trains ``ceil(total/rollout)*rollout`` steps). Tuned: the default trained in
    145 s (3400 steps/s, shared 2-core machine, ``benchmarks/ppo_acceptance.py``), well under
    10 minutes; about 100k steps already hold the ball in target >90 % of training steps."""
    seed: int = 42
    """Seed of SB3 (torch, numpy, action space) and of the training plates (plate i: seed+i)."""
    n_envs: int = 8
    """Training plates stepped together, at most 1024 (:data:`MAX_N_ENVS`)."""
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
    """Rollout length per plate; rollout = n_steps*n_envs = 2048 (SB3's default rollout),
    at most 2^20 = 1048576 (:data:`MAX_ROLLOUT_STEPS`)."""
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
    """Hidden layer sizes of the policy network (SB3 default); at most 8 layers of at most
    4096 units, and 4M parameters with the value network (:data:`MAX_LAYERS`,
    :data:`MAX_LAYER_WIDTH`, :data:`MAX_PARAMETERS`)."""
    net_arch_vf: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the value network (SB3 default; limits as ``net_arch_pi``)."""
    activation: str = "tanh"
    """Hidden activation, one of :data:`ACTIVATIONS` (SB3 default tanh)."""
    obs_pos_scale_m: float = 0.05
    """Positions are divided by this before the MLP (inputs of order 1)."""
    obs_vel_scale_m_s: float = 0.2
    """Velocities are divided by this before the MLP."""
    torch_threads: int = 1
    """``torch.set_num_threads`` during training (the machine's cores are shared), at most
    64 (:data:`MAX_TORCH_THREADS`)."""
    log_interval: int = 1
    """SB3 logs every this many rollouts."""

    def __post_init__(self) -> None:
        for name in ("total_timesteps", "n_envs", "train_episode_steps", "n_steps",
                     "batch_size", "n_epochs", "torch_threads", "log_interval"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}={v!r} must be an integer >= 1")
        self._check_sizes()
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
        self._check_networks()
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation={self.activation!r} is unknown; allowed: "
                             f"{sorted(ACTIVATIONS)}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward={self.reward!r} is unknown; allowed: {REWARDS}")
        if (self.n_steps * self.n_envs) % self.batch_size != 0:
            raise ValueError(f"batch_size={self.batch_size!r} must divide the rollout "
                             f"n_steps*n_envs={self.n_steps * self.n_envs}")

    def _check_sizes(self) -> None:
        """The sizes that decide allocations, against their limits (module constants)."""
        for name, limit in (("n_envs", MAX_N_ENVS), ("n_steps", MAX_ROLLOUT_STEPS),
                            ("batch_size", MAX_ROLLOUT_STEPS),
                            ("total_timesteps", MAX_TOTAL_TIMESTEPS),
                            ("torch_threads", MAX_TORCH_THREADS)):
            v = getattr(self, name)
            if v > limit:
                raise ValueError(f"{name}={v!r} is too large: at most {limit} is allowed")
        if self.n_steps * self.n_envs > MAX_ROLLOUT_STEPS:
            raise ValueError(f"n_steps*n_envs={self.n_steps}*{self.n_envs}="
                             f"{self.n_steps * self.n_envs} is too large a rollout: at most "
                             f"{MAX_ROLLOUT_STEPS} steps are allowed")

    def _check_networks(self) -> None:
        """Layer sizes and depth of both networks, then their parameter count, against the
        limits (module constants); the tuples are normalised."""
        for name in ("net_arch_pi", "net_arch_vf"):
            value = getattr(self, name)
            if not isinstance(value, (tuple, list)):
                raise ValueError(f"{name}={value!r} must be a tuple of layer sizes")
            arch = tuple(value)
            if len(arch) > MAX_LAYERS:
                raise ValueError(f"{name} has {len(arch)} layers: at most {MAX_LAYERS} are "
                                 f"allowed")
            if not all(isinstance(n, int) and not isinstance(n, bool) and 1 <= n
                       <= MAX_LAYER_WIDTH for n in arch):
                raise ValueError(f"{name}={list(arch)!r}: layer sizes must be integers in "
                                 f"[1, {MAX_LAYER_WIDTH}]")
            object.__setattr__(self, name, arch)
        count = parameter_count(self.net_arch_pi, self.net_arch_vf)
        if count > MAX_PARAMETERS:
            raise ValueError(f"net_arch_pi={list(self.net_arch_pi)}, net_arch_vf="
                             f"{list(self.net_arch_vf)} have {count} parameters: at most "
                             f"{MAX_PARAMETERS} are allowed")

    def replace(self, **changes: Any) -> PPOConfig:
        return dataclasses.replace(self, **changes)


plaindata.register_dataclass(PPOConfig)
