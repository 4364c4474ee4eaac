"""Simulated ball-on-plate: parameters, the one physics step, observers, the decision problem
and the Gymnasium environments."""

from snnctl import ENV_ID
from snnctl.envs.ball_on_plate import BallOnPlateEnv, BallOnPlateVectorEnv, make_params
from snnctl.physics.batch import PlateBatch
from snnctl.physics.decision import DecisionParams, axis_reward, decode_action, discretise
from snnctl.physics.observer import ObserverState, observer_init, observer_update
from snnctl.physics.params import PlantParams
from snnctl.physics.plant import (
    NoiseStreams,
    PlantState,
    StepNoise,
    initial_state,
    measure,
    plant_step,
)

__all__ = [
    "ENV_ID", "BallOnPlateEnv", "BallOnPlateVectorEnv", "PlateBatch", "make_params",
    "DecisionParams", "axis_reward", "decode_action", "discretise", "ObserverState",
    "observer_init", "observer_update", "PlantParams", "NoiseStreams", "PlantState",
    "StepNoise", "initial_state", "measure", "plant_step",
]
