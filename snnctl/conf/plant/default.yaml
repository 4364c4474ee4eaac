# The default simulated plate (shared/spec/plant.md defaults). Any PlantParams field can be
# overridden: plant.delay_steps=2, plant.init_pos_m=[0.08,-0.06], plant.observer=lowpass ...
defaults:
  - /schema/plant/plate@_here_
  - _self_
