# @package _global_
# A row of +experiment=paper_comparison: the BDM-SNN on the paper's task, learning online from
# fresh weights during the scored steps (no training before them: the paper's protocol).
defaults:
  - override /controller: bdm_snn
  - override /task: paper
train:
  steps: 0
