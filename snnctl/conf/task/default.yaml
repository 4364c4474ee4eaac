# The default task: the paper's (task=paper). Kept so that task=default still works.
defaults:
  - paper
  - _self_
