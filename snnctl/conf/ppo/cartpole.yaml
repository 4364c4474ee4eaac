# PPO on Gymnasium's CartPole-v1 (snnctl.baselines.ppo_cartpole; snnctl.baselines.ppo_config.PPOConfig fields):
# RL Baselines3 Zoo's tuned CartPole-v1 hyperparameters (its linear learning-rate and clip
# schedules taken at their starting values). The plate-only fields are unused.
defaults:
  - /schema/ppo/default@_here_
  - _self_
total_timesteps: 250000
n_envs: 8
n_steps: 32
batch_size: 256
gae_lambda: 0.8
gamma: 0.98
n_epochs: 20
ent_coef: 0.0
learning_rate: 0.001
clip_range: 0.2
