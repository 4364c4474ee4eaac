# The controller (default: the BDM-SNN, learning online) on the simulated plate.
name: sim
