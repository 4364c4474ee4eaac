"""What a run is: :class:`RunSpec`, every setting of one run as typed objects (no Hydra).

The CLI (:mod:`snnctl.cli.app`) builds it from the composed config; the runner
(:mod:`snnctl.runs.session`) runs it; checkpoints (:mod:`snnctl.runs.checkpoint`) store it as
plain data.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from snnctl.metrics import MetricsParams
from snnctl.physics import decision as dp
from snnctl.physics.params import PlantParams

MODES = ("sim", "ppo", "serial")
"""What a run can be: the SNN (or any controller) on the simulator, PPO train+evaluate, or a
controller on a plate over a serial port."""
PROGRESS = ("auto", "bar", "log", "none")
"""Progress display: a bar on a terminal (auto), always a bar, periodic log lines, nothing."""


def _check_int(name: str, v: Any, low: int) -> None:
    if not isinstance(v, int) or isinstance(v, bool) or v < low:
        raise ValueError(f"{name}={v!r} must be an integer >= {low}")


@dataclass(frozen=True)
class TrainingSpec:
    """A training phase before the scored steps (``train.*``; :mod:`snnctl.experiments.training`).

    With ``steps`` > 0 the controller first learns for ``steps`` environment steps on the
    run's plate, in ``episode_steps``-step episodes from random starts, from fresh weights
    seeded ``seed`` (the recipe of ``+experiment=train_robust``); the scored ``steps`` of the
    run then start from the trained weights, and ``metrics.json`` states the training
    (``train_env_steps``, ``train_wall_s``). The trained controller is kept in ``cache_dir``
    by a hash of (controller, plant, task, controller config, recipe, seed), so that a sweep
    over evaluation seeds trains once and later sweeps reuse it (None: the run trains into its
    own folder, ``train/``). PPO is trained by its own budget, ``ppo.total_timesteps``.
    """

    steps: int = 0
    """Environment steps of training (0: no training phase)."""
    episode_steps: int = 250
    """Training episodes end after this many steps (5 s), the plate restarts from a new
    random start and the learner keeps its weights."""
    seed: int = 42
    """Seed of the training plate and of the fresh networks (the scored run has its own)."""
    cache_dir: str | None = None
    """Where trained controllers are kept and found again (None: in the run's folder)."""

    def __post_init__(self) -> None:
        _check_int("train.steps", self.steps, 0)
        _check_int("train.episode_steps", self.episode_steps, 1)
        _check_int("train.seed", self.seed, 0)


@dataclass(frozen=True)
class RunSpec:
    """Everything a run needs, as typed objects (no Hydra)."""

    mode: str = "sim"
    """What runs (:data:`MODES`): ``sim`` the simulated plant, ``ppo`` PPO trained then
    evaluated on it, ``serial`` a plate over a serial port (``serial.url``)."""
    seed: int = 0
    """Seeds the plant's random streams and the controller (row k of a BDM-SNN: ``seed + k``)."""
    steps: int = 5000
    """Control steps of the run (5000 at 50 Hz: 100 s); a bound when ``episodes`` is set."""
    episode_steps: int = 0
    """Simulation: steps per episode — after that many the plate restarts from a new random
    start and the learner keeps its weights (0: one episode per run, a new one only after a
    failure). Training for transfer uses short episodes, so that the far states the ball
    starts in are visited many times."""
    episodes: int = 0
    """Stop after this many episodes (0: after ``steps`` steps only; ``steps`` bounds it)."""
    plant_kind: str = "plate"
    """The kind of plant (``plant.kind``: :data:`snnctl.plants.PLANTS`), which owns the env,
    the trajectory row, the metrics and the figures of the run."""
    plant: Any = field(default_factory=PlantParams)
    """The plant's parameters (its kind's dataclass: :class:`~snnctl.physics.params.
    PlantParams` for the plate and the beam)."""
    task: Any = field(default_factory=dp.DecisionParams)
    """The task config: the plate's :class:`~snnctl.physics.decision.DecisionParams`, or
    another plant's (:class:`~snnctl.tasks.cartpole.CartPoleParams`)."""
    controller: str = "bdm_snn"
    """The controller kind (:data:`snnctl.controllers.CONTROLLERS`)."""
    controller_config: Any = None
    """The controller's own config dataclass (None for controllers without one)."""
    metrics: MetricsParams = field(default_factory=MetricsParams)
    serial: Any = None
    """:class:`snnctl.hardware.config.SerialConfig` for ``mode="serial"``."""
    ppo: Any = None
    """:class:`snnctl.baselines.ppo_config.PPOConfig` for ``mode="ppo"`` / ``controller="ppo"``."""
    checkpoint: str | None = None
    """Start the controller from this checkpoint (a run folder or a ``checkpoint.pt``)."""
    ppo_cache_dir: str | None = None
    """Where trained PPO models are kept by a hash of (plant, task, ppo config), so that a
    sweep over evaluation seeds trains PPO once (None: train in every run)."""
    checkpoint_every: int = 1000
    """Steps between periodic checkpoints (0: only at the end and on interrupt)."""
    tb_every: int = 500
    """Steps between TensorBoard weight histograms and spike rasters (0: never)."""
    tb_scalar_every: int = 10
    """Steps between TensorBoard scalars (0: never)."""
    log_every: int = 500
    """Steps between plain progress log lines when no progress bar is shown."""
    progress: str = "auto"
    """What a running run shows (:data:`PROGRESS`): ``auto`` a progress bar on a terminal and
    plain lines otherwise, ``bar``, ``log`` (a line every ``log_every`` steps), ``none``."""
    plots: bool = True
    """Write ``plots/`` at the end."""
    config_text: str = ""
    """The resolved config as YAML, recorded in TensorBoard and the checkpoint."""
    train: TrainingSpec = field(default_factory=TrainingSpec)
    """A training phase before the scored steps (:class:`TrainingSpec`; none by default)."""
    snapshot_steps: tuple[int, ...] = ()
    """After each of these steps the run saves a snapshot of its controller,
    ``snapshots/<step>/`` (a checkpoint of the controller at that step, loadable with
    ``checkpoint=``, and ``snapshot.json``: the step and the wall time so far)."""

    def __post_init__(self) -> None:
        _check_int("seed", self.seed, 0)        # (NumPy's seeds are non-negative)
        if self.mode not in MODES:
            raise ValueError(f"mode={self.mode!r} is unknown; allowed: {MODES}")
        if self.progress not in PROGRESS:
            raise ValueError(f"progress={self.progress!r} is unknown; allowed: {PROGRESS}")
        for name in ("steps",):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}={v!r} must be an integer >= 1")
        for name in ("episode_steps", "episodes", "checkpoint_every", "tb_every",
                     "tb_scalar_every", "log_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}={v!r} must be an integer >= 0")
        snaps = tuple(self.snapshot_steps)
        for v in snaps:
            _check_int("snapshot_steps entry", v, 1)
        if list(snaps) != sorted(set(snaps)) or (snaps and snaps[-1] > self.steps):
            raise ValueError(f"snapshot_steps={list(snaps)!r} must be increasing steps in "
                             f"[1, steps={self.steps}]")
        object.__setattr__(self, "snapshot_steps", snaps)
        if self.train.steps > 0 and self.mode != "sim":
            raise ValueError(f"train.steps={self.train.steps} applies to a controller that "
                             f"learns on the simulated plate (mode=sim); got mode={self.mode!r}")
        if self.episode_steps > 0 and self.mode == "serial":
            raise ValueError(f"episode_steps={self.episode_steps!r} applies to simulation only; "
                             f"a real plate's episodes end by serial.max_episode_steps")
