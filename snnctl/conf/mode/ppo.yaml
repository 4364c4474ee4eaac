# @package _global_
# Train the stable-baselines3 PPO baseline on the simulated plate, then evaluate it
# (deterministic) for `steps` steps on the same plate, seeds and disturbances.
defaults:
  - override /controller: ppo
mode:
  name: ppo
