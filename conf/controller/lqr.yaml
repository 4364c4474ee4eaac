# Discrete LQR with servo lag and delay states (baselines.classical.LQRConfig).
defaults:
  - lqr_schema
  - _self_
name: lqr
