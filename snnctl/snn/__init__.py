"""The spiking BDM-SNN: LIF neurons, masked signed projections, the network, R-STDP rules."""

from .bdm import BDMSNN, Decision, POPULATIONS, PROJECTIONS, PopulationSpec, ProjectionSpec
from .config import BDMSNNConfig
from .lif import LIF, LIFParams, LIFState, lif_closed_form, lif_init, lif_step
from .projections import PlasticProjection, Projection, make_mask
from .rstdp import BraincogRSTDP, RSTDPRule, SnnctlRSTDP, make_rule

__all__ = [
    "BDMSNN", "Decision", "POPULATIONS", "PROJECTIONS", "PopulationSpec", "ProjectionSpec",
    "BDMSNNConfig", "LIF", "LIFParams", "LIFState", "lif_closed_form", "lif_init", "lif_step",
    "PlasticProjection", "Projection", "make_mask", "BraincogRSTDP", "RSTDPRule",
    "SnnctlRSTDP", "make_rule",
]
