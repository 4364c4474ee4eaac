"""The BDM-SNN: a basal-ganglia decision network as one batched ``nn.Module``.

Populations (``ns`` states, ``na`` actions) and the declarative projection table below are
the whole description of the network; sizes follow from ``ns`` and ``na`` and every weight
is a named field of :class:`~snnctl.snn.config.BDMSNNConfig`.

Dynamics. Every neuron is the LIF of :mod:`snnctl.snn.lif`. The network is updated
synchronously: a spike emitted on step t reaches its targets on step t + 1 (one-step synaptic
delay on every projection; the reference instead propagates within a step in a fixed order).
Each decision starts from rest (every membrane, spike and delayed output cleared) and runs:

* DLPFC: one-hot input current ``input_current`` into the neuron of the current state.
* StrD1 (s, a) races StrD1 (s, a') - plastic weight from DLPFC s, exploration noise, and
  lateral inhibition within the state (the first to fire silences the other); the winner
  inhibits GPi a (direct pathway, Go). StrD2 (s, a) inhibits GPe a, which releases GPi a
  (indirect pathway, NoGo). STN drives GPi and GPe; GPe inhibits STN.
* GPi is tonically active (bias current) and holds Th silent; a step without GPi a lets Th a
  fire (Th is driven by DLPFC), Th a drives PM a; PM neurons inhibit each other.
* PM a feeds back to the striatal neurons of action a (efference copy) so that the chosen
  action's StrD1/StrD2 neurons fire after their DLPFC input: the eligibility follows the
  choice.
* Readout ``first_spike``: the action of the first step with a PM spike (at most
  ``max_steps``; several PM spikes on that step are a tie broken at random; a network silent
  for ``max_steps`` takes a random action and is counted as silent); the decision then runs
  ``feedback_steps`` more steps for the efference copy. Readout ``count``: the
  PM neuron with most spikes over ``count_window_steps`` (ties at random).
* Exploration: Gaussian noise current into the current state's StrD1 neurons with std
  ``explore_std / sqrt(1 + visits/explore_half_visits)`` (visits counted per network and
  state), so exploration decays as each state is learned. Off when ``explore`` is False.

Randomness is per network, so that B networks in one call equal B single calls: a fixed
table of ``NOISE_TABLE_SIZE`` standard normals (seed ``NOISE_TABLE_SEED``) is read by each
network from its own position (``noise_pos``, a buffer: start drawn from the network's seed,
advancing by a fixed window per decision). A network's stream repeats after
``NOISE_TABLE_SIZE / window`` decisions (about 50,000 with the defaults).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from .config import BDMSNNConfig
from .lif import LIF, LIFState, lif_step
from .projections import EXCITATORY, INHIBITORY, PlasticProjection, Projection, make_mask

NOISE_TABLE_SIZE = 1 << 22
"""Length of the shared table of standard normals every network reads its noise from."""
NOISE_TABLE_SEED = 20181215
"""Seed of that table (fixed: a network's randomness is set by its own seed)."""
TIE_BREAK_SCALE = 0.5
"""Uniform tie-break added to PM spike indicators/counts (< 1, so it only orders ties)."""
NOISE_CHUNK_STEPS = 8
"""Steps of noise current prepared at once (fewer tensor operations per step)."""
SEED_MIX = 0x9E3779B1
"""Odd 32-bit constant that spreads network seeds over the noise table."""


@dataclass(frozen=True)
class PopulationSpec:
    """A named population: its size from (ns, na) and the config field of its bias current."""

    name: str
    size_of: str
    """"ns", "ns*na", "na" or "2" (the STN's fixed two neurons)."""
    bias_field: Optional[str] = None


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


POPULATIONS: Tuple[PopulationSpec, ...] = (
    PopulationSpec("DLPFC", "ns"),
    PopulationSpec("StrD1", "ns*na"),
    PopulationSpec("StrD2", "ns*na"),
    PopulationSpec("STN", "2"),
    PopulationSpec("GPe", "na", "gpe_bias"),
    PopulationSpec("GPi", "na", "gpi_bias"),
    PopulationSpec("Th", "na"),
    PopulationSpec("PM", "na"),
)

E, I = EXCITATORY, INHIBITORY
PROJECTIONS: Tuple[ProjectionSpec, ...] = (
    ProjectionSpec("DLPFC", "StrD1", "block", E, "w_d1_init", plastic=True, dopamine_sign=+1),
    ProjectionSpec("DLPFC", "StrD2", "block", E, "w_d2_init", plastic=True, dopamine_sign=-1,
                   w_max_field="w_d2_max"),
    ProjectionSpec("StrD1", "StrD1", "block_lateral", I, "w_d1_lateral"),
    ProjectionSpec("DLPFC", "STN", "all_to_all", E, "w_dlpfc_stn"),
    ProjectionSpec("StrD1", "GPi", "to_action", I, "w_d1_gpi"),
    ProjectionSpec("StrD2", "GPe", "to_action", I, "w_d2_gpe"),
    ProjectionSpec("GPe", "GPi", "identity", I, "w_gpe_gpi"),
    ProjectionSpec("STN", "GPi", "all_to_all", E, "w_stn_gpi"),
    ProjectionSpec("STN", "GPe", "all_to_all", E, "w_stn_gpe"),
    ProjectionSpec("GPe", "STN", "all_to_all", I, "w_gpe_stn"),
    ProjectionSpec("GPi", "Th", "identity", I, "w_gpi_th"),
    ProjectionSpec("DLPFC", "Th", "all_to_all", E, "w_dlpfc_th"),
    ProjectionSpec("Th", "PM", "identity", E, "w_th_pm"),
    ProjectionSpec("PM", "PM", "all_but_self", I, "w_pm_pm"),
    ProjectionSpec("PM", "StrD1", "from_action", E, "w_pm_str"),
    ProjectionSpec("PM", "StrD2", "from_action", E, "w_pm_str"),
)


def population_sizes(ns: int, na: int) -> Dict[str, int]:
    """Neurons per population, in network order."""
    table = {"ns": ns, "ns*na": ns * na, "na": na, "2": 2}
    return {p.name: table[p.size_of] for p in POPULATIONS}


class Decision(NamedTuple):
    """Result of one decision of B networks."""

    action: torch.Tensor
    """(B,) int64 chosen action."""
    steps: torch.Tensor
    """(B,) int64 network steps the decision took (decision step + 1; the bound if silent)."""
    silent: torch.Tensor
    """(B,) bool: no PM spike (first-spike readout) / no PM spike in the window (count)."""
    state: torch.Tensor
    """(B,) int64 the input state."""
    raster: torch.Tensor
    """(T, B, N) spikes (0/1, network dtype) of every neuron on the steps that were run."""


def _mix_seed(seed: torch.Tensor) -> torch.Tensor:
    """A 32-bit hash (lowbias32) of each network seed: its start in the noise table."""
    m = 0xFFFFFFFF
    x = (seed.to(torch.int64) * SEED_MIX + 0x632BE5AB) & m
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & m
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & m
    x = x ^ (x >> 16)
    return x % NOISE_TABLE_SIZE


_TABLES: Dict[Tuple[torch.dtype, str], torch.Tensor] = {}


def noise_table(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The shared table of standard normals (created once per dtype and device)."""
    key = (dtype, str(device))
    if key not in _TABLES:
        g = torch.Generator().manual_seed(NOISE_TABLE_SEED)
        _TABLES[key] = torch.randn(NOISE_TABLE_SIZE, generator=g, dtype=torch.float64
                                   ).to(dtype=dtype, device=device)
    return _TABLES[key]


class BDMSNN(nn.Module):
    """B independent BDM-SNNs (batch first); ``forward(state)`` makes one decision each.

    Args:
        config: network constants.
        n_states: ns (one DLPFC neuron per state).
        n_actions: na.
        batch: B networks.
        seeds: (B,) seed of each network (its exploration and tie-break stream); default
            ``0..B-1``.
    """

    def __init__(self, config: BDMSNNConfig, n_states: int, n_actions: int = 2, batch: int = 1,
                 seeds: Optional[Sequence[int]] = None):
        super().__init__()
        if n_states < 1 or n_actions < 2:
            raise ValueError(f"need n_states >= 1 and n_actions >= 2; got {n_states}, "
                             f"{n_actions}")
        self.config = config
        self.ns, self.na = int(n_states), int(n_actions)
        self.dtype = getattr(torch, config.dtype)
        sizes = population_sizes(self.ns, self.na)
        self.slices: Dict[str, slice] = {}
        start = 0
        for name, n in sizes.items():
            self.slices[name] = slice(start, start + n)
            start += n
        self.n_neurons = start
        self.neurons = LIF(config.lif_params())
        bias = torch.zeros(self.n_neurons, dtype=self.dtype)
        for p in POPULATIONS:
            if p.bias_field is not None:
                bias[self.slices[p.name]] = getattr(config, p.bias_field)
        self.register_buffer("bias", bias)
        self.fixed = nn.ModuleDict()
        self.plastic = nn.ModuleDict()
        self.dopamine_sign: Dict[str, int] = {}
        for spec in PROJECTIONS:
            for pop in (spec.source, spec.target):
                if pop not in sizes:
                    raise ValueError(f"projection {spec.name}: unknown population {pop!r}")
            mask = make_mask(spec.pattern, sizes[spec.source], sizes[spec.target], self.na)
            w = float(getattr(config, spec.weight_field))
            if spec.plastic:
                proj = PlasticProjection(mask, spec.sign, w, config.w_min,
                                         float(getattr(config, spec.w_max_field)),
                                         self.na, dtype=self.dtype)
                self.plastic[spec.name] = proj
                self.dopamine_sign[spec.name] = spec.dopamine_sign
            else:
                self.fixed[spec.name] = Projection(mask, spec.sign, w, dtype=self.dtype)
        self.specs = {s.name: s for s in PROJECTIONS}
        self.min_pm_step = self._shortest_path("DLPFC", "PM")
        self.explore = True
        self._w_cache: Optional[torch.Tensor] = None
        self._w_tensors: Optional[List[torch.Tensor]] = None
        self._w_key: Tuple = ()
        self.register_buffer("visits", torch.zeros(0))
        self.register_buffer("noise_pos", torch.zeros(0, dtype=torch.int64))
        self.register_buffer("seeds", torch.zeros(0, dtype=torch.int64))
        self.resize(batch, seeds)

    @staticmethod
    def _shortest_path(source: str, target: str) -> int:
        """Fewest projections from ``source`` to ``target`` (the earliest step a spike of
        ``target`` can follow the input, with the one-step delay)."""
        dist = {source: 0}
        frontier = [source]
        while frontier:
            nxt = []
            for pop in frontier:
                for spec in PROJECTIONS:
                    if spec.source == pop and spec.target not in dist:
                        dist[spec.target] = dist[pop] + 1
                        nxt.append(spec.target)
            frontier = nxt
        return dist.get(target, 0)

    # ------------------------------------------------------------------------------------
    @property
    def batch(self) -> int:
        return int(self.seeds.shape[0])

    @property
    def noise_window(self) -> int:
        """Noise values one decision reads (fixed, so the stream does not depend on timing)."""
        return self.horizon * self.na + self.na

    @property
    def horizon(self) -> int:
        """Steps of one decision at most."""
        c = self.config
        return c.max_steps if c.readout == "first_spike" else c.count_window_steps

    def resize(self, batch: int, seeds: Optional[Sequence[int]] = None) -> None:
        """Fresh networks (initial weights, no visits) for ``batch`` seeds."""
        if batch < 1:
            raise ValueError(f"batch={batch!r} must be >= 1")
        seeds_t = (torch.arange(batch, dtype=torch.int64) if seeds is None
                   else torch.as_tensor(np.asarray(seeds, dtype=np.int64)))
        if seeds_t.shape != (batch,):
            raise ValueError(f"seeds must have shape ({batch},); got {tuple(seeds_t.shape)}")
        dev = self.bias.device
        self.seeds = seeds_t.to(dev)
        self.noise_pos = _mix_seed(self.seeds)
        self.visits = torch.zeros(batch, self.ns, dtype=self.dtype, device=dev)
        for proj in self.plastic.values():
            proj.resize(batch)
        self.reset_state()

    def reset_state(self) -> None:
        """Clear every membrane, spike and delayed output (weights and visits are kept)."""
        self.neurons.v = torch.zeros(0, dtype=self.dtype, device=self.bias.device)

    def _apply(self, fn, *args, **kwargs):
        self._w_cache, self._w_tensors = None, None      # .to() / .double() make new tensors
        return super()._apply(fn, *args, **kwargs)

    def fixed_weights(self) -> torch.Tensor:
        """(N, N) signed weights of every fixed projection, cached while they are unchanged
        (the cache key is each weight tensor's in-place version counter)."""
        if self._w_tensors is None:
            self._w_tensors = [p.weight for p in self.fixed.values()]
        key = tuple(w._version for w in self._w_tensors)
        if self._w_cache is None or key != self._w_key:
            W = torch.zeros(self.n_neurons, self.n_neurons, dtype=self.dtype,
                            device=self.bias.device)
            for name, proj in self.fixed.items():
                spec = self.specs[name]
                W[self.slices[spec.source], self.slices[spec.target]] += proj.effective()
            self._w_cache, self._w_key = W, key
        return self._w_cache

    def population(self, raster: torch.Tensor, name: str) -> torch.Tensor:
        """The columns of population ``name`` of a (..., N) tensor."""
        return raster[..., self.slices[name]]

    # ------------------------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, state: torch.Tensor) -> Decision:
        """One decision of every network for its (B,) int64 input state."""
        c = self.config
        B, na = self.batch, self.na
        state = torch.as_tensor(state, dtype=torch.int64, device=self.bias.device)
        if state.shape != (B,):
            raise ValueError(f"state must have shape ({B},); got {tuple(state.shape)}")
        if bool(((state < 0) | (state >= self.ns)).any()):
            raise ValueError(f"state values must be in [0, {self.ns}); got {state.tolist()}")
        rows = torch.arange(B, device=state.device)
        W = self.fixed_weights()
        d1 = self.plastic["DLPFC_StrD1"]
        d2 = self.plastic["DLPFC_StrD2"]
        sl_dl, sl_d1 = self.slices["DLPFC"], self.slices["StrD1"]
        sl_d2, sl_pm = self.slices["StrD2"], self.slices["PM"]
        I_const = self.bias.expand(B, -1).clone()
        I_const[rows, sl_dl.start + state] += c.input_current
        # Exploration noise into the current state's StrD1 neurons.
        explore = self.explore and c.explore_std > 0
        if explore:
            vis = self.visits[rows, state]
            sigma = (c.explore_std / torch.sqrt(1.0 + vis / c.explore_half_visits))[:, None, None]
            noise_cols = (sl_d1.start + state[:, None] * na
                          + torch.arange(na, device=state.device)[None, :])
            table = noise_table(self.dtype, self.bias.device)
        self.visits[rows, state] += 1
        pos = self.noise_pos
        T = self.horizon
        first_spike = c.readout == "first_spike"
        lif_p = self.neurons.params
        v = LIFState(torch.zeros(B, self.n_neurons, dtype=self.dtype, device=state.device))
        s = torch.zeros(B, self.n_neurons, dtype=self.dtype, device=state.device)
        spikes: List[torch.Tensor] = []
        decided = torch.zeros(B, dtype=torch.bool, device=state.device)
        stop_at = T
        chunk: List[torch.Tensor] = []
        for t in range(T):
            k = t % NOISE_CHUNK_STEPS
            if k == 0:
                n = min(NOISE_CHUNK_STEPS, T - t)
                if explore:
                    idx = (pos[:, None] + (t * na + torch.arange(n * na, device=pos.device))
                           [None, :]) % NOISE_TABLE_SIZE
                    noise = table[idx].view(B, n, na).transpose(0, 1) * sigma.transpose(0, 1)
                    ext = I_const.expand(n, B, -1).clone()
                    ext.scatter_add_(2, noise_cols.expand(n, B, na), noise)
                    chunk = list(ext.unbind(0))
                else:
                    chunk = [I_const] * n
            cur = torch.addmm(chunk[k], s, W)
            pre = s[:, sl_dl]
            cur[:, sl_d1].add_(d1(pre))
            cur[:, sl_d2].add_(d2(pre))
            v, spk = lif_step(v, cur, lif_p)
            s = spk.to(self.dtype)
            spikes.append(s)
            if first_spike and t >= self.min_pm_step:
                if t + 1 >= stop_at:
                    break
                if stop_at == T:
                    decided |= spk[:, sl_pm].any(1)
                    if bool(decided.all()):
                        stop_at = min(T, t + 1 + c.feedback_steps)
                        if t + 1 >= stop_at:
                            break
        self.neurons.v = v.v
        raster = torch.stack(spikes)
        pm = raster[:, :, sl_pm]
        # Tie-break uniforms from the end of this decision's window.
        tidx = (pos[:, None] + T * na + torch.arange(na, device=pos.device)[None, :]) \
            % NOISE_TABLE_SIZE
        table_uniform = torch.special.ndtr(noise_table(self.dtype, self.bias.device)[tidx])
        ties = TIE_BREAK_SCALE * table_uniform
        n_run = raster.shape[0]
        if first_spike:
            any_t = pm.any(2)                                    # (T, B)
            fired = any_t.any(0)
            first = torch.argmax(any_t.to(torch.int8), dim=0)    # first True (0 if none)
            cand = pm[first, rows]                               # (B, na)
            cand = torch.where(fired[:, None], cand, torch.zeros_like(cand))
            action = torch.argmax(cand + ties, dim=1)
            steps = torch.where(fired, (first + 1 + c.feedback_steps).clamp_max(n_run),
                                torch.full_like(first, n_run))
            silent = ~fired
        else:
            counts = pm.sum(0)
            action = torch.argmax(counts + ties, dim=1)
            silent = counts.sum(1) == 0
            steps = torch.full((B,), n_run, dtype=torch.int64, device=state.device)
        self.noise_pos = (pos + self.noise_window) % NOISE_TABLE_SIZE
        return Decision(action=action, steps=steps, silent=silent, state=state, raster=raster)

    def weights(self) -> Dict[str, torch.Tensor]:
        """Plastic weights (B, ns, na) by projection name (magnitudes)."""
        return {name: p.weight.view(-1, self.ns, self.na) for name, p in self.plastic.items()}
