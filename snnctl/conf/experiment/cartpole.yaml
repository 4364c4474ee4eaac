# @package _global_
# The BDM-SNN on Gymnasium's CartPole-v1: one network learns online by R-STDP from
# fresh weights for up to 500 episodes; metrics.json has episode_returns and
# solved_at_episode (the first episode at which the mean of the last 100 returns is >= 475).
#
#   snnctl +experiment=cartpole seed=S
#   snnctl +experiment=cartpole controller=ppo seed=S      # SB3 PPO, scored by its training
defaults:
  - override /plant: cartpole
  - override /task: cartpole
  - override /controller: bdm_snn_cartpole
  - override /ppo: cartpole

episodes: 500
steps: 250000            # a bound: 500 episodes of at most 500 steps
checkpoint_every: 25000
tb_every: 0
tb_scalar_every: 100
progress: log
log_every: 10000
