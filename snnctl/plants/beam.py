"""A one-axis ball-and-beam: the plate's physics on the x axis only.

The whole plant kind is this module and ``conf/plant/beam.yaml`` (``kind: beam``): it is the
plate with one axis (``PlantParams.axes = 1``: the ball stays on the beam at y = target, a y
command is never applied), so it inherits the plate's env, reward and figures, and names one
axis where the plate names two — its trajectory has no y columns, its metrics no y metrics,
its figures one panel, and a spiking controller runs one network on it.
"""

from __future__ import annotations

from typing import ClassVar

from snnctl.metrics import required_metric_keys
from snnctl.plants.plate import PlatePlant, plate_columns

BEAM_AXES = ("x",)
"""The beam's one axis."""


class BeamPlant(PlatePlant):
    """The ball-and-beam (module docstring)."""

    name: ClassVar[str] = "beam"
    axis_names: ClassVar[tuple[str, ...]] = BEAM_AXES
    columns: ClassVar[tuple[str, ...]] = plate_columns(BEAM_AXES)
    metric_keys: ClassVar[tuple[str, ...]] = required_metric_keys(BEAM_AXES)
    plant_axes: ClassVar[int] = 1
