# The PPO baseline: trained in mode=ppo, or loaded from checkpoint=RUN_DIR elsewhere.
defaults:
  - /schema/controller/ppo@_here_
  - _self_
name: ppo
