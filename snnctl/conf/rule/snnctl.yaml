# @package controller
# snnctl's R-STDP: STDP potentiation and depression, an eligibility trace across decisions,
# dopamine with decay, bounded weights (snnctl.snn.config.BDMSNNConfig, rule fields).
rule: snnctl
