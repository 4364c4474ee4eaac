# Real-rig mode: walls at the edge (the ball bounces instead of ending the episode).
defaults:
  - /schema/plant/plate@_here_
  - _self_
walls: true
