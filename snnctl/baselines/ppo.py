"""PPO baseline: stable-baselines3 ``PPO("MlpPolicy")``, unforked, on the project's plant.

Training runs on the project's own vector backend (:class:`snnctl.envs.PlateBatch`, the state
of N plates stepped in one array operation, which :class:`snnctl.envs.BallOnPlateVectorEnv`
wraps) through :class:`PlateVecEnv`, a thin adapter to SB3's ``VecEnv`` interface. The adapter
exists because SB3 expects *same-step* autoreset (the reset observation is returned with
``info["terminal_observation"]``) while the gymnasium vector env uses next-step autoreset; it
calls the same physics, observer and decision code (``PlateBatch.step`` / ``reset``) and
nothing else. Plate i is seeded with ``seed + i`` exactly as the vector env does.

Observations reach the MLP divided by fixed scales (:class:`ScaledObsExtractor`, part of the
saved policy, so a reloaded model takes raw env observations). Evaluation is always on the
unmodified env; the training reward is the env reward unless ``PPOConfig.reward`` says
otherwise (:data:`REWARDS`).

Models are files users hand around (run folders, a shared ``ppo_cache_dir``), so loading one
never unpickles anything. SB3's own ``PPO.load`` does: the zip's ``data`` entry holds
cloudpickled objects (the policy class, its keyword arguments, schedules) that it rebuilds by
running code named in the file. :func:`save_model` writes SB3's zip plus
:data:`RECORD_FILE`, snnctl's JSON record of the :class:`PPOConfig`; :func:`read_model` reads
only that record and the policy weights (``policy.pth``, ``torch.load(weights_only=True)``)
and rebuilds the model from the config with :func:`make_model`. ``data`` is never read.

Sizes are checked before anything is decompressed or built (:func:`read_model_parts`): the zip
may hold only SB3's members and the record, each within :data:`MODEL_MEMBER_BYTES` and a
compression ratio (checked from the zip's directory, :mod:`snnctl.common.safezip`); the record's
config is validated (its networks and buffers within the limits of
:mod:`snnctl.baselines.ppo_config`) before ``policy.pth`` is read, streamed, within what that
config's networks need; only then is a policy of that validated shape built. A model that a
run takes from elsewhere (the cache) is written into the run folder afresh from its weights
(:func:`save_model`), never copied.
"""

from __future__ import annotations

import io
import json
import time
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.utils import seeding
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from snnctl.baselines.ppo_config import (
    ACTIVATIONS,
    MAX_PARAMETERS,
    MODEL_FILE,
    REWARDS,
    PPOConfig,
    parameter_count,
)
from snnctl.common import plaindata, safezip
from snnctl.common.io import (
    CheckpointError,
    TorchArchiveLimits,
    atomic_write_bytes,
    one_line,
    read_user_file,
    safe_torch_load,
)
from snnctl.envs.ball_on_plate import BallOnPlateEnv
from snnctl.physics import decision as dp
from snnctl.physics.batch import PlateBatch
from snnctl.physics.params import PlantParams
from snnctl.runfiles import snapshot_dir, write_snapshot_record
from snnctl.tasks.plate import as_batch

TB_DIRNAME = "tb"
"""TensorBoard folder inside the run folder."""
RECORD_FILE = "snnctl_ppo.json"
"""snnctl's record inside a saved model's zip: the :class:`PPOConfig` as plain JSON."""
RECORD_FORMAT = "snnctl-ppo-model"
"""The record's ``"format"`` entry."""
RECORD_VERSION = 1
"""The record's format version."""
MAX_RECORD_BYTES = 1_000_000
"""Largest :data:`RECORD_FILE` read (a config is a few kB; a bigger one is not snnctl's)."""
POLICY_FILE = "policy.pth"
"""SB3's entry of the policy weights (a ``torch.save`` state dict) in the zip."""
OPTIMIZER_FILE = "policy.optimizer.pth"
"""SB3's entry of the optimizer's state (never read: a loaded model does not train on)."""
MAX_BYTES_PER_PARAMETER = 8
"""Bytes a parameter may take in :data:`POLICY_FILE` (float64 at most; SB3 saves float32)."""
TORCH_ARCHIVE_OVERHEAD_BYTES = 1 << 20
"""Bytes of a ``torch.save`` archive beyond its tensors (pickle, headers, 64-byte alignment
of each tensor; a few kB for SB3's policies), 1 MiB."""
POLICY_PICKLE_BYTES = 1 << 20
"""Largest pickle in :data:`POLICY_FILE` (it names each tensor of the state dict: some 2 kB
for the baseline's), 1 MiB."""
SB3_DATA_BYTES = 4 << 20
"""Largest SB3 ``data`` entry (JSON of its settings and cloudpickled objects, some 13 kB;
never read, only its declared size is checked), 4 MiB."""
SB3_SMALL_BYTES = 64 << 10
"""Largest of SB3's small entries (its version, the system info, ``pytorch_variables.pth``:
a few hundred bytes to about 1 kB), 64 KiB."""
MODEL_MEMBER_BYTES = {
    RECORD_FILE: MAX_RECORD_BYTES,
    POLICY_FILE: MAX_PARAMETERS * MAX_BYTES_PER_PARAMETER + TORCH_ARCHIVE_OVERHEAD_BYTES,
    OPTIMIZER_FILE: 2 * MAX_PARAMETERS * MAX_BYTES_PER_PARAMETER + TORCH_ARCHIVE_OVERHEAD_BYTES,
    "data": SB3_DATA_BYTES,
    "pytorch_variables.pth": SB3_SMALL_BYTES,
    "_stable_baselines3_version": SB3_SMALL_BYTES,
    "system_info.txt": SB3_SMALL_BYTES,
}
"""The members a model zip may hold (what SB3's ``save`` writes, and snnctl's record) and the
largest uncompressed size of each, bytes: the weights of :data:`~snnctl.baselines.ppo_config.
MAX_PARAMETERS` parameters, the optimizer's two moments of each. Any other member is
refused by name."""
MAX_MODEL_FILE_BYTES = sum(MODEL_MEMBER_BYTES.values())
"""Largest model zip read (all its members at their limits; about 100 MiB)."""
MODEL_LIMITS = safezip.ArchiveLimits(member_limit=safezip.table(MODEL_MEMBER_BYTES),
                                     max_total_bytes=MAX_MODEL_FILE_BYTES,
                                     kind="a stable-baselines3 model saved by snnctl")
"""What :func:`read_model` accepts in a model zip, checked from its directory before anything
is decompressed (:mod:`snnctl.common.safezip`)."""


class ScaledObsExtractor(BaseFeaturesExtractor):
    """Divides the raw observation ``[x_m, y_m, vx_m_s, vy_m_s]`` by fixed scales.

    Part of the policy (saved with the model), so a reloaded model takes raw observations.
    """

    inv_scale: torch.Tensor
    """``1 / scale`` per observation entry, (4,) (a buffer: saved with the policy)."""

    def __init__(self, observation_space: spaces.Box, pos_scale_m: float = 0.05,
                 vel_scale_m_s: float = 0.2):
        super().__init__(observation_space, features_dim=int(np.prod(observation_space.shape)))
        scale = torch.tensor([pos_scale_m, pos_scale_m, vel_scale_m_s, vel_scale_m_s],
                             dtype=torch.float32)
        self.register_buffer("inv_scale", 1.0 / scale)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return observations.flatten(1) * self.inv_scale


class PlateVecEnv(VecEnv):
    """SB3 ``VecEnv`` over :class:`PlateBatch` (N plates, one array operation per step).

    Same-step autoreset: an ended plate is reset at once; its last observation is in
    ``info["terminal_observation"]`` and ``info["TimeLimit.truncated"]`` marks truncations.
    Each step's info also has ``in_target`` (bool) and ``pos_error_m`` (true radial error).
    """

    def __init__(self, plant: PlantParams, decision: dp.DecisionParams, n_envs: int,
                 max_episode_steps: int | None, reward: str = "env",
                 error_penalty_per_m: float = 0.0):
        if reward not in REWARDS:
            raise ValueError(f"reward={reward!r} is unknown; allowed: {REWARDS}")
        single = BallOnPlateEnv(params=plant, decision=decision)
        super().__init__(n_envs, single.observation_space, single.action_space)
        self.plant, self.decision = plant, decision
        self.max_episode_steps = max_episode_steps
        self.reward_mode = reward
        self.error_penalty_per_m = float(error_penalty_per_m)
        self.batch = PlateBatch(plant, decision, n_envs)
        self.target = np.asarray(plant.target_m, dtype=np.float64)
        self._actions = np.zeros((n_envs, 2))
        # Plates start with fresh-entropy streams until :meth:`seed` gives them seeds.
        for i in range(n_envs):
            self.batch.noise.set_generator(i, seeding.np_random()[0])

    def reset(self) -> np.ndarray:
        """Reset every plate. A plate given a seed by :meth:`seed` (SB3 calls it with the
        model's seed: plate i gets ``seed + i``) restarts its stream from that seed; the others
        continue their own stream."""
        plates = np.arange(self.num_envs)
        seeded = np.array([s is not None for s in self._seeds], dtype=bool)
        if seeded.any():
            gens = [seeding.np_random(self._seeds[i])[0] for i in plates[seeded]]
            self.batch.reset(plates[seeded], generators=gens)
        if (~seeded).any():
            self.batch.reset(plates[~seeded])
        self._reset_seeds()
        self._reset_options()
        return self.batch.observation()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 2)

    def step_wait(self):
        a = self._actions
        if not np.all(np.isfinite(a)):
            raise ValueError("actions must be finite")
        cmd = np.clip(a, -1.0, 1.0) * self.plant.max_tilt_rad
        axis_reward, failed = self.batch.step(cmd)
        obs = self.batch.observation()
        info = self.batch.info()
        in_target = info["in_target"]
        radial = np.sqrt(((info["pos_m"] - self.target) ** 2).sum(axis=1))
        reward = axis_reward.sum(axis=1)
        if self.reward_mode == "error":
            reward = reward - self.error_penalty_per_m * radial
        terminated = failed.copy()
        if self.max_episode_steps is not None:
            truncated = (self.batch.steps >= self.max_episode_steps) & ~terminated
        else:
            truncated = np.zeros(self.num_envs, dtype=bool)
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [
            {"in_target": bool(in_target[i]), "pos_error_m": float(radial[i])}
            for i in range(self.num_envs)]
        ended = np.flatnonzero(dones)
        if ended.size:
            for i in ended:
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(truncated[i])
            self.batch.reset(ended)
            obs = self.batch.observation()
        return obs, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        idx = list(self._get_indices(indices))
        if attr_name == "render_mode":
            return [None] * len(idx)
        return [getattr(self, attr_name)] * len(idx)

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        raise AttributeError(f"PlateVecEnv has no per-plate env method {method_name!r}")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(list(self._get_indices(indices)))


class TrainingMetricsCallback(BaseCallback):
    """Logs the true position error and the time in target of the training plates.

    Per rollout: ``train_env/pos_error_mm`` (mean radial error over all plates and steps) and
    ``train_env/time_in_target`` (fraction of steps with both axes inside the target region)
    go to SB3's logger (TensorBoard); :attr:`curve` keeps
    ``(num_timesteps, pos_error_mm, time_in_target)`` per rollout.
    """

    def __init__(self, verbose: int = 0):
        super().__init__(verbose)
        self.curve: list[tuple[int, float, float]] = []
        self._err_sum = 0.0
        self._in_sum = 0.0
        self._count = 0

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        self._err_sum += sum(i["pos_error_m"] for i in infos)
        self._in_sum += sum(i["in_target"] for i in infos)
        self._count += len(infos)
        return True

    def _on_rollout_end(self) -> None:
        if self._count == 0:
            return
        err_mm = 1000.0 * self._err_sum / self._count
        frac = self._in_sum / self._count
        self.logger.record("train_env/pos_error_mm", err_mm)
        self.logger.record("train_env/time_in_target", frac)
        self.curve.append((int(self.num_timesteps), float(err_mm), float(frac)))
        self._err_sum = self._in_sum = 0.0
        self._count = 0


class SnapshotCallback(BaseCallback):
    """Saves the model at each training budget (env steps, all plates together).

    The snapshot at budget b is taken after the first update at or past b env steps: at the
    start of the next rollout, or at the end of training. It is the model that training with
    ``total_timesteps=b`` gives (the schedules are constant, so nothing else depends on the
    total), saved as ``snapshot_dir(run_dir, b)/ppo_model.zip`` with its training record,
    and ``snapshot.json`` beside it (:mod:`snnctl.experiments.training`).
    """

    def __init__(self, budgets: Sequence[int], run_dir: Path, config: PPOConfig,
                 t_start: float):
        super().__init__(0)
        self.pending = sorted(int(b) for b in budgets)
        self.run_dir, self.config, self.t_start = Path(run_dir), config, t_start

    def _save_due(self) -> None:
        while self.pending and self.num_timesteps >= self.pending[0]:
            budget = self.pending.pop(0)
            folder = snapshot_dir(self.run_dir, budget)
            env_steps, wall_s = int(self.num_timesteps), time.perf_counter() - self.t_start
            save_model(self.model, folder / MODEL_FILE, self.config,
                       training={"env_steps": env_steps, "wall_s": wall_s})
            write_snapshot_record(folder, controller="ppo", seed=self.config.seed,
                                  budget=budget, env_steps=env_steps, wall_s=wall_s)

    def _on_rollout_start(self) -> None:
        self._save_due()   # the previous rollout's update is done

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self._save_due()


class PPOController:
    """A trained SB3 PPO policy behind the :class:`~snnctl.controllers.base.Controller`
    protocol: deterministic actions (the Gaussian's mean), no online learning."""

    name = "ppo"

    def __init__(self, model: PPO, training: Mapping[str, Any] | None = None,
                 config: PPOConfig | None = None):
        self.model = model
        self.config = config
        """The :class:`PPOConfig` the model was built from (None: not known)."""
        self.training_curve: list[tuple[int, float, float]] = []
        """``(num_timesteps, pos_error_mm, time_in_target)`` per training rollout, if known."""
        self.training: dict[str, Any] | None = dict(training) if training else None
        """How the model was trained: ``env_steps`` (all plates) and ``wall_s``, from
        snnctl's record in the model file (None: not recorded)."""

    def macs_per_decision(self) -> int:
        """Multiply-accumulates of one decision (one plate, every axis): the policy network's
        linear layers and its action layer, ``in_features * out_features`` each (the
        deterministic action needs no value network)."""
        policy = self.model.policy
        layers = [*policy.mlp_extractor.policy_net.modules(), policy.action_net]
        return int(sum(m.in_features * m.out_features for m in layers
                       if isinstance(m, torch.nn.Linear)))

    @classmethod
    def load(cls, path: Path, config: PPOConfig | None = None,
             plant: PlantParams | None = None,
             decision: dp.DecisionParams | None = None) -> PPOController:
        """Load a model saved by :func:`train_ppo` (``run_dir/ppo_model.zip``) on the CPU,
        without unpickling anything (:func:`read_model`; ``config`` serves a zip without
        snnctl's record). Any problem is a :class:`~snnctl.common.io.CheckpointError`; a file
        of more than :data:`MAX_MODEL_FILE_BYTES` is refused before it is read."""
        return cls.from_model_data(read_user_file(path, MAX_MODEL_FILE_BYTES), path, config,
                                   plant, decision)

    @classmethod
    def from_model_data(cls, data: bytes, path: Path, config: PPOConfig | None = None,
                        plant: PlantParams | None = None,
                        decision: dp.DecisionParams | None = None) -> PPOController:
        """:meth:`load` of the bytes ``data`` of the model file ``path``."""
        model, used, training = read_model_parts(data, path, config, plant, decision)
        return cls(model, training=training, config=used)

    @classmethod
    def from_config(cls, config: PPOConfig, plant: PlantParams | None = None,
                    decision: dp.DecisionParams | None = None) -> PPOController:
        """An untrained policy of ``config``'s architecture (for :meth:`load_state_dict`)."""
        return cls(make_model(plant or PlantParams(), decision or dp.DecisionParams(), config,
                              seeded=False), config=config)

    def reset(self, batch: int = 1, seed: int | None = None) -> None:
        pass

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, 2) in [-1, 1] for observations (B, 4); deterministic."""
        o = as_batch(obs).astype(np.float32)
        policy = self.model.policy
        with torch.inference_mode():
            # The deterministic Gaussian action is its mean: the same operations as SB3's
            # ``policy._predict(obs, deterministic=True)``, without building a distribution
            # (the actor's features as its ``get_distribution`` extracts them).
            obs_t = preprocess_obs(torch.as_tensor(o), policy.observation_space,
                                   normalize_images=policy.normalize_images)
            features = policy.pi_features_extractor(obs_t)
            mean = policy.action_net(policy.mlp_extractor.forward_actor(features))
        return np.clip(mean.numpy().astype(np.float64), -1.0, 1.0)

    def observe(self, obs_next: np.ndarray, env_reward: np.ndarray, info: Mapping[str, Any],
                terminated: np.ndarray) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {"policy": {k: v.clone() for k, v in self.model.policy.state_dict().items()}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.model.policy.load_state_dict(state["policy"])


def make_model(plant: PlantParams, decision: dp.DecisionParams, config: PPOConfig,
               tensorboard_log: Path | None = None, seeded: bool = True) -> PPO:
    """An untrained SB3 PPO on :class:`PlateVecEnv` (wrapped in SB3's ``VecMonitor``).

    ``seeded``: seed SB3 with ``config.seed`` (training); False leaves the global RNGs alone
    (a model about to receive saved weights)."""
    venv = VecMonitor(PlateVecEnv(plant, decision, config.n_envs, config.train_episode_steps,
                                  config.reward, config.error_penalty_per_m))
    policy_kwargs = dict(
        net_arch=dict(pi=list(config.net_arch_pi), vf=list(config.net_arch_vf)),
        activation_fn=ACTIVATIONS[config.activation],
        log_std_init=config.log_std_init,
        features_extractor_class=ScaledObsExtractor,
        features_extractor_kwargs=dict(pos_scale_m=config.obs_pos_scale_m,
                                       vel_scale_m_s=config.obs_vel_scale_m_s),
        share_features_extractor=True,
    )
    return PPO("MlpPolicy", venv, learning_rate=config.learning_rate, n_steps=config.n_steps,
               batch_size=config.batch_size, n_epochs=config.n_epochs, gamma=config.gamma,
               gae_lambda=config.gae_lambda, clip_range=config.clip_range,
               ent_coef=config.ent_coef, vf_coef=config.vf_coef,
               max_grad_norm=config.max_grad_norm, policy_kwargs=policy_kwargs,
               tensorboard_log=None if tensorboard_log is None else str(tensorboard_log),
               seed=config.seed if seeded else None, device="cpu", verbose=0)


def train_ppo(plant: PlantParams, decision: dp.DecisionParams, config: PPOConfig,
              run_dir: Path, progress_bar: bool = False, snapshots: Sequence[int] = ()
              ) -> PPOController:
    """Train SB3 PPO for ``config.total_timesteps`` env steps; save ``run_dir/ppo_model.zip``.

    ``snapshots``: env-step budgets at which the model is also saved
    (:class:`SnapshotCallback`; each at most ``total_timesteps``). TensorBoard logs go to
    ``run_dir/tb``. Returns the trained controller; its ``training_curve`` holds the
    per-rollout error / time-in-target of the training plates, its ``training`` the env
    steps trained and the wall time (also recorded in the saved model).
    """
    run_dir = Path(run_dir)
    if any(not 1 <= int(b) <= config.total_timesteps for b in snapshots):
        raise ValueError(f"snapshots={list(snapshots)!r} must lie in [1, total_timesteps="
                         f"{config.total_timesteps}]")
    run_dir.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        t_start = time.perf_counter()
        model = make_model(plant, decision, config, run_dir / TB_DIRNAME)
        metrics = TrainingMetricsCallback()
        callbacks: list[BaseCallback] = [metrics]
        if snapshots:
            callbacks.append(SnapshotCallback(snapshots, run_dir, config, t_start))
        model.learn(total_timesteps=config.total_timesteps, callback=callbacks,
                    log_interval=config.log_interval, tb_log_name="ppo",
                    progress_bar=progress_bar)
        training = {"env_steps": int(model.num_timesteps),
                    "wall_s": time.perf_counter() - t_start}
        save_model(model, run_dir / MODEL_FILE, config, training=training)
    finally:
        torch.set_num_threads(threads)
    controller = PPOController(model, training=training, config=config)
    controller.training_curve = list(metrics.curve)
    return controller


def save_model(model: BaseAlgorithm, path: Path, config: PPOConfig,
               training: Mapping[str, Any] | None = None) -> Path:
    """Save an SB3 model atomically (written to memory, then :func:`atomic_write_bytes`),
    with :data:`RECORD_FILE` (``config`` as JSON, and ``training``: ``env_steps`` and
    ``wall_s`` of its training, when given) added to SB3's zip."""
    buf = io.BytesIO()
    model.save(buf)
    record = {"format": RECORD_FORMAT, "version": RECORD_VERSION,
              "ppo": plaindata.to_plain(config, "ppo")}
    if training is not None:
        record["training"] = {"env_steps": int(training["env_steps"]),
                              "wall_s": float(training["wall_s"])}
    with zipfile.ZipFile(buf, mode="a") as archive:
        archive.writestr(RECORD_FILE, json.dumps(record, indent=1, sort_keys=True))
    return atomic_write_bytes(path, buf.getvalue())


def read_training_record(data: bytes) -> dict[str, Any] | None:
    """The ``training`` entry (``env_steps``, ``wall_s``) of snnctl's record in the model zip
    ``data``; None when there is none, it is not well formed (an older model: its training
    is not known) or the zip is refused (:data:`MODEL_LIMITS`)."""
    try:
        archive = safezip.open_archive(data, MODEL_LIMITS)
        if RECORD_FILE not in archive.namelist():
            return None
        record = json.loads(safezip.read_member(archive, RECORD_FILE, MAX_RECORD_BYTES)
                            .decode("utf-8"))
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError,
            RecursionError):   # (ValueError: refused by the limits, not UTF-8, not JSON)
        return None
    return _training_entry(record)


def _training_entry(record: Any) -> dict[str, Any] | None:
    """The well-formed ``training`` entry of a parsed record, or None."""
    training = record.get("training") if isinstance(record, dict) else None
    if not isinstance(training, dict):
        return None
    steps, wall = training.get("env_steps"), training.get("wall_s")
    if not isinstance(steps, int) or isinstance(steps, bool) \
            or not isinstance(wall, (int, float)) or isinstance(wall, bool):
        return None
    return {"env_steps": steps, "wall_s": float(wall)}


def policy_bytes_limit(config: PPOConfig) -> int:
    """Largest :data:`POLICY_FILE` of a model of ``config``'s networks: its parameters at
    :data:`MAX_BYTES_PER_PARAMETER` each, plus :data:`TORCH_ARCHIVE_OVERHEAD_BYTES`."""
    return (parameter_count(config.net_arch_pi, config.net_arch_vf) * MAX_BYTES_PER_PARAMETER
            + TORCH_ARCHIVE_OVERHEAD_BYTES)


def read_model(data: bytes, path: Path, config: PPOConfig | None = None,
               plant: PlantParams | None = None,
               decision: dp.DecisionParams | None = None) -> PPO:
    """The PPO model of the zip ``data`` (read from ``path``), on the CPU; nothing unpickled.

    The architecture comes from the zip's :data:`RECORD_FILE` (or, for a zip without one, an
    older snnctl's, from ``config``); the weights from ``policy.pth``, read with
    ``torch.load(weights_only=True)`` and loaded strictly. SB3's ``data`` entry (cloudpickled
    objects) is never read. Sizes are checked before anything is decompressed or built
    (:func:`read_model_parts`). ``plant``/``decision`` set the spaces of the model's (unused)
    training env. Every problem is a :class:`~snnctl.common.io.CheckpointError` of ``path``.
    """
    return read_model_parts(data, path, config, plant, decision)[0]


def read_model_parts(data: bytes, path: Path, config: PPOConfig | None = None,
                     plant: PlantParams | None = None,
                     decision: dp.DecisionParams | None = None
                     ) -> tuple[PPO, PPOConfig, dict[str, Any] | None]:
    """:func:`read_model`, with the :class:`PPOConfig` the model was built from and its
    training record (:func:`read_training_record`).

    In this order: the zip's directory against :data:`MODEL_LIMITS` (only SB3's members and
    snnctl's record, each within its size and compression ratio, nothing decompressed); the
    record, read streamed within :data:`MAX_RECORD_BYTES`, and its config validated (network
    and buffer sizes within :mod:`~snnctl.baselines.ppo_config`'s limits); ``policy.pth``
    within :func:`policy_bytes_limit` of that config, read streamed and loaded as plain
    tensors; and only then a policy of the validated shape is built and the tensors loaded
    into it.
    """
    config, training, policy_bytes = _model_members(data, path, config)
    weights = safe_torch_load(policy_bytes, path, what=POLICY_FILE,
                              limits=TorchArchiveLimits(
                                  max_pickle_bytes=POLICY_PICKLE_BYTES,
                                  max_tensor_bytes=len(policy_bytes),
                                  max_total_bytes=len(policy_bytes)))
    if not isinstance(weights, dict) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in weights.items()):
        raise CheckpointError(path, f"{POLICY_FILE} is not a state dict of tensors")
    model = make_model(plant or PlantParams(), decision or dp.DecisionParams(), config,
                       seeded=False)
    try:
        model.policy.load_state_dict(weights, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(path, f"the policy weights do not fit the PPO config "
                                    f"(net_arch_pi={config.net_arch_pi}, net_arch_vf="
                                    f"{config.net_arch_vf}): {one_line(exc)[:300]}") from None
    return model, config, training


def _model_members(data: bytes, path: Path, config: PPOConfig | None
                   ) -> tuple[PPOConfig, dict[str, Any] | None, bytes]:
    """(the validated config, the training record, the bytes of ``policy.pth``) of the model
    zip ``data``; nothing else of it is decompressed (:func:`read_model_parts`)."""
    training = None
    try:
        archive = safezip.open_archive(data, MODEL_LIMITS)
        names = set(archive.namelist())
        if POLICY_FILE not in names:
            raise CheckpointError(path, f"not a stable-baselines3 model: no {POLICY_FILE} in "
                                        f"the zip")
        if RECORD_FILE in names:
            record = json.loads(safezip.read_member(archive, RECORD_FILE, MAX_RECORD_BYTES)
                                .decode("utf-8"))
            if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT \
                    or record.get("version") != RECORD_VERSION:
                raise CheckpointError(path, f"{RECORD_FILE} is not snnctl's PPO record format "
                                            f"{RECORD_FORMAT!r} version {RECORD_VERSION}")
            config = plaindata.from_plain(record.get("ppo"), PPOConfig, "ppo")
            training = _training_entry(record)
        elif config is None:
            raise CheckpointError(path, f"no {RECORD_FILE} (not written by snnctl) and no PPO "
                                        f"config given to rebuild its policy from")
        limit = policy_bytes_limit(config)
        declared = archive.getinfo(POLICY_FILE).file_size
        if declared > limit:
            raise CheckpointError(path, f"refused: {POLICY_FILE} declares {declared} bytes; "
                                        f"the networks of its config (net_arch_pi="
                                        f"{list(config.net_arch_pi)}, net_arch_vf="
                                        f"{list(config.net_arch_vf)}) need at most {limit}")
        return config, training, safezip.read_member(archive, POLICY_FILE, limit)
    except safezip.NotAZip as exc:
        raise CheckpointError(path, f"not a readable zip archive ({len(data)} bytes; "
                                    f"truncated, damaged or another kind of file: {exc})") \
            from None
    except safezip.ZipRefused as exc:
        raise CheckpointError(path, f"refused: {exc}") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError) as exc:
        raise CheckpointError(path, f"not a readable zip archive ({len(data)} bytes; truncated, "
                                    f"damaged or another kind of file: {one_line(exc)})") \
            from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise CheckpointError(path, f"{RECORD_FILE} is not JSON ({one_line(exc)})") from None
    except plaindata.PlainDataError as exc:
        raise CheckpointError(path, f"{RECORD_FILE}: {exc}") from None
