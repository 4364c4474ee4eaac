# The BDM-SNN learning online by R-STDP (snnctl.snn.config.BDMSNNConfig fields).
defaults:
  - bdm_snn_schema
  - _self_
name: bdm_snn
