# A frictionless plate: no rolling resistance (no dead zone), no viscous loss.
defaults:
  - /schema/plant/plate@_here_
  - _self_
rolling_resistance: 0.0
viscous_friction: 0.0
