# @package _global_
# The paper's comparison at equal training budgets, end to end. Five rows (the
# `method` configs, conf/method/), each over the same 10 evaluation seeds on the turbulent plate,
# 5000 steps (100 s) per run, the metrics over the last half:
#   lqr              discrete LQR (no training);
#   ppo              PPO trained once, seed 42, 500k env steps, then deterministic (the paper's);
#   ppo_matched      PPO trained with the SNN's budget, 100k env steps;
#   bdm_snn_online   the BDM-SNN on task=paper, learning online from fresh weights during the
#                    scored steps (the paper's protocol);
#   bdm_snn_trained  the BDM-SNN on task=robust, trained by the +experiment=train_robust recipe
#                    (100k env steps in 250-step episodes, seed 42), then scored with learning on.
# Trained controllers are kept in runs/ppo_cache and runs/train_cache (trained once, reused by
# later sweeps). Then the comparison writes <sweep dir>/report/ (summary.md, summary.csv,
# figures); every row states its training env steps and wall time.
#
#   snnctl -m +experiment=paper_comparison hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - override /plant: turbulent

steps: 5000
progress: log
ppo_cache_dir: ${hydra:runtime.cwd}/runs/ppo_cache
train:
  cache_dir: ${hydra:runtime.cwd}/runs/train_cache
comparison:
  ppo_steps: 500000      # the paper's PPO
  matched_steps: 100000  # the SNN's budget (train_robust), given to PPO too

hydra:
  sweep:
    dir: multirun/paper_comparison/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra:runtime.choices.method}_s${seed}
  sweeper:
    params:
      seed: range(0,10)   # outermost: the first seed's jobs train every row's controller
      +method: lqr,ppo,ppo_matched,bdm_snn_online,bdm_snn_trained

report:                  # the comparison report written when the sweep ends
  out: report
  group_by: [method]
