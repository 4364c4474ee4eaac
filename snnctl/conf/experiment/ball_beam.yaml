# @package _global_
# The BDM-SNN on a one-axis ball-and-beam: the paper's task, one network, online
# from fresh weights for 5000 steps, with the plate's metrics.
#
#   snnctl +experiment=ball_beam seed=S
defaults:
  - override /plant: beam
