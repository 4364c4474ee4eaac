"""A fixed (non-learning) policy over the plate's per-axis discrete states.

Each axis takes the action ``policy[state]`` and the decoder's tilt of the state's region.
With the default policy (:func:`snnctl.physics.decision.correct_action`) this is the
hand-written reference of what the BDM-SNN should learn on the paper's task.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, cast

import numpy as np

from snnctl.controllers.base import Controller, ControllerKind
from snnctl.physics import decision as dp
from snnctl.physics.params import PlantParams
from snnctl.spec import RunSpec
from snnctl.tasks.plate import as_batch


class RegionPolicyController:
    """The fixed policy (module docstring); records the state of each axis."""

    name = "region_policy"

    def __init__(self, plant: PlantParams, decision: dp.DecisionParams,
                 policy: np.ndarray | None = None):
        self.plant = plant
        self.decision = decision
        states = np.arange(decision.n_states)
        self.policy = (dp.correct_action(states, decision) if policy is None
                       else np.asarray(policy, dtype=np.int64))
        if self.policy.shape != (decision.n_states,) or not np.isin(self.policy, (0, 1)).all():
            raise ValueError(f"policy={policy!r} must give action 0 or 1 for each of the "
                             f"{decision.n_states} states")
        self.target = np.asarray(plant.target_m, dtype=np.float64)
        self.last_state = np.zeros((0, 2), dtype=np.int64)
        """(B, 2) the states of the last :meth:`predict`."""

    def reset(self, batch: int = 1, seed: int | None = None) -> None:
        pass

    def predict(self, obs: np.ndarray) -> np.ndarray:
        o = as_batch(obs)
        state = dp.discretise(o[:, :2] - self.target, o[:, 2:], self.decision)
        self.last_state = state
        tilt = dp.decode_action(self.policy[state], state, self.decision)
        return np.clip(tilt / self.plant.max_tilt_rad, -1.0, 1.0)

    def observe(self, obs_next, env_reward, info, terminated) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.copy()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.policy = np.asarray(state["policy"], dtype=np.int64)


class RegionPolicyKind(ControllerKind):
    """``controller=region_policy``."""

    name: ClassVar[str] = "region_policy"
    plants: ClassVar[tuple[str, ...] | None] = ("plate",)

    def build(self, spec: RunSpec, run_dir: Path | None) -> Controller:
        return RegionPolicyController(spec.plant, spec.task)

    def record(self, controller: Controller) -> dict[str, np.ndarray]:
        return {"state": cast(RegionPolicyController, controller).last_state}


KIND = RegionPolicyKind()
"""The registered kind (:data:`snnctl.controllers.base.CONTROLLERS`)."""
