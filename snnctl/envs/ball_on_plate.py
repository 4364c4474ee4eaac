"""Gymnasium environments of the simulated ball-on-plate: one plate, and N plates at once.

Both are thin wrappers around :class:`PlateBatch`, which owns the state of B plates and calls
the one physics step (:func:`snnctl.physics.plant.plant_step`), the one observer and the one
decision problem. The single env is a batch of one.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding

from snnctl import ENV_MAX_EPISODE_STEPS
from snnctl.envs.render import render_plate
from snnctl.physics import decision as dp
from snnctl.physics.batch import PlateBatch, spaces_of
from snnctl.physics.params import PlantParams
from snnctl.physics.state_io import plate_batch_from_data, plate_batch_to_data

DEFAULT_MAX_EPISODE_STEPS = ENV_MAX_EPISODE_STEPS
"""Episode length: 5000 control periods (100 s at 50 Hz), as in the paper."""
def make_params(kwargs: dict[str, Any], params: PlantParams | None = None,
                decision: dp.DecisionParams | None = None
                ) -> tuple[PlantParams, dp.DecisionParams]:
    """Plant and decision parameters from env keywords, on top of optional base objects.

    Unknown keyword names raise ``ValueError`` listing the allowed ones.
    """
    plant_names = set(PlantParams.field_names())
    decision_names = set(dp.DecisionParams.__dataclass_fields__)
    unknown = sorted(set(kwargs) - plant_names - decision_names)
    if unknown:
        raise ValueError(f"unknown keyword(s) {unknown}; allowed: PlantParams fields "
                         f"{sorted(plant_names)} and DecisionParams fields "
                         f"{sorted(decision_names)}")
    plant_kw = {k: v for k, v in kwargs.items() if k in plant_names}
    decision_kw = {k: v for k, v in kwargs.items() if k in decision_names}
    plant = (params or PlantParams()).replace(**plant_kw)
    dec = (decision or dp.DecisionParams()).replace(**decision_kw)
    return plant, dec


class BallOnPlateEnv(gym.Env):
    """A ball rolling on a plate tilted about two axes by two servos.

    ## Action space
    ``Box(-1, 1, (2,), float32)``: the tilt command of the x and y axes as a fraction of
    ``max_tilt_rad`` (default 0.10 rad). A positive tilt accelerates the ball toward +.
    The command takes effect after ``delay_steps`` control periods through a servo with lag,
    rate limit and dead band.

    ## Observation space
    ``Box`` float32 ``[x_m, y_m, vx_m_s, vy_m_s]``: the touch-screen position (noisy,
    quantised; bounds +-2*half_width_m) and the observer's velocity estimate (bounds +-5 m/s).

    ## Rewards
    The sum over the two axes of the paper's shaped per-axis reward
    (:mod:`snnctl.physics.decision`): +reward_target in the target region, +reward_toward when the
    error shrank, -penalty_away_near/-penalty_away_far when it did not, -penalty_fail when the
    ball leaves the movement space. ``info["axis_reward"]`` gives the per-axis values.

    ## Starting state
    Ball at rest (``init_vel_max_m_s=0``) at ``init_pos_m``, or, when None, per axis at
    |error| uniform in [``init_pos_min_m``, ``init_pos_max_m``] with a random sign; plate level.

    ## Episode end
    Terminated when the ball leaves |x| or |y| > ``half_width_m`` (not with ``walls=True``).
    Truncated after 5000 steps (``max_episode_steps`` of the registration).

    ## Arguments
    Any :class:`~snnctl.envs.PlantParams` field and any
    :class:`~snnctl.physics.decision.DecisionParams` field as a keyword, e.g.
    ``gymnasium.make("snnctl/BallOnPlate-v0", delay_steps=2, observer="lowpass")``, or
    ``params=PlantParams(...)`` / ``decision=DecisionParams(...)`` objects;
    ``render_mode="rgb_array"`` draws the plate from above.

    ## Info
    ``pos_m``, ``vel_m_s`` (true state), ``tilt_rad`` (servo angle), ``cmd_rad`` (sent
    command), ``t_s``, ``state`` (per-axis discrete state), ``axis_reward``, ``in_target``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, render_mode: str | None = None, params: PlantParams | None = None,
                 decision: dp.DecisionParams | None = None, **kwargs: Any):
        self.params, self.decision = make_params(kwargs, params, decision)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is not supported; allowed: "
                             f"{self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        self.observation_space, self.action_space = spaces_of(self.params)
        self.batch = PlateBatch(self.params, self.decision, 1)
        self._needs_reset = True

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode. ``options`` may give ``init_pos_m`` / ``init_vel_m_s``."""
        super().reset(seed=seed)
        options = options or {}
        pos = options.get("init_pos_m")
        vel = options.get("init_vel_m_s")
        for name, val in (("init_pos_m", pos), ("init_vel_m_s", vel)):
            if val is not None and (np.shape(val) != (2,) or not np.all(np.isfinite(val))):
                raise ValueError(f"options[{name!r}]={val!r} must be a finite pair (x, y)")
        self.batch.reset(np.array([0]), generators=[self.np_random],
                         init_pos_m=None if pos is None else np.asarray(pos)[None],
                         init_vel_m_s=None if vel is None else np.asarray(vel)[None])
        self._needs_reset = False
        return self.batch.observation()[0], self._info(np.zeros((1, 2)))

    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue this env bit for bit, as plain data (a snapshot:
        tensors, ints, dicts; :mod:`snnctl.physics.state_io`)."""
        return {"batch": plate_batch_to_data(self.batch), "needs_reset": self._needs_reset}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`get_state`; the env's ``np_random`` becomes the plate's stream.
        A state that does not fit this env (one plate, its parameters) is a ``ValueError``."""
        if not isinstance(state, dict) or set(state) != {"batch", "needs_reset"} \
                or not isinstance(state["needs_reset"], bool):
            raise ValueError("env state must be a dict of 'batch' (plate state) and "
                             "'needs_reset' (bool), as get_state() returns it")
        batch = plate_batch_from_data(state["batch"], self.params, self.decision)
        if batch.batch != 1:
            raise ValueError(f"env state holds {batch.batch} plates; this env has 1")
        self.batch = batch
        self._needs_reset = state["needs_reset"]
        self._np_random = self.batch.noise.generators[0]

    def _info(self, axis_reward: np.ndarray) -> dict[str, Any]:
        info = {k: v[0] for k, v in self.batch.info().items()}
        info["axis_reward"] = axis_reward[0]
        return info

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(1, 2)
        if not np.isfinite(a).all():
            raise ValueError(f"action={action!r} must be finite")
        # The batch clips the command to +-max_tilt_rad: the same numbers as clipping the
        # action to +-1 first (rounding is monotonic).
        axis_reward, failed = self.batch.step(a * self.params.max_tilt_rad)
        obs = self.batch.observation()[0]
        return obs, float(axis_reward.sum()), bool(failed[0]), False, self._info(axis_reward)

    def level(self, reason: str = "completed") -> bool:
        """What the run does the moment its loop stops stepping the plate, for ``reason``
        (a real plate's env sends LEVEL): a simulated plate needs nothing, and its state is
        left as it is. Returns True (it is as safe as it gets)."""
        return True

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return render_plate(self.batch.state.pos_m[0], self.params.target_m,
                            self.params.half_width_m, self.decision)


class BallOnPlateVectorEnv(gym.vector.VectorEnv):
    """N independent plates stepped in one array operation (not N Python envs).

    Plate i reproduces a single :class:`BallOnPlateEnv` reset with ``seed + i`` bit for bit.
    Autoreset: next-step (a plate that ended is reset by the following ``step`` call, which
    ignores its action and returns the first observation with reward 0).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50,
                "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, max_episode_steps: int = DEFAULT_MAX_EPISODE_STEPS,
                 render_mode: str | None = None, params: PlantParams | None = None,
                 decision: dp.DecisionParams | None = None, **kwargs: Any):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} must be an integer >= 1")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps={max_episode_steps!r} must be >= 1 or None")
        single = BallOnPlateEnv(render_mode=render_mode, params=params, decision=decision,
                                **kwargs)
        self.params, self.decision = single.params, single.decision
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.render_mode = render_mode
        self.single_observation_space = single.observation_space
        self.single_action_space = single.action_space
        self.observation_space = gym.vector.utils.batch_space(single.observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(single.action_space, num_envs)
        self.batch = PlateBatch(self.params, self.decision, num_envs)
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._seed: int | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset every plate; plate i is seeded with ``seed + i``."""
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(seed)
            gens = [seeding.np_random(seed + i)[0] for i in range(self.num_envs)]
        else:
            gens = [seeding.np_random()[0] for _ in range(self.num_envs)]
        options = options or {}
        self.batch.reset(np.arange(self.num_envs), generators=gens,
                         init_pos_m=options.get("init_pos_m"),
                         init_vel_m_s=options.get("init_vel_m_s"))
        self._autoreset[:] = False
        return self.batch.observation(), self._info(np.zeros((self.num_envs, 2)))

    def _info(self, axis_reward: np.ndarray) -> dict[str, Any]:
        info = self.batch.info()
        info["axis_reward"] = axis_reward
        return info

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 2)
        if not np.isfinite(a).all():
            raise ValueError("actions must be finite")
        resetting = np.flatnonzero(self._autoreset)
        # The batch clips the command to +-max_tilt_rad (as clipping the actions to +-1).
        axis_reward, failed = self.batch.step(a * self.params.max_tilt_rad,
                                              active=~self._autoreset)
        if resetting.size:
            self.batch.reset(resetting)
            axis_reward[resetting] = 0.0
        terminated = failed.copy()
        terminated[resetting] = False
        if self.max_episode_steps is not None:
            truncated = (self.batch.steps >= self.max_episode_steps) & ~terminated
        else:
            truncated = np.zeros(self.num_envs, dtype=bool)
        self._autoreset = terminated | truncated
        return (self.batch.observation(), axis_reward.sum(axis=1), terminated, truncated,
                self._info(axis_reward))

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return np.stack([render_plate(self.batch.state.pos_m[i], self.params.target_m,
                                      self.params.half_width_m, self.decision)
                         for i in range(self.num_envs)])
