# @package _global_
# A row of +experiment=paper_comparison: the BDM-SNN on task=robust, trained first by the
# +experiment=train_robust recipe (comparison.matched_steps env steps on the run's plate in
# 250-step episodes, seed train.seed = 42; kept in train.cache_dir), then scored with learning on.
defaults:
  - override /controller: bdm_snn
  - override /task: robust
train:
  steps: ${comparison.matched_steps}
  episode_steps: 250
