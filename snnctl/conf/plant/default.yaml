# The default simulated plate (the defaults of docs/reference/physics.md). Any PlantParams field can be
# overridden: plant.delay_steps=2, plant.init_pos_m=[0.08,-0.06], plant.observer=lowpass ...
defaults:
  - /schema/plant/plate@_here_
  - _self_
