# A fixed policy over the discrete states (accelerate toward the target).
defaults:
  - region_policy_schema
  - _self_
name: region_policy
