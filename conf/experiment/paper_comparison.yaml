# @package _global_
# The paper's comparison, end to end: the BDM-SNN (learning online from fresh weights), PPO
# (trained once with its seed, 42, then evaluated deterministically) and LQR, each over 10
# evaluation seeds on the turbulent plate, 5000 steps (100 s) per run; then the comparison
# writes <sweep dir>/report/ (summary.md, summary.csv, figures).
#
#   snnctl -m +experiment=paper_comparison
defaults:
  - override /plant: turbulent

steps: 5000
progress: log
ppo_cache_dir: ${hydra:runtime.cwd}/runs/ppo_cache

hydra:
  sweep:
    dir: multirun/paper_comparison/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${controller.name}_s${seed}
  sweeper:
    params:
      controller: bdm_snn,ppo,lqr
      seed: range(0,10)
  callbacks:
    compare:
      _target_: snnctl.cli.CompareOnMultirunEnd
      out: report
