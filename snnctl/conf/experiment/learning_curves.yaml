# @package _global_
# Learning curves at equal training budgets: PPO and the BDM-SNN (task=robust) trained
# on a plate up to the largest budget with a snapshot at each budget, every snapshot evaluated on
# the same evaluation seeds (5000 steps each, on the same plate; the SNN with learning on). One job
# per (method, plate, training seed); then the comparison writes <sweep dir>/report/ (summary.md,
# summary.csv, training.csv, learning_curves.png): time in target, sigma and falls against
# training env steps with CI bands over training seeds, the env steps to reach 0.9 time in target,
# training wall time and env steps/s.
#
#   snnctl -m +experiment=learning_curves hydra/launcher=joblib hydra.launcher.n_jobs=2
#   snnctl -m +experiment=learning_curves learning_curve.budgets=[5000,50000] seed='range(0,5)'
#
# Env steps are training environment steps summed over all plates (PPO trains on ppo.n_envs
# plates, the SNN on one). The SNN's recipe is +experiment=train_robust's (train.episode_steps);
# the training seed is the sweep's `seed`. Snapshots are kept in runs/train_cache.
defaults:
  - override /task: robust

steps: 5000              # each evaluation run
episode_steps: 0         # an evaluation is one episode (a fall restarts the plate)
plots: false
tb_every: 0
tb_scalar_every: 0
checkpoint_every: 0
progress: log
log_every: 0
train:
  episode_steps: 250
  cache_dir: ${hydra:runtime.cwd}/runs/train_cache
learning_curve:
  budgets: [5000, 20000, 100000, 500000]
  eval_seeds: [100, 101, 102, 103, 104]
  target_frac: 0.9

hydra:
  sweep:
    dir: multirun/learning_curves/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${controller.name}_${hydra:runtime.choices.plant}_s${seed}
  sweeper:
    params:
      controller: bdm_snn,ppo          # the method axis; bdm_snn first (the longer jobs)
      plant: turbulent,frictionless    # one panel each
      seed: range(0,3)                 # training seeds

report:                  # the comparison report written when the sweep ends
  out: report
  group_by: []
