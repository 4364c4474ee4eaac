# The paper's per-axis decision problem (snnctl.envs.decision.DecisionParams): target and
# near half widths, the velocity dead band, the shaped reward, the decoder's tilt per region.
# The state space follows the controller's `state_space` when it has one.
defaults:
  - task_schema
  - _self_
state_space: ${oc.select:controller.state_space,9}
