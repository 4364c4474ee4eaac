# Metrics parameters (shared/spec/metrics.md); fs_hz and the target half width follow the run.
defaults:
  - eval_schema
  - _self_
