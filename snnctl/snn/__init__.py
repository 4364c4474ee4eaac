"""The spiking BDM-SNN: LIF neurons, masked signed projections, the network, its backends and
the R-STDP rules."""

from snnctl.snn.bdm import BDMSNN
from snnctl.snn.config import BDMSNNConfig
from snnctl.snn.lif import LIFParams, LIFState, lif_closed_form, lif_init, lif_step
from snnctl.snn.plasticity import TraceParams
from snnctl.snn.projections import PlasticProjection, Projection, make_mask
from snnctl.snn.rstdp import BraincogRSTDP, RSTDPRule, SnnctlRSTDP, make_rule
from snnctl.snn.structure import (
    POPULATIONS,
    PROJECTIONS,
    Decision,
    PopulationSpec,
    ProjectionSpec,
    Traces,
)

__all__ = [
    "BDMSNN", "Decision", "POPULATIONS", "PROJECTIONS", "PopulationSpec", "ProjectionSpec",
    "Traces", "BDMSNNConfig", "LIFParams", "LIFState", "lif_closed_form", "lif_init",
    "lif_step", "TraceParams", "PlasticProjection", "Projection", "make_mask", "BraincogRSTDP",
    "RSTDPRule", "SnnctlRSTDP", "make_rule",
]
