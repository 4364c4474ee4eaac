# Real-rig mode: walls at the edge (the ball bounces instead of ending the episode).
defaults:
  - plant_schema
  - _self_
walls: true
