# PD on measured position and observed velocity (snnctl.baselines.classical.PDConfig).
defaults:
  - pd_schema
  - _self_
name: pd
