# @package controller
# The reference (BrainCog BDM-SNN) rule, fixed where it gives NaN: potentiation-only STDP,
# per-decision eligibility, z-scored row update.
rule: braincog
