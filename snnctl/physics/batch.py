"""The state of B simulated plates, stepped together: the one physics step
(:func:`snnctl.physics.plant.plant_step`), the sensor, the observer and the per-axis reward
(:mod:`snnctl.physics.decision`) of every plate in one compiled call. The Gymnasium envs
(:mod:`snnctl.envs.ball_on_plate`) and PPO's vector env wrap it; the single env is a batch of
one."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium import spaces

from snnctl.physics import decision as dp
from snnctl.physics import kernels as kn
from snnctl.physics.compiled import PARALLEL_MIN_PLATES, kernels_ready, register_group, run_kernel
from snnctl.physics.observer import (
    ObserverState,
    observer_constants,
    observer_init,
    observer_update,
)
from snnctl.physics.params import PlantParams
from snnctl.physics.plant import (
    NoiseStreams,
    PlantState,
    StepNoise,
    initial_state,
    initial_state_per_plate,
    measure,
    plant_constants,
    plant_step,
)

BATCH_GROUP = "batch"
"""The compiled group of a plate batch's step (:func:`snnctl.physics.compiled.kernels_ready`)."""
THREADED_GROUP = "threaded batch"
"""The compiled group of the threaded batch step (large batches)."""
OBS_POS_BOUND_FACTOR = 2.0
"""Observation bound on the measured position, in half widths (a failing ball overshoots)."""
OBS_VEL_BOUND_M_S = 5.0
"""Observation bound on the estimated velocity; estimates are clipped to it."""



def _with_rows(old: np.ndarray, rows: np.ndarray, new: np.ndarray) -> np.ndarray:
    """A copy of ``old`` whose ``rows`` are ``new`` (the old array stays as it was)."""
    out = np.array(old)
    out[rows] = new
    return out


class PlateBatch:
    """State, noise, observer and reward bookkeeping of B simulated plates (batch first)."""

    def __init__(self, params: PlantParams, decision: dp.DecisionParams, batch: int):
        if batch < 1:
            raise ValueError(f"batch={batch!r} must be >= 1")
        self.params = params
        self.decision = decision
        self.batch = int(batch)
        self.target = np.asarray(params.target_m, dtype=np.float64)
        placeholder = [np.random.default_rng(0) for _ in range(self.batch)]
        self.noise = NoiseStreams(params, placeholder)
        self.state: PlantState = initial_state(params, np.random.default_rng(0), self.batch)
        self.obs_state: ObserverState = observer_init(params, self.batch)
        self.pos_meas = self.state.pos_m.copy()
        self.prev_error = np.zeros((self.batch, 2))
        self.last_cmd = np.zeros((self.batch, 2))
        self.steps = np.zeros(self.batch, dtype=np.int64)

    # ---------------------------------------------------------------------------------
    def reset(self, plates: np.ndarray, generators: Sequence | None = None,
              init_pos_m: np.ndarray | None = None,
              init_vel_m_s: np.ndarray | None = None) -> None:
        """Start new episodes on ``plates`` (indices); draws come from each plate's stream.

        ``generators`` (one per plate in ``plates``) replace the plates' generators first.
        """
        plates = np.asarray(plates, dtype=np.int64)
        if plates.size == 0:
            return
        if generators is not None:
            for plate, gen in zip(plates, generators):
                self.noise.set_generator(int(plate), gen)
        self.noise.discard(plates)
        p, k = self.params, len(plates)
        rngs = [self.noise.generators[int(plate)] for plate in plates]
        fresh = initial_state_per_plate(p, rngs, init_pos_m, init_vel_m_s)
        self.state = PlantState(*(_with_rows(old, plates, new)
                                  for old, new in zip(self.state, fresh)))
        # The first reading, each plate drawing from its own stream after its start.
        draws = (np.stack([rng.standard_normal(size=2) for rng in rngs])
                 if p.pos_noise_std_m > 0 else np.zeros((k, 2)))
        meas = measure(fresh, p, StepNoise(kick_m_s=np.zeros((k, 2)), meas_std_normal=draws))
        first = observer_update(observer_init(p, k), meas, np.zeros((k, 2)), p)
        self.obs_state = ObserverState(*(_with_rows(old, plates, new)
                                         for old, new in zip(self.obs_state, first)))
        self.last_cmd[plates] = 0.0
        self.steps[plates] = 0
        self.pos_meas[plates] = meas
        self.prev_error[plates] = meas - self.target
        if p.axes == 1:
            self._pin_beam()

    def _pin_beam(self) -> None:
        """A ball-and-beam (``axes=1``): the y axis at rest on the target, nothing commanded
        (the plate's random draws are made as usual, so each stream stays the plate's)."""
        s, o, ty = self.state, self.obs_state, self.target[1]
        s.pos_m[:, 1], s.vel_m_s[:, 1], s.tilt_rad[:, 1] = ty, 0.0, 0.0
        s.cmd_queue_rad[:, :, 1], s.applied_cmd_rad[:, 1] = 0.0, 0.0
        o.est[:, 1, :] = (ty, 0.0, 0.0)
        o.cmd_queue_rad[:, :, 1] = 0.0
        self.pos_meas[:, 1], self.prev_error[:, 1], self.last_cmd[:, 1] = ty, 0.0, 0.0

    # ---------------------------------------------------------------------------------
    def step(self, cmd_rad: np.ndarray, active: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """Advance every plate one control period; returns (axis_reward (B,2), failed (B,)).

        ``cmd_rad`` (B, 2) is clipped to +-``max_tilt_rad``. Plates outside ``active`` (B,)
        bool draw no noise (they are about to be reset), so each plate's random stream depends
        on its own history only. Runs the compiled period (:func:`kernels.batch_serial`; from
        :data:`PARALLEL_MIN_PLATES` plates it or :func:`kernels.batch_parallel`, whichever is
        faster: :func:`compiled.run_kernel`): noise, plant, sensor and observer in one call;
        where numba cannot run, the NumPy twins of the same steps one after the other (the
        same numbers).
        """
        n = self.batch
        if not kernels_ready(THREADED_GROUP if n >= PARALLEL_MIN_PLATES else BATCH_GROUP):
            return self._step_reference(cmd_rad, active)
        cmd = np.ascontiguousarray(cmd_rad, dtype=np.float64)
        act = (np.ones(n, dtype=bool) if active is None
               else np.ascontiguousarray(active, dtype=bool))
        s, o, nz = self.state, self.obs_state, self.noise
        new = PlantState(pos_m=np.empty((n, 2)), vel_m_s=np.empty((n, 2)),
                         tilt_rad=np.empty((n, 2)), cmd_queue_rad=np.empty_like(s.cmd_queue_rad),
                         applied_cmd_rad=np.empty((n, 2)), t_s=np.empty(n),
                         vib_phase_rad=s.vib_phase_rad, failed=np.empty(n, dtype=bool))
        obs = ObserverState(est=np.empty_like(o.est), cmd_queue_rad=np.empty_like(o.cmd_queue_rad),
                            started=np.empty(n, dtype=bool))
        meas, last_cmd = np.empty((n, 2)), np.empty((n, 2))
        for _ in range(2):  # a second time after a refill of exhausted noise buffers
            # (the kernel never reads the state's applied command: new's array stands in)
            code = run_kernel(kn.batch_serial, kn.batch_parallel, n,
                              (*s[:4], new.applied_cmd_rad, *s[5:]), tuple(o),
                              (nz._index, nz._kick, nz._meas),
                              (cmd, act, plant_constants(self.params),
                               observer_constants(self.params)),
                              tuple(new), tuple(obs), (meas, last_cmd))
            if code != kn.NEEDS_REFILL:
                break
            nz.refill_due(act)
        if code:
            name = kn.BATCH_ARRAYS[code - 1]
            raise ValueError(f"{name} has the wrong shape for a batch of {n} plates")
        self.state, self.obs_state, self.pos_meas, self.last_cmd = new, obs, meas, last_cmd
        self.steps += 1
        if self.params.axes == 1:
            self._pin_beam()
        return self._reward(new.failed)

    def _step_reference(self, cmd_rad: np.ndarray, active: np.ndarray | None
                        ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` as the public functions' sequence (run here on their NumPy twins)."""
        p = self.params
        cmd = np.clip(np.asarray(cmd_rad, dtype=np.float64), -p.max_tilt_rad, p.max_tilt_rad)
        noise = self.noise.next(active)
        self.state = plant_step(self.state, cmd, p, noise)
        self.pos_meas = measure(self.state, p, noise)
        self.obs_state = observer_update(self.obs_state, self.pos_meas, cmd, p)
        self.last_cmd = cmd
        self.steps += 1
        if p.axes == 1:
            self._pin_beam()
        return self._reward(self.state.failed)

    def _reward(self, failed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The period's per-axis reward (:func:`decision.axis_reward`) and ``failed``."""
        error = self.pos_meas - self.target
        reward = dp.axis_reward(self.prev_error, error, failed[:, None], self.decision)
        if self.params.axes == 1:               # a ball-and-beam: the y axis is not controlled
            reward[:, 1] = 0.0
        self.prev_error = error
        return reward, failed

    # ---------------------------------------------------------------------------------
    def observation(self) -> np.ndarray:
        """(B, 4) float32 [x_m, y_m, vx_m_s, vy_m_s]: measured position, observed velocity."""
        bound = OBS_POS_BOUND_FACTOR * self.params.half_width_m
        obs = np.empty((self.batch, 4), dtype=np.float32)  # clipped in float64, then rounded
        np.minimum(np.maximum(self.pos_meas, -bound), bound, out=obs[:, :2])
        np.minimum(np.maximum(self.obs_state.est[..., 1], -OBS_VEL_BOUND_M_S),
                   OBS_VEL_BOUND_M_S, out=obs[:, 2:])
        return obs

    def discrete_state(self) -> np.ndarray:
        """(B, 2) per-axis discrete state of the controller's view (measured e, observed v)."""
        return dp.discretise(self.pos_meas - self.target, self.obs_state.est[..., 1],
                             self.decision)

    def info(self) -> dict[str, np.ndarray]:
        """Per-plate diagnostics, batch first."""
        in_target = np.abs(self.state.pos_m - self.target) <= self.decision.d_target_m
        return {
            "pos_m": self.state.pos_m.copy(),
            "vel_m_s": self.state.vel_m_s.copy(),
            "tilt_rad": self.state.tilt_rad.copy(),
            "cmd_rad": self.last_cmd.copy(),
            "t_s": self.state.t_s.copy(),
            "state": self.discrete_state(),
            "in_target": in_target.all(axis=1),
        }


def spaces_of(params: PlantParams) -> tuple[spaces.Box, spaces.Box]:
    pos_b = OBS_POS_BOUND_FACTOR * params.half_width_m
    high = np.array([pos_b, pos_b, OBS_VEL_BOUND_M_S, OBS_VEL_BOUND_M_S], dtype=np.float32)
    obs = spaces.Box(-high, high, dtype=np.float32)
    act = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    return obs, act


def _warm_batch(batch: int) -> None:
    """Run one step of a batch of ``batch`` default plates."""
    plates = PlateBatch(PlantParams(), dp.DecisionParams(), batch)
    plates.reset(np.arange(batch))
    plates.step(np.zeros((batch, 2)))


register_group(BATCH_GROUP, "the plate batch's kernel", (kn.batch_serial,),
               lambda: _warm_batch(1))
register_group(THREADED_GROUP, "the plate batch's threaded kernel", (kn.batch_parallel,),
               lambda: _warm_batch(PARALLEL_MIN_PLATES))
