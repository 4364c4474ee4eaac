# PPO hyperparameters (snnctl.baselines.ppo_config.PPOConfig): SB3 defaults where they serve, tuned
# values documented in snnctl.baselines/ppo_config.py.
defaults:
  - /schema/ppo/default@_here_
  - _self_
