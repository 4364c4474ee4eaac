# PD on measured position and observed velocity (snnctl.baselines.classical.PDConfig).
defaults:
  - /schema/controller/pd@_here_
  - _self_
name: pd
