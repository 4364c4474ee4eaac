# The BDM-SNN learning online by R-STDP (snnctl.snn.config.BDMSNNConfig fields).
# The learning rule: controller.rule=snnctl (default) | braincog, or the group rule=braincog.
defaults:
  - /schema/controller/bdm_snn@_here_
  - _self_
name: bdm_snn
