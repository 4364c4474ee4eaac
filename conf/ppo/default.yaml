# PPO hyperparameters (baselines.ppo.PPOConfig): SB3 defaults where they serve, tuned values
# documented in baselines/ppo.py.
defaults:
  - ppo_schema
  - _self_
