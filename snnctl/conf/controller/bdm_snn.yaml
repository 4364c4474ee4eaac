# The BDM-SNN learning online by R-STDP (snnctl.snn.config.BDMSNNConfig fields).
# The learning rule: controller.rule=snnctl (default) | braincog, or the group rule=braincog.
defaults:
  - bdm_snn_schema
  - _self_
name: bdm_snn
