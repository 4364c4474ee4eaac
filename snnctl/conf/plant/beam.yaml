# A one-axis ball-and-beam: the plate's physics on the x axis only (the ball stays on the
# beam at y = target; the y command is ignored). One network controls it.
defaults:
  - /schema/plant/beam@_here_
  - _self_
axes: 1
