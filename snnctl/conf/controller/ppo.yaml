# The PPO baseline: trained in mode=ppo, or loaded from checkpoint=RUN_DIR elsewhere.
defaults:
  - ppo_schema
  - _self_
name: ppo
