"""Plant kinds (:mod:`snnctl.plants.base`): the plate (:mod:`.plate`), the one-axis ball-and-beam
(:mod:`.beam`) and CartPole (:mod:`.cartpole`)."""

from snnctl.plants.base import PLANTS, Plant, PlotJob, plant_of

__all__ = ["PLANTS", "Plant", "PlotJob", "plant_of"]
