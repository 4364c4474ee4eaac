# @package _global_
# Train the BDM-SNN on the robust task: 100,000 environment steps on one plate
# (the plate given on the command line: plant=turbulent, plant=frictionless, ...), in
# 250-step (5 s) episodes from random starts, R-STDP on; then the run folder is the
# checkpoint of an evaluation:
#
#   snnctl +experiment=train_robust plant=turbulent seed=S
#   snnctl checkpoint=runs/.../RUN task=robust plant=turbulent seed=S2      # learning on
#   snnctl checkpoint=runs/.../RUN task=robust plant=turbulent seed=S2 controller.learn=false
defaults:
  - override /task: robust

steps: 100000
episode_steps: 250
checkpoint_every: 10000
tb_every: 5000
tb_scalar_every: 100
progress: log
log_every: 10000
