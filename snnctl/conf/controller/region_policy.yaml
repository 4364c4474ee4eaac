# A fixed policy over the discrete states (accelerate toward the target).
defaults:
  - /schema/controller/region_policy@_here_
  - _self_
name: region_policy
