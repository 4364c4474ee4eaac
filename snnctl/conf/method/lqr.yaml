# @package _global_
# A row of +experiment=paper_comparison: discrete LQR (nothing to train).
defaults:
  - override /controller: lqr
