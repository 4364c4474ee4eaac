# Gymnasium's CartPole-v1, unmodified (snnctl.envs.cartpole.CartPoleEnvParams): the plant of
# +experiment=cartpole (with task=cartpole).
defaults:
  - /schema/plant/cartpole@_here_
  - _self_
