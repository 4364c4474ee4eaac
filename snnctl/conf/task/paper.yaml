# The paper's per-axis decision problem (snnctl.physics.decision.DecisionParams): five regions of
# the error split by direction (9 states; 10 with the target split too), two actions, the
# shaped reward, the decoder's tilt per region. The default task.
# The state space follows the controller's `state_space` when it has one.
defaults:
  - /schema/task/plate@_here_
  - _self_
state_space: ${oc.select:controller.state_space,9}
