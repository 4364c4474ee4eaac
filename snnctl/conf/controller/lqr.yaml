# Discrete LQR with servo lag and delay states (snnctl.baselines.classical.LQRConfig).
defaults:
  - /schema/controller/lqr@_here_
  - _self_
name: lqr
