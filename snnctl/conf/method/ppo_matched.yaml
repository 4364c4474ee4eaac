# @package _global_
# A row of +experiment=paper_comparison: PPO with the SNN's training budget
# (comparison.matched_steps), seed 42, evaluated deterministically.
defaults:
  - override /controller: ppo
ppo:
  total_timesteps: ${comparison.matched_steps}
