# Metrics parameters (docs/reference/metrics.md); fs_hz and the target half width follow the run.
defaults:
  - /schema/eval/default@_here_
  - _self_
