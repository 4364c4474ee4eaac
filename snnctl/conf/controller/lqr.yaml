# Discrete LQR with servo lag and delay states (snnctl.baselines.classical.LQRConfig).
defaults:
  - lqr_schema
  - _self_
name: lqr
