# @package _global_
# A row of +experiment=paper_comparison: PPO with the paper's budget (comparison.ppo_steps),
# seed 42 (ppo.seed), evaluated deterministically.
defaults:
  - override /controller: ppo
ppo:
  total_timesteps: ${comparison.ppo_steps}
