"""snnctl: spiking basal-ganglia controllers (BDM-SNN) that learn online by R-STDP.

Importing the package registers the Gymnasium environment :data:`ENV_ID` (by entry point:
nothing of the simulator is imported until ``gymnasium.make`` builds one).
"""

import gymnasium as _gym

__version__ = "0.1.0"

ENV_ID = "snnctl/BallOnPlate-v0"
"""The Gymnasium id of the simulated ball-on-plate (:class:`snnctl.envs.BallOnPlateEnv`)."""
ENV_MAX_EPISODE_STEPS = 5000
"""Its episodes' length: 5000 control periods (100 s at 50 Hz), as in the paper."""

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="snnctl.envs.ball_on_plate:BallOnPlateEnv",
                  vector_entry_point="snnctl.envs.ball_on_plate:BallOnPlateVectorEnv",
                  max_episode_steps=ENV_MAX_EPISODE_STEPS)
