"""The BDM-SNN's structure (its populations and projections, as tables) and what a decision
gives back, apart from the network module (:mod:`snnctl.snn.bdm`) so that the backends
(:mod:`snnctl.snn.backends`) read them without importing the network."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import torch

from snnctl.snn.plasticity import TraceParams
from snnctl.snn.projections import EXCITATORY, INHIBITORY


@dataclass(frozen=True)
class PopulationSpec:
    """A named population: its size from (ns, na) and the config field of its bias current."""

    name: str
    size_of: str
    """"ns", "ns*na", "na" or "2" (the STN's fixed two neurons)."""
    bias_field: str | None = None


@dataclass(frozen=True)
class ProjectionSpec:
    """One row of the projection table."""

    source: str
    target: str
    pattern: str
    sign: int
    weight_field: str
    """Config field holding the (initial) weight magnitude."""
    plastic: bool = False
    dopamine_sign: int = 0
    """+1: reward potentiates (D1), -1: reward depresses (D2); 0 for fixed projections."""
    w_max_field: str = "w_max"
    """Config field of the upper weight bound (plastic projections; the lower is w_min)."""

    @property
    def name(self) -> str:
        return f"{self.source}_{self.target}"


POPULATIONS: tuple[PopulationSpec, ...] = (
    PopulationSpec("DLPFC", "ns"),
    PopulationSpec("StrD1", "ns*na"),
    PopulationSpec("StrD2", "ns*na"),
    PopulationSpec("STN", "2"),
    PopulationSpec("GPe", "na", "gpe_bias"),
    PopulationSpec("GPi", "na", "gpi_bias"),
    PopulationSpec("Th", "na"),
    PopulationSpec("PM", "na"),
)

EXC, INH = EXCITATORY, INHIBITORY
PROJECTIONS: tuple[ProjectionSpec, ...] = (
    ProjectionSpec("DLPFC", "StrD1", "block", EXC, "w_d1_init", plastic=True,
                   dopamine_sign=+1),
    ProjectionSpec("DLPFC", "StrD2", "block", EXC, "w_d2_init", plastic=True, dopamine_sign=-1,
                   w_max_field="w_d2_max"),
    ProjectionSpec("StrD1", "StrD1", "block_lateral", INH, "w_d1_lateral"),
    ProjectionSpec("DLPFC", "STN", "all_to_all", EXC, "w_dlpfc_stn"),
    ProjectionSpec("StrD1", "GPi", "to_action", INH, "w_d1_gpi"),
    ProjectionSpec("StrD2", "GPe", "to_action", INH, "w_d2_gpe"),
    ProjectionSpec("GPe", "GPi", "identity", INH, "w_gpe_gpi"),
    ProjectionSpec("STN", "GPi", "all_to_all", EXC, "w_stn_gpi"),
    ProjectionSpec("STN", "GPe", "all_to_all", EXC, "w_stn_gpe"),
    ProjectionSpec("GPe", "STN", "all_to_all", INH, "w_gpe_stn"),
    ProjectionSpec("GPi", "Th", "identity", INH, "w_gpi_th"),
    ProjectionSpec("DLPFC", "Th", "all_to_all", EXC, "w_dlpfc_th"),
    ProjectionSpec("Th", "PM", "identity", EXC, "w_th_pm"),
    ProjectionSpec("PM", "PM", "all_but_self", INH, "w_pm_pm"),
    ProjectionSpec("PM", "StrD1", "from_action", EXC, "w_pm_str"),
    ProjectionSpec("PM", "StrD2", "from_action", EXC, "w_pm_str"),
)
NOISE_POPULATION = "StrD1"
"""Its neurons of the current state receive the exploration noise."""
INPUT_POPULATION, READOUT_POPULATION = "DLPFC", "PM"
"""The population of the one-hot state input; the one whose spikes are the action."""


def population_sizes(ns: int, na: int) -> dict[str, int]:
    """Neurons per population, in network order."""
    table = {"ns": ns, "ns*na": ns * na, "na": na, "2": 2}
    return {p.name: table[p.size_of] for p in POPULATIONS}


class Decision(NamedTuple):
    """One decision of B networks (the same types whatever the backend)."""

    action: torch.Tensor
    """(B,) int64 chosen action."""
    steps: torch.Tensor
    """(B,) int64 network steps run: first PM spike step + 1 + feedback_steps (at most the
    bound), the bound if silent, the window for the count readout."""
    silent: torch.Tensor
    """(B,) bool: no PM spike (first spike) / no PM spike in the window (count)."""
    state: torch.Tensor
    """(B,) int64 the input state."""
    pm_spikes: torch.Tensor
    """(B, na) int64 spikes of each PM neuron over the network's ``steps``."""
    raster: torch.Tensor | None = None
    """(T, B, N) bool spikes of every neuron on the T = max(steps) steps run (False after a
    network's own ``steps``); None unless the forward was asked to ``record``."""


class Traces(NamedTuple):
    """A rule's request to a decision: integrate the plastic synapses' STDP into
    ``eligibility`` (B, S) in place, by ``params`` (:mod:`snnctl.snn.plasticity`); synapses
    numbered projection by projection (``BDMSNN.synapse_offsets``). With ``settle``, first
    settle that rule's pending TD rewards with this decision's states as their s' (the
    backend's ``settle(rule, rule.has_pending, state)``, done in the same call)."""

    params: TraceParams
    eligibility: torch.Tensor
    settle: Any = None
    """The rule (an :class:`~snnctl.snn.rstdp.RSTDPRule`) whose pending rewards to settle."""
