"""snnctl: spiking basal-ganglia controllers (BDM-SNN) that learn online by R-STDP.

Importing the package registers the Gymnasium environment ``snnctl/BallOnPlate-v0``.
"""

import gymnasium as _gym

__version__ = "0.1.0"


def _register() -> None:
    from snnctl.envs import ENV_ID
    from snnctl.envs.ball_on_plate import DEFAULT_MAX_EPISODE_STEPS

    if ENV_ID not in _gym.registry:
        _gym.register(
            id=ENV_ID,
            entry_point="snnctl.envs.ball_on_plate:BallOnPlateEnv",
            vector_entry_point="snnctl.envs.ball_on_plate:BallOnPlateVectorEnv",
            max_episode_steps=DEFAULT_MAX_EPISODE_STEPS,
        )


_register()
