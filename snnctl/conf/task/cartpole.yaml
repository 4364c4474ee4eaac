# Gymnasium's CartPole-v1, unmodified, as a task of one BDM-SNN (
# snnctl.tasks.cartpole.CartPoleParams, whose defaults are the values): Barto, Sutton &
# Anderson's 3 x 3 x 6 x 3 = 162 BOXES over (x, x_dot, theta, theta_dot) with the edges
# +-0.8 m, +-0.5 m/s, 0 / +-1 / +-6 deg, +-50 deg/s; two actions (push left / right); the
# failure signal as the reward (-1 when the pole falls or the cart leaves the track, else 0)
# for the TD critic (reward: env gives the env's +1 per step instead).
defaults:
  - /schema/task/cartpole@_here_
  - _self_
