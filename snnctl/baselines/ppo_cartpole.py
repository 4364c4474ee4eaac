"""SB3 PPO on Gymnasium's CartPole-v1: the baseline beside the BDM-SNN.

PPO learns from its training episodes, so its score is theirs: every finished training
episode's return, in the order the episodes ended (over ``n_envs`` envs stepped together),
gives ``solved_at_episode`` exactly as the SNN's online episodes do
(:func:`snnctl.tasks.cartpole.solved_at_episode`), and the env steps it took. The
hyperparameters are those of ``conf/ppo/cartpole.yaml`` (RL Baselines3 Zoo's tuned CartPole-v1
set); the env is the unmodified Gymnasium one, each training env seeded ``seed + i``.

The runner (:mod:`snnctl.runs.session`) runs this for ``controller=ppo`` with the CartPole task:
every training step becomes a trajectory row (with its env index) of the run folder.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from snnctl.baselines.ppo_config import ACTIVATIONS, PPOConfig
from snnctl.envs.cartpole import CartPoleEnvParams
from snnctl.tasks.cartpole import CartPoleParams, solved_at_episode

Row = dict[str, Any]


class EpisodeRecorder(BaseCallback):
    """Calls ``on_row`` with one trajectory row per env and step, keeps every finished
    episode's return, and stops training once the task is solved (``stop_when_solved``) or
    ``max_episodes`` episodes have ended."""

    def __init__(self, params: CartPoleParams, on_row: Callable[[Row], None],
                 max_episodes: int, stop_when_solved: bool):
        super().__init__(0)
        self.params, self.on_row = params, on_row
        self.max_episodes, self.stop_when_solved = int(max_episodes), stop_when_solved
        self.returns: list[float] = []
        self._running: np.ndarray = np.zeros(0)
        self._episode: np.ndarray = np.zeros(0, dtype=np.int64)
        """The episode each env is in (its episodes counted from 0)."""
        self._t = time.perf_counter()
        self.step_index = 0

    def _on_rollout_start(self) -> None:
        self._t = time.perf_counter()

    def _on_step(self) -> bool:
        rewards = np.asarray(self.locals["rewards"], dtype=np.float64)
        dones = np.asarray(self.locals["dones"], dtype=bool)
        actions = np.asarray(self.locals["actions"]).reshape(-1)
        infos = self.locals["infos"]
        new_obs = np.asarray(self.locals["new_obs"])
        if self._running.shape != rewards.shape:
            self._running = np.zeros_like(rewards)
        now = time.perf_counter()
        per_env_us = (now - self._t) * 1e6 / max(len(rewards), 1)
        self._t = now
        self._running += rewards
        if self._episode.shape != rewards.shape:
            self._episode = np.zeros(rewards.shape, dtype=np.int64)
        for i in range(len(rewards)):
            # At a done the vector env returns the next episode's first observation; the
            # episode's last one is in the info.
            last = infos[i].get("terminal_observation", new_obs[i]) if dones[i] else new_obs[i]
            self.on_row({"step": self.step_index, "x_m": float(last[0]),
                         "x_dot_m_s": float(last[1]), "theta_rad": float(last[2]),
                         "theta_dot_rad_s": float(last[3]),
                         "episode": int(self._episode[i]), "action": int(actions[i]),
                         "env_reward": float(rewards[i]),
                         "done": bool(dones[i]), "env": i, "decision_us": per_env_us,
                         "failed": bool(dones[i] and not infos[i].get("TimeLimit.truncated",
                                                                      False))})
            self.step_index += 1
            if dones[i]:
                self.returns.append(float(self._running[i]))
                self._running[i] = 0.0
                self._episode[i] += 1
        if len(self.returns) >= self.max_episodes:
            return False
        return not (self.stop_when_solved
                    and solved_at_episode(np.array(self.returns), self.params) is not None)


def make_cartpole_ppo(env: CartPoleEnvParams, config: PPOConfig, seed: int) -> PPO:
    """An untrained SB3 PPO (discrete actions) on ``config.n_envs`` CartPole envs."""
    venv = make_vec_env(lambda: gym.make(env.env_id), n_envs=config.n_envs, seed=seed)
    policy_kwargs = dict(net_arch=dict(pi=list(config.net_arch_pi), vf=list(config.net_arch_vf)),
                         activation_fn=ACTIVATIONS[config.activation])
    return PPO("MlpPolicy", venv, learning_rate=config.learning_rate, n_steps=config.n_steps,
               batch_size=config.batch_size, n_epochs=config.n_epochs, gamma=config.gamma,
               gae_lambda=config.gae_lambda, clip_range=config.clip_range,
               ent_coef=config.ent_coef, vf_coef=config.vf_coef,
               max_grad_norm=config.max_grad_norm, policy_kwargs=policy_kwargs, seed=seed,
               device="cpu", verbose=0)


def train_on_cartpole(env: CartPoleEnvParams, params: CartPoleParams, config: PPOConfig,
                      seed: int, on_row: Callable[[Row], None], max_episodes: int,
                      stop_when_solved: bool = False) -> tuple[PPO, EpisodeRecorder]:
    """Train PPO for up to ``config.total_timesteps`` env steps or ``max_episodes`` episodes;
    every step goes to ``on_row``. Returns the model and the recorder (its ``returns``)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        model = make_cartpole_ppo(env, config, seed)
        recorder = EpisodeRecorder(params, on_row, max_episodes, stop_when_solved)
        model.learn(total_timesteps=config.total_timesteps, callback=recorder)
    finally:
        torch.set_num_threads(threads)
    return model, recorder
