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

Speed (``config.fast_path``, default on; off runs the plain step-by-step reference
:meth:`BDMSNN._run_reference`). DLPFC has no inputs, so its spike train is the same for every
network, state and decision and is computed once. For the default case (first-spike readout,
float32, CPU, at least ``FAST_KERNEL_MIN_BATCH`` networks) a decision runs through the
kernel (:class:`_Kernel`): only the sub-network that can matter for the input state is
simulated (19 columns instead of 55 neurons for ns = 9, na = 2: the state's own striatal
neurons, one column per action for the other states' striatal neurons, which all behave
alike, the state's DLPFC neuron, then STN .. PM), in NumPy for small batches (about 1 us per
operation on tiny arrays against 3-10 us for torch) and with torch arithmetic plus NumPy
bookkeeping for large ones, dropping networks whose decision is over. The decision then
carries the kernel's spikes (:attr:`Decision.spikes`, mapped to neurons by
:attr:`Decision.columns`; :attr:`Decision.raster` is built from them on demand) and the spikes
the learning rule reads (:attr:`Decision.post`). Otherwise (a single network, float64, count
readout, another device) the torch fast path runs: the plastic DLPFC->striatum current is one
(B, N) tensor per decision, currents and noise are prepared for many steps at once, and the
stop is looked for lazily (small batches) or finished networks are dropped from the running
batch (large batches). Either way the spikes of every step a network runs, the decisions,
steps and visits equal the reference (the kernel's floating-point argument is in
:class:`_Kernel`); the rule's eligibility (and so the weights) equal it up to floating-point
summation order. On the large-batch paths a network is not simulated after its own ``steps``
(its raster entries there stay 0; nothing reads them), and the kernel keeps no final
membranes (``neurons.v`` is left empty: every decision starts from rest).

Compiled kernel (``config.compiled``, default on): the kernel's decision, and the rule's CPU
bookkeeping (:mod:`snnctl.snn.rstdp`), run as C code built with the system C compiler on first
use (:mod:`snnctl.snn.ckernel`, ``_kernel.c``). It performs the NumPy kernel's floating-point
operations in the same order and precision, so its spikes, decisions, weights and every buffer
are the NumPy kernel's bit for bit; it runs each network until its own decision is over (its
raster entries after ``steps`` are 0) and splits large batches over ``torch.get_num_threads()``
threads. :meth:`BDMSNN._forward_c` keeps the Python around the call short: at one plate
(two networks) that Python is most of the time. Without a working compiler the NumPy kernel
runs.

Randomness is per network, so that B networks in one call equal B single calls: a fixed
table of ``NOISE_TABLE_SIZE`` standard normals (seed ``NOISE_TABLE_SEED``) is read by each
network from its own position (``noise_pos``, a buffer: start drawn from the network's seed,
advancing by a fixed window per decision). A network's stream repeats after
``NOISE_TABLE_SIZE / window`` decisions (about 50,000 with the defaults).
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from . import ckernel
from .config import BDMSNNConfig
from .nograd import no_grad
from .lif import LIF, LIFState, NumpyLIF, lif_step, lif_step_, lif_step_split_
from .projections import EXCITATORY, INHIBITORY, PlasticProjection, Projection, make_mask

NOISE_TABLE_SIZE = 1 << 22
"""Length of the shared table of standard normals every network reads its noise from."""
NOISE_TABLE_SEED = 20181215
"""Seed of that table (fixed: a network's randomness is set by its own seed)."""
TIE_BREAK_SCALE = 0.5
"""Uniform tie-break added to PM spike indicators/counts (< 1, so it only orders ties)."""
NOISE_CHUNK_STEPS = 8
"""Steps of noise current prepared at once (fewer tensor operations per step)."""
FAST_COMPACT_MIN_BATCH = 128
"""Fast path: from this many networks on, a decision runs in place on a shrinking batch
(networks whose decision is over are dropped); smaller batches run the lazy-stop loop."""
FAST_COMPACT_FRACTION = 0.25
"""Fast path: the running batch is compacted once this fraction of it has finished."""
FAST_STOP_HISTORY = 8
"""Fast path (small batches): the stop is first looked for on the shortest of this many
recent decisions (checking costs fewer operations than a step run in vain)."""
FAST_RASTER_MIN_STEPS = 8
"""Fast path: steps the raster is first allocated for (it grows as needed)."""
FAST_CHUNK_ELEMENTS = 1 << 18
"""Fast path: currents of at most this many (step, network, neuron) elements are prepared at
once (the whole horizon for small batches, a few steps for large ones)."""
SEED_MIX = 0x9E3779B1
"""Odd 32-bit constant that spreads network seeds over the noise table."""
FAST_KERNEL_MIN_BATCH = 2
"""Fast path: the NumPy kernel (:class:`_Kernel`) runs batches of at least this many networks
(torch evaluates a one-row ``addmm`` as a matrix-vector product whose summation order differs,
so single networks keep the torch fast path, which uses the same ``addmm`` as the
reference)."""
FAST_PATTERN_BITS = 10
"""Kernel: at most this many source columns for a target whose summed input is read from a
table (2**bits entries)."""
FLOAT32_SIGNIFICAND_BITS = 24
"""Significand bits of float32 (sums of weights on a common power-of-two grid are exact up to
2**24 grid units)."""
FAST_KERNEL_CHUNK_STEPS = 8
"""Kernel (large batches): steps of constant current and noise prepared at once."""
FAST_TAIL_BATCH = 256
"""Kernel (large batches): once fewer networks than this still run, the rest of the decision
continues in NumPy (per-operation cost dominates there: about 1 us against 5-10 us)."""
SIGMA_TABLE_MIN = 1024
"""Kernel: first size of the table of exploration std by visit count (it doubles as needed)."""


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
    spikes: torch.Tensor
    """(T, B, M) spikes of the simulated columns on the steps that were run: the full raster
    (M = N neurons, network dtype) when ``columns`` is None; else (bool) the NumPy kernel's
    columns (:class:`_Kernel`), mapped to the neurons by ``columns``."""
    columns: Optional[torch.Tensor] = None
    """(ns, N) int64: for each input state, the column of ``spikes`` that holds each neuron's
    spikes (M: a neuron that never fires; network b's row is ``columns[state[b]]``); None
    when ``spikes`` is the raster."""
    post: Optional[torch.Tensor] = None
    """(T, B, k) bool spikes of the post-synaptic neurons of the plastic synapses from the
    input state's DLPFC neuron (projections in network order, then synapse order: what the
    learning rule reads), when the kernel ran: dense on small batches, a sparse COO tensor of
    the spikes up to each network's end on large ones (entries of network b at steps >=
    ``steps[b]`` may be missing); None otherwise (the rule reads the raster)."""

    @property
    def raster(self) -> torch.Tensor:
        """(T, B, N) spikes (0/1) of every neuron on the steps that were run (entries of network
        b at steps >= ``steps[b]`` may be 0 on the large-batch fast paths). Built from
        ``spikes`` on demand when the kernel ran (float32: the kernel's dtype)."""
        return self.raster_of(None)

    def raster_of(self, rows: Optional[Sequence[int]]) -> torch.Tensor:
        """:attr:`raster` of the networks ``rows`` only (None: all), (T, len(rows), N)."""
        spikes, cols, state = self.spikes, self.columns, self.state
        if rows is not None:
            rows_t = torch.as_tensor(rows, dtype=torch.int64).reshape(-1)
            spikes, state = spikes[:, rows_t], state[rows_t]
        if cols is None:
            return spikes
        cols = cols[state]
        T, B, _ = spikes.shape
        pad = torch.cat([spikes, torch.zeros(T, B, 1, dtype=spikes.dtype)], 2)
        return pad.gather(2, cols.unsqueeze(0).expand(T, -1, -1)).to(torch.float32)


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
        self._ar_cache: Optional[torch.Tensor] = None
        self._trains: Optional[Tuple[List[bool], torch.Tensor]] = None
        self._trains_key: Tuple = ()
        self._alloc_hint = 0          # fast path: steps of the last decision (raster size)
        self._recent_stops: Tuple[int, ...] = ()
        self._kernel_obj: Optional[_Kernel] = None
        self._kernel_key: Tuple = ()
        self._sigma_table: Optional[np.ndarray] = None
        self._sigma_ptr = 0
        self._vis = _VisitBook()
        self._rows_cache = np.zeros(0, dtype=np.int64)
        self._stop_hint = 0     # fast path: step count of the last decision (no effect
        #                               on results, only on when the stop is first looked for)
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
        self._ar_cache, self._trains, self._trains_key = None, None, ()
        self._kernel_obj, self._kernel_key, self._sigma_table = None, (), None
        return super()._apply(fn, *args, **kwargs)

    def fixed_weights(self) -> torch.Tensor:
        """(N, N) signed weights of every fixed projection, cached while they are unchanged
        (the cache key is each weight tensor's in-place version counter)."""
        if self._w_tensors is None:
            self._w_tensors = [p.weight for p in self.fixed.values()]
        key = tuple([w._version for w in self._w_tensors])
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
    def _arange(self, n: int) -> torch.Tensor:
        """0..n-1 (int64) as a slice of one cached tensor."""
        ar = self._ar_cache
        if ar is None or ar.numel() < n or ar.device != self.bias.device:
            ar = torch.arange(max(n, 64), device=self.bias.device)
            self._ar_cache = ar
        return ar[:n]

    def _dlpfc_trains(self) -> Optional[Tuple[List[bool], torch.Tensor]]:
        """The DLPFC spike train of the input neuron over the horizon, or None if the fast
        path does not apply.

        No projection targets DLPFC and it has no bias, so its neuron of the current state
        sees the constant current ``input_current`` and every other DLPFC neuron sees 0: the
        train is the same for every network, state and decision. It is computed once with
        :func:`lif_step` (so it is bit-identical to stepping the neuron in the network).
        Returns (train as Python bools, (1, T) tensor of 0/1)."""
        T = self.horizon
        key = (T, self.dtype, str(self.bias.device), self.config.input_current)
        if self._trains_key == key:
            return self._trains
        sl = self.slices["DLPFC"]
        W = self.fixed_weights()
        ok = bool(torch.all(W[:, sl] == 0)) and bool(torch.all(self.bias[sl] == 0))
        if not ok:
            self._trains, self._trains_key = None, key
            return None
        v = LIFState(torch.zeros(1, 2, dtype=self.dtype, device=self.bias.device))
        cur = torch.tensor([[float(self.config.input_current), 0.0]], dtype=self.dtype,
                           device=self.bias.device)
        on: List[bool] = []
        for _ in range(T):
            v, spk = lif_step(v, cur, self.neurons.params)
            if bool(spk[0, 1]):            # an undriven DLPFC neuron that fires: not handled
                self._trains, self._trains_key = None, key
                return None
            on.append(bool(spk[0, 0]))
        self._trains = (on, torch.tensor(on, dtype=self.dtype, device=self.bias.device))
        self._trains_key = key
        return self._trains

    def _kernel(self) -> Optional[_Kernel]:
        """The NumPy kernel for this network, or None where it does not apply (reference
        path, count readout, float64, not on the CPU, a single network, or a structure the
        kernel cannot reproduce exactly: ``_Kernel.reason``)."""
        c = self.config
        bias = self._buffers["bias"]         # (not self.bias: Module.__getattr__ is slow)
        if not (c.fast_path and c.readout == "first_spike" and self.dtype == torch.float32
                and bias.device.type == "cpu"
                and self._buffers["seeds"].shape[0] >= FAST_KERNEL_MIN_BATCH):
            return None
        W = self.fixed_weights()
        key = (self._w_key, id(W), bias._version, bias.data_ptr())
        if self._kernel_key != key:
            trains = self._dlpfc_trains()
            k = _Kernel(self) if trains is not None else None
            if k is not None and k.ok:
                k.dl_on = list(trains[0])
                table = noise_table(self.dtype, self.bias.device)
                k.table = table.numpy()
                k.Wx_t = torch.from_numpy(k.Wx)
                k.C0_t = torch.from_numpy(k.C0)
                k.tie_offsets = np.arange(self.horizon * self.na, self.noise_window)
                k.groups_t = [(j0, j1, pc, torch.from_numpy(lut)) for j0, j1, pc, lut in k.groups]
                k.cspec = (_CSpec(self, k, table) if c.compiled and ckernel.library() is not None
                           else None)
                k.expand_t = torch.from_numpy(k.expand)
                k.post_cols_t = torch.from_numpy(k.post_cols)
            self._kernel_obj = k if k is not None and k.ok else None
            self._kernel_key = key
        return self._kernel_obj

    def _sigma(self, vis: np.ndarray, integral: bool) -> np.ndarray:
        """(B,) float32 exploration std for visit counts ``vis``: the reference's torch
        expression, read from a table by visit count when the counts are known to be whole
        numbers (``integral``; computed through torch, whose ``sqrt`` is not IEEE-exact)."""
        c = self.config
        if integral:
            return self._sigma_lut()[vis.astype(np.intp)]
        v = torch.from_numpy(vis)
        return (c.explore_std / torch.sqrt(1.0 + v / c.explore_half_visits)).numpy()

    def _sigma_lut(self) -> np.ndarray:
        """Exploration std by whole visit count, covering every count up to the current
        bound (computed through torch: the reference's expression)."""
        c = self.config
        if self._sigma_table is None or self._sigma_table.shape[0] <= self._vis.bound:
            n = max(SIGMA_TABLE_MIN, 1 << (int(self._vis.bound) + 1).bit_length())
            v = torch.arange(n, dtype=self.dtype)
            self._sigma_table = (c.explore_std
                                 / torch.sqrt(1.0 + v / c.explore_half_visits)).numpy()
            self._sigma_ptr = ckernel.ptr(self._sigma_table)
        return self._sigma_table

    def _check_visits(self) -> np.ndarray:
        """The visit counts as a flat float32 NumPy view; re-checks whether they are whole
        numbers (and their bound) when torch changed them (a load, a fill)."""
        visits_t = self.visits
        key = (visits_t.data_ptr(), visits_t._version, visits_t.shape)
        vf = visits_t.numpy().reshape(-1)
        if key != self._vis.key:
            self._vis.key = key
            self._vis.integral = bool(vf.size == 0 or (np.array_equal(vf, np.floor(vf))
                                                          and vf.min() >= 0))
            self._vis.bound = float(vf.max()) if vf.size else 0.0
        return vf

    def _kernel_setup(self, st: np.ndarray, k: _Kernel
                      ) -> Tuple[np.ndarray, Optional[np.ndarray], np.ndarray]:
        """Per decision, for the kernels: the noise positions (a view of ``noise_pos``), the
        exploration std (None: no exploration) and the (B, Mx) plastic current; counts the
        visit (in place, through NumPy views of the buffers)."""
        c = self.config
        B = st.shape[0]
        if self._rows_cache.shape[0] != B:
            self._rows_cache = np.arange(B)
        rows = self._rows_cache
        vf = self._check_visits()
        flat = rows * self.ns + st
        vis = vf[flat]
        explore = self.explore and c.explore_std > 0
        sigma = self._sigma(vis, self._vis.integral) if explore else None
        vf[flat] = vis + 1
        self._vis.bound += 1               # NumPy writes leave the version alone
        P = np.zeros((B, k.Mx), dtype=np.float32)
        for name, sign, syn, cols in k.plastic:
            weight = self.plastic[name].weight.numpy()
            w = weight.reshape(-1)[(rows * weight.shape[1])[:, None] + syn[st]]
            P[:, cols] = w if sign == EXCITATORY else w * np.float32(sign)
        return self.noise_pos.numpy(), sigma, P

    def _kernel_noise(self, k: _Kernel, pos: np.ndarray, sigma: np.ndarray, t0: int, n: int
                      ) -> np.ndarray:
        """(n, B', na) exploration noise of steps t0..t0+n-1 for the networks of ``pos`` /
        ``sigma``: table value * std (float32, as the reference)."""
        na = self.na
        start = pos + t0 * na
        if int(start.min()) >= 0 and int(start.max()) + n * na <= NOISE_TABLE_SIZE:
            # each window one contiguous row of the table
            vals = np.lib.stride_tricks.sliding_window_view(k.table, n * na)[start]
        else:
            vals = np.take(k.table, start[:, None] + np.arange(n * na), mode="wrap")
        vals *= sigma[:, None]
        return vals.reshape(pos.shape[0], n, na).transpose(1, 0, 2)

    def _kernel_currents(self, k: _Kernel, pos: np.ndarray, sigma: Optional[np.ndarray],
                         t0: int, n: int) -> np.ndarray:
        """(n, B', Mx) constant current plus exploration noise of steps t0..t0+n-1 (the
        constant current is 0 on the noise columns: 0 + noise, as the reference)."""
        Cn = np.empty((n, pos.shape[0], k.Mx), dtype=np.float32)
        Cn[...] = k.C0
        if sigma is not None:
            na = self.na
            np.add(Cn[:, :, :na], self._kernel_noise(k, pos, sigma, t0, n), out=Cn[:, :, :na])
        return Cn

    def _kernel_readout(self, k: _Kernel, R: np.ndarray, first: np.ndarray,
                        pos: np.ndarray) -> _KernelRun:
        """Readout of the kernel's raster ``R`` (n_run, B, Mx) given each network's first
        step with a PM spike (``first``, -1: silent), as the reference's; advances the noise
        positions."""
        c = self.config
        n_run, B = R.shape[0], R.shape[1]
        fired = first >= 0
        cand = R[np.maximum(first, 0), np.arange(B), k.pm].astype(np.float32)
        cand[~fired] = 0
        vals = torch.from_numpy(np.take(k.table, pos[:, None] + k.tie_offsets, mode="wrap"))
        ties = (TIE_BREAK_SCALE * torch.special.ndtr(vals)).numpy()   # as the reference
        action = np.argmax(cand + ties, axis=1)
        steps = np.where(fired, np.minimum(first + 1 + c.feedback_steps, n_run), n_run)
        pos += self.noise_window
        pos %= NOISE_TABLE_SIZE
        return _KernelRun(R, action, steps, ~fired)

    def _run_kernel(self, st: np.ndarray, k: _Kernel) -> _KernelRun:
        """One decision through the kernel (:class:`_Kernel`).

        Small batches run in NumPy, every network until the batch's decision is over (the
        reference's stop, so the raster equals the reference's on every step). From
        ``FAST_COMPACT_MIN_BATCH`` networks on, torch operations (the reference's own neuron
        operations, :func:`lif_step_`, on several threads) run the batch in place and a
        network whose decision is over (``first + 1 + feedback_steps`` steps run, ``first``
        its first PM spike) is dropped once ``FAST_COMPACT_FRACTION`` of the running batch is
        over (its later raster entries stay 0); below ``FAST_TAIL_BATCH`` running networks
        the rest continues in NumPy. Either way the decision ends on the reference's step."""
        B, T, Mx = st.shape[0], self.horizon, k.Mx
        pos, sigma, P = self._kernel_setup(st, k)
        R = np.zeros((T, B, Mx), dtype=bool)
        first = np.full(B, -1, dtype=np.int64)
        v = np.zeros((B, Mx), dtype=np.float32)
        if B < FAST_COMPACT_MIN_BATCH:
            n_run = self._np_loop(k, R, 0, None, v, None, first, P, pos, sigma, False, [])
            return self._kernel_readout(k, R[:n_run], first, pos)
        phases: List[Tuple[int, Optional[np.ndarray]]] = [(0, None)]
        n_run = self._torch_loop(k, R, v, first, P, pos, sigma, phases)
        return self._kernel_readout(k, R[:n_run], first, pos)._replace(
            post_events=self._post_events(k, R, phases, n_run))

    def _forward_c(self, state, k: _Kernel) -> Optional[Decision]:
        """:meth:`forward` through the compiled kernel (``_kernel.c``: the NumPy kernel's
        numbers, each network run until its own decision is over, so entries of network b
        at steps >= ``steps[b]`` stay 0), or None where it does not apply (visit counts that
        are not whole numbers: the NumPy kernel computes their std). Lean on purpose: at a
        batch of two networks the Python around the call is most of the time."""
        c = self.config
        bufs = self._buffers
        B, T, Mx = bufs["seeds"].shape[0], self.horizon, k.Mx
        if (isinstance(state, torch.Tensor) and state.dtype == torch.int64
                and state.device.type == "cpu" and state.is_contiguous()):
            st = state                                # (an integer tensor has no grad)
        else:
            st = torch.from_numpy(np.ascontiguousarray(
                state.detach().cpu().numpy() if isinstance(state, torch.Tensor) else state,
                dtype=np.int64))
        if st.shape != (B,):
            raise ValueError(f"state must have shape ({B},); got {tuple(st.shape)}")
        visits, pos = bufs["visits"], bufs["noise_pos"]
        if (visits.data_ptr(), visits._version, visits.shape) != self._vis.key:
            self._check_visits()
            if visits.shape != (B, self.ns) or not visits.is_contiguous():
                raise ValueError(f"visits must be a contiguous ({B}, {self.ns}) tensor; got "
                                 f"{tuple(visits.shape)}")
        if pos.shape != (B,) or pos.dtype != torch.int64 or not pos.is_contiguous():
            raise ValueError(f"noise_pos must be a contiguous ({B},) int64 tensor; got "
                             f"{pos.dtype} {tuple(pos.shape)}")
        explore = self.explore and c.explore_std > 0
        if explore and not self._vis.integral:
            return None
        if B >= ckernel.THREAD_MIN_BATCH:    # (C checks too, but per thread range)
            lo, hi = torch.aminmax(st)
            if int(lo) < 0 or int(hi) >= self.ns:
                raise ValueError(f"state values must be in [0, {self.ns}); got "
                                 f"min {int(lo)}, max {int(hi)}")
        if explore:
            lut = self._sigma_lut()
            lut_p, lut_n = self._sigma_ptr, lut.shape[0]
        else:
            lut_p, lut_n = 0, 0
        action = torch.empty(B, dtype=torch.int64)
        steps = torch.empty(B, dtype=torch.int64)
        raster = torch.empty(B, T, Mx, dtype=torch.bool)  # network-major: each network's
        #                                 steps are contiguous (the kernel zeroes those not run)
        silent = torch.empty(B, dtype=torch.bool)
        spec = k.cspec
        lib = ckernel.library()
        args = (st.data_ptr(), visits.data_ptr(), lut_p, lut_n, spec.weights(self),
                pos.data_ptr(), raster.data_ptr(), action.data_ptr(), steps.data_ptr(),
                silent.data_ptr())
        ref = spec.ref
        if B < ckernel.THREAD_MIN_BATCH:
            n_run = bad = lib.bdm_decide(ref, 0, B, *args)
        else:
            res = ckernel.run_ranges(lambda b0, b1: lib.bdm_decide(ref, b0, b1, *args), B)
            n_run, bad = max(res), min(res)
        if bad < 0:
            if bad == -3:
                raise ValueError(f"state values must be in [0, {self.ns}); got {st.tolist()}")
            raise RuntimeError(f"compiled kernel failed with code {bad} (visit counts outside "
                               f"the exploration table, or a network too large)")
        self._vis.bound += 1                  # the kernel counted the visit
        # (n_run, B, Mx) and (n_run, B, k) views of the network-major raster (as_strided:
        # one operation instead of a transpose and slices)
        spikes = raster.as_strided((n_run, B, Mx), (Mx, T * Mx, 1))
        if k.post_slice is not None:
            post = raster.as_strided((n_run, B, k.post_slice.stop - k.post_slice.start),
                                     (Mx, T * Mx, 1), k.post_slice.start)
        else:
            post = spikes[:, :, k.post_cols_t]
        return Decision(action=action, steps=steps, silent=silent, state=st, spikes=spikes,
                        columns=k.expand_t, post=post)

    def _post_events(self, k: _Kernel, R: np.ndarray,
                     phases: List[Tuple[int, Optional[np.ndarray]]], n_run: int) -> np.ndarray:
        """(3, n) (step, network, synapse) of the spikes the learning rule reads, searched
        only where networks ran: ``phases`` lists (first step, running rows or None: all) of
        each stretch between two compactions."""
        cols = k.post_slice if k.post_slice is not None else k.post_cols
        out = []
        bounds = [p[0] for p in phases[1:]] + [n_run]
        for (t0, rows), t1 in zip(phases, bounds):
            if t1 <= t0:
                continue
            sub = R[t0:t1, :, cols]
            sub = np.ascontiguousarray(sub) if rows is None else sub[:, rows]
            t, b, j = np.unravel_index(np.flatnonzero(sub), sub.shape)  # faster than nonzero
            out.append(np.stack([t + t0, b if rows is None else rows[b], j]))
        return np.concatenate(out, 1) if out else np.zeros((3, 0), dtype=np.int64)

    def _np_loop(self, k: _Kernel, R: np.ndarray, t0: int, idx: Optional[np.ndarray],
                 v: np.ndarray, prev: Optional[np.ndarray], first: np.ndarray, P: np.ndarray,
                 pos: np.ndarray, sigma: Optional[np.ndarray], compact: bool,
                 phases: List[Tuple[int, Optional[np.ndarray]]]) -> int:
        """Steps t0.. of the kernel in NumPy for the running rows ``idx`` of ``R`` (None:
        all), from membranes ``v`` and the previous step's spikes ``prev`` (arrays of the
        running rows; ``first``, ``P``, ``pos`` and ``sigma`` too). ``compact``: drop the
        networks whose decision is over (each compaction appended to ``phases`` as (next
        step, running rows)), else run all to the batch's stop. Returns n_run."""
        c = self.config
        T, Mx = self.horizon, k.Mx
        pm, dl_on, groups, step, Wx = k.pm, k.dl_on, k.groups, k.lif.step, k.Wx
        m, fb = self.min_pm_step, c.feedback_steps
        nb = v.shape[0]
        s32 = np.empty((nb, Mx), dtype=np.float32)
        s64 = np.empty((nb, Mx), dtype=np.float64)
        cur = np.empty((nb, Mx), dtype=np.float32)
        acc = np.empty((nb, Mx), dtype=np.float32)
        spk = np.empty((nb, Mx), dtype=bool)
        Cn = self._kernel_currents(k, pos, sigma, t0, T - t0 if not compact
                                   else min(T - t0, FAST_KERNEL_CHUNK_STEPS))
        c_t0 = t0
        decided = first >= 0
        stop_at = T
        for t in range(t0, T):
            kk = t - c_t0
            if kk >= Cn.shape[0]:
                Cn = self._kernel_currents(k, pos, sigma, t, min(T - t, FAST_KERNEL_CHUNK_STEPS))
                c_t0, kk = t, 0
            out = R[t] if idx is None else spk
            if prev is None:
                step(v, Cn[kk], out, s32, s64)
            else:
                np.matmul(prev, Wx, out=acc)
                for j0, j1, pc, lut in groups:
                    if j1 == j0 + 1:
                        acc[:, j0] = lut[acc[:, pc].astype(np.intp)]
                    else:
                        acc[:, j0:j1] = lut[acc[:, pc].astype(np.intp)][:, None]
                np.add(acc, Cn[kk], out=cur)
                if dl_on[t - 1]:
                    np.add(cur, P, out=cur)
                step(v, cur, out, s32, s64)
            if idx is not None:
                _put_rows(R[t], idx, out)
            prev = out
            if t < m:
                continue
            if not compact:
                if np.count_nonzero(out[:, pm]):          # rare: a PM spike on this step
                    fired = k.pm_any(out)
                    np.copyto(first, t, where=fired & (first < 0))
                    if stop_at == T:
                        decided |= fired
                        if decided.all():
                            stop_at = min(T, t + 1 + fb)
                if t + 1 >= stop_at:
                    return t + 1
                continue
            if np.count_nonzero(out[:, pm]):
                sub = first if idx is None else first[idx]
                np.copyto(sub, t, where=k.pm_any(out) & (sub < 0))
                if idx is not None:
                    first[idx] = sub
            sub = first if idx is None else first[idx]
            over = (sub >= 0) & (sub <= t - fb)           # first + 1 + fb <= t + 1
            n_over = int(np.count_nonzero(over))
            if n_over == nb:
                return t + 1
            if n_over >= FAST_COMPACT_FRACTION * nb and t + 1 < T:
                keep = np.nonzero(~over)[0]
                idx = keep if idx is None else idx[keep]
                phases.append((t + 1, idx))
                nb = keep.shape[0]
                v, P, prev = v[keep], P[keep], out[keep]
                pos, Cn = pos[keep], Cn[:, keep]
                sigma = None if sigma is None else sigma[keep]
                s32 = np.empty((nb, Mx), dtype=np.float32)
                s64 = np.empty((nb, Mx), dtype=np.float64)
                cur = np.empty((nb, Mx), dtype=np.float32)
                acc = np.empty((nb, Mx), dtype=np.float32)
                spk = np.empty((nb, Mx), dtype=bool)
        return T

    def _torch_loop(self, k: _Kernel, R: np.ndarray, v_np: np.ndarray, first: np.ndarray,
                    P_np: np.ndarray, pos: np.ndarray, sigma: Optional[np.ndarray],
                    phases: List[Tuple[int, Optional[np.ndarray]]]) -> int:
        """The large-batch steps of :meth:`_run_kernel`: float arithmetic in torch (the
        reference's neuron operations, :func:`lif_step_split_`), bool bookkeeping in NumPy, on
        shared memory; hands the tail over to :meth:`_np_loop`. Returns n_run."""
        c = self.config
        T, Mx, na = self.horizon, k.Mx, self.na
        B = R.shape[1]
        lif_p = self.neurons.params
        Wx, groups = k.Wx_t, k.groups_t
        v, P = torch.from_numpy(v_np), torch.from_numpy(P_np)
        s = torch.zeros(B, Mx)                        # previous step's spikes, 0/1
        cur, acc, keep = torch.empty(B, Mx), torch.empty(B, Mx), torch.empty(B, Mx)
        spk = np.empty((B, Mx), dtype=bool)
        dl_on = k.dl_on
        m, fb = self.min_pm_step, c.feedback_steps
        idx: Optional[np.ndarray] = None              # running rows (None: all)
        first_r = first                               # first of the running rows
        undecided = np.ones(B, dtype=bool)
        n_decided = [0] * T                           # running networks decided by step t
        C0 = k.C0_t.expand(B, Mx).contiguous()        # (a broadcast add is far slower)
        NZ = torch.empty(0)
        c_t0 = 0
        for t in range(T):
            kk = t - c_t0
            if sigma is not None and kk >= NZ.shape[0]:
                NZ = torch.from_numpy(np.ascontiguousarray(self._kernel_noise(
                    k, pos, sigma, t, min(T - t, FAST_KERNEL_CHUNK_STEPS))))
                c_t0, kk = t, 0
            if t == 0:
                acc.zero_()
            else:
                torch.mm(s, Wx, out=acc)
                for j0, j1, pc, lut in groups:
                    acc[:, j0:j1] = lut[acc[:, pc].long()].unsqueeze(1)
            torch.add(acc, C0, out=cur)                   # acc + 0 is exact on the noise
            if sigma is not None:                         # columns: acc + noise, one rounding
                cur[:, :na].add_(NZ[kk])
            if t > 0 and dl_on[t - 1]:
                cur.add_(P)
            out = R[t] if idx is None else spk
            lif_step_split_(v, cur, lif_p, out, s, keep)
            if idx is not None:
                _put_rows(R[t], idx, out)
            if t < m:
                continue
            newly = k.pm_any(out)
            newly &= undecided
            np.copyto(first_r, t, where=newly)
            undecided ^= newly
            n_decided[t] = n_decided[t - 1] + int(np.count_nonzero(newly))
            n_over = n_decided[t - fb] if t - fb >= m else 0   # first + 1 + fb <= t + 1
            nb = undecided.shape[0]
            if n_over == nb:
                if idx is not None:
                    first[idx] = first_r
                return t + 1
            if n_over >= FAST_COMPACT_FRACTION * nb and t + 1 < T:
                over = (first_r >= 0) & (first_r <= t - fb)
                if idx is not None:
                    first[idx] = first_r
                keep_rows = np.nonzero(~over)[0]
                idx = keep_rows if idx is None else idx[keep_rows]
                phases.append((t + 1, idx))
                kt = torch.from_numpy(keep_rows)
                pos = pos[keep_rows]
                if sigma is not None:
                    sigma, NZ = sigma[keep_rows], NZ[:, kt]
                C0 = C0[:idx.shape[0]]
                v, s, P = v[kt], s[kt], P[kt]
                first_r, undecided = first[idx], undecided[keep_rows]
                dec = first_r[first_r >= 0]                # decided by each step, of the rest
                n_decided = [0] * T
                for tt in range(m, t + 1):
                    n_decided[tt] = int(np.count_nonzero(dec <= tt))
                if idx.shape[0] < FAST_TAIL_BATCH:        # per-operation cost dominates
                    return self._np_loop(k, R, t + 1, idx, v.numpy(), s.numpy() > 0, first,
                                         P.numpy(), pos, sigma, True, phases)
                nb = idx.shape[0]
                cur, acc, keep = torch.empty(nb, Mx), torch.empty(nb, Mx), torch.empty(nb, Mx)
                spk = np.empty((nb, Mx), dtype=bool)
        if idx is not None:
            first[idx] = first_r
        return T

    def _forward_kernel(self, state, k: _Kernel) -> Decision:
        """:meth:`forward` through the NumPy kernel."""
        B = self.batch
        if isinstance(state, torch.Tensor):
            st = state.detach().cpu().numpy().astype(np.int64, copy=False)
        else:
            st = np.asarray(state, dtype=np.int64)
        if st.shape != (B,):
            raise ValueError(f"state must have shape ({B},); got {tuple(st.shape)}")
        if int(st.min()) < 0 or int(st.max()) >= self.ns:
            raise ValueError(f"state values must be in [0, {self.ns}); got {st.tolist()}")
        run = self._run_kernel(st, k)
        self.neurons.v = torch.zeros(0, dtype=self.dtype)   # not kept (decisions start at rest)
        if run.post_events is not None:
            ev = torch.from_numpy(run.post_events)
            post = torch.sparse_coo_tensor(ev, torch.ones(ev.shape[1], dtype=torch.bool),
                                           (run.raster.shape[0], B, len(k.post_cols)),
                                           check_invariants=False)   # in range by construction
        else:
            post = torch.from_numpy(run.raster[:, :, k.post_slice] if k.post_slice is not None
                                    else run.raster[:, :, k.post_cols])
        return Decision(action=torch.from_numpy(run.action), steps=torch.from_numpy(run.steps),
                        silent=torch.from_numpy(run.silent), state=torch.from_numpy(st),
                        spikes=torch.from_numpy(run.raster),
                        columns=k.expand_t, post=post)

    @no_grad
    def forward(self, state: torch.Tensor) -> Decision:
        """One decision of every network for its (B,) int64 input state."""
        k = self._kernel()
        if k is not None:
            if k.cspec is not None:
                out = self._forward_c(state, k)
                if out is not None:
                    return out
            return self._forward_kernel(state, k)
        c = self.config
        B, na = self.batch, self.na
        state = torch.as_tensor(state, dtype=torch.int64, device=self.bias.device)
        if state.shape != (B,):
            raise ValueError(f"state must have shape ({B},); got {tuple(state.shape)}")
        lo, hi = torch.aminmax(state)
        if int(lo) < 0 or int(hi) >= self.ns:
            raise ValueError(f"state values must be in [0, {self.ns}); got {state.tolist()}")
        rows = self._arange(B)
        sl_dl, sl_d1 = self.slices["DLPFC"], self.slices["StrD1"]
        I_const = self.bias.expand(B, -1).clone()
        I_const[rows, sl_dl.start + state] += c.input_current
        # Exploration noise into the current state's StrD1 neurons.
        explore = self.explore and c.explore_std > 0
        pos = self.noise_pos
        T = self.horizon
        table = noise_table(self.dtype, self.bias.device)
        # This decision's window of the table: T*na exploration values, then na tie-breaks.
        vals = table[(pos[:, None] + self._arange(self.noise_window)[None, :])
                     % NOISE_TABLE_SIZE]                                  # (B, window)
        noise = noise_cols = None
        if explore:
            vis = self.visits.gather(1, state[:, None])                        # (B, 1)
            sigma = (c.explore_std / torch.sqrt(1.0 + vis / c.explore_half_visits))[None]
            noise = vals[:, :T * na].view(B, T, na).transpose(0, 1) * sigma
            noise_cols = (sl_d1.start + state[:, None] * na + self._arange(na)[None, :])
        self.visits.scatter_add_(1, state[:, None],
                                 torch.ones((), dtype=self.dtype,
                                            device=state.device).expand(B, 1))
        trains = self._dlpfc_trains() if c.fast_path else None
        if trains is None:
            raster, v_end = self._run_reference(state, I_const, noise, noise_cols)
        elif B >= FAST_COMPACT_MIN_BATCH and c.readout == "first_spike":
            raster, v_end = self._run_compact(state, I_const, noise, noise_cols, trains[0])
        else:
            raster, v_end = self._run_fast(state, I_const, noise, noise_cols, trains[0])
        self.neurons.v = v_end
        sl_pm = self.slices["PM"]
        pm = raster[:, :, sl_pm]
        # Tie-break uniforms from the end of this decision's window.
        ties = TIE_BREAK_SCALE * torch.special.ndtr(vals[:, T * na:])
        n_run = raster.shape[0]
        if c.readout == "first_spike":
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
        return Decision(action=action, steps=steps, silent=silent, state=state, spikes=raster)

    def _noisy_currents(self, I_const: torch.Tensor, noise: Optional[torch.Tensor],
                        noise_cols: Optional[torch.Tensor], t0: int, n: int) -> torch.Tensor:
        """(n, B, N) constant current plus exploration noise of steps t0..t0+n-1."""
        B = I_const.shape[0]
        ext = I_const.expand(n, B, -1).clone()
        if noise is not None:
            ext.scatter_add_(2, noise_cols.expand(n, B, self.na), noise[t0:t0 + n])
        return ext

    def _run_reference(self, state: torch.Tensor, I_const: torch.Tensor,
                       noise: Optional[torch.Tensor], noise_cols: Optional[torch.Tensor]
                       ) -> Tuple[torch.Tensor, torch.Tensor]:
        """The plain step-by-step simulation of every neuron (the definition the fast path is
        tested against). Returns the (T, B, N) raster of the steps run and the final
        membranes (B, N)."""
        c = self.config
        B = I_const.shape[0]
        T = self.horizon
        W = self.fixed_weights()
        d1 = self.plastic["DLPFC_StrD1"]
        d2 = self.plastic["DLPFC_StrD2"]
        sl_dl, sl_d1 = self.slices["DLPFC"], self.slices["StrD1"]
        sl_d2, sl_pm = self.slices["StrD2"], self.slices["PM"]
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
                chunk = list(self._noisy_currents(I_const, noise, noise_cols, t,
                                                  min(NOISE_CHUNK_STEPS, T - t)).unbind(0))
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
        return torch.stack(spikes), v.v

    def _raster(self, B: int) -> torch.Tensor:
        """A zero raster (T', B, N) for the steps the last decision took (at least
        ``FAST_RASTER_MIN_STEPS``; :meth:`_grow` extends it): zeroing the whole horizon costs
        more than the simulation at large batches."""
        n = min(self.horizon, max(FAST_RASTER_MIN_STEPS, self._alloc_hint))
        return torch.zeros(n, B, self.n_neurons, dtype=self.dtype, device=self.bias.device)

    def _grow(self, raster: torch.Tensor) -> torch.Tensor:
        """``raster`` with twice the steps (at most the horizon), the new steps zero."""
        n = min(self.horizon, 2 * raster.shape[0])
        out = torch.zeros((n,) + tuple(raster.shape[1:]), dtype=raster.dtype,
                          device=raster.device)
        out[:raster.shape[0]] = raster
        return out

    def _plastic_current(self, state: torch.Tensor) -> torch.Tensor:
        """(B, N) current of the plastic projections on a step after a DLPFC spike: the
        projections applied to the one-hot state (zeros outside their target columns)."""
        B = state.shape[0]
        onehot = torch.zeros(B, self.ns, dtype=self.dtype, device=state.device)
        onehot.scatter_(1, state[:, None], 1.0)
        P = torch.zeros(B, self.n_neurons, dtype=self.dtype, device=state.device)
        for name, proj in self.plastic.items():
            P[:, self.slices[self.specs[name].target]] += proj(onehot)
        return P

    def _run_compact(self, state: torch.Tensor, I_const: torch.Tensor,
                     noise: Optional[torch.Tensor], noise_cols: Optional[torch.Tensor],
                     dl_on: List[bool]) -> Tuple[torch.Tensor, torch.Tensor]:
        """The fast path for large batches (first-spike readout): in place, on a shrinking
        batch.

        Each running network's first PM-spike step (from ``min_pm_step`` on, as the
        reference) is tracked; a network whose decision is over (``first + 1 +
        feedback_steps`` steps run) needs no more steps, so once ``FAST_COMPACT_FRACTION`` of
        the running batch is over it is dropped (every per-network tensor is index-selected).
        The decision ends when every network's is over (or at the horizon), on the same step
        as the reference. Raster entries of a network after its own ``steps`` are not
        simulated (left 0; nothing reads them). The returned membranes are each network's
        after the last step it was simulated.
        """
        c = self.config
        B, N = I_const.shape
        T = self.horizon
        W = self.fixed_weights()
        lif_p = self.neurons.params
        dev = state.device
        P = self._plastic_current(state)
        raster = self._raster(B)
        sl_pm = self.slices["PM"]
        m, fb = self.min_pm_step, c.feedback_steps
        v_out = torch.zeros(B, N, dtype=self.dtype, device=dev)
        idx: Optional[torch.Tensor] = None            # rows still running (None: all)
        v = torch.zeros(B, N, dtype=self.dtype, device=dev)
        s = torch.zeros(B, N, dtype=self.dtype, device=dev)
        cur = torch.empty(B, N, dtype=self.dtype, device=dev)
        spk = torch.empty(B, N, dtype=torch.bool, device=dev)
        first = torch.full((B,), -1, dtype=torch.int64, device=dev)
        chunk: Sequence[torch.Tensor] = ()
        chunk_t0 = 0
        n_run = T
        for t in range(T):
            k = t - chunk_t0
            if t == 0 or k >= len(chunk):
                Bc = I_const.shape[0]
                n = max(1, min(T - t, FAST_CHUNK_ELEMENTS // max(1, Bc * N)))
                chunk = self._noisy_currents(I_const, noise, noise_cols, t, n).unbind(0)
                chunk_t0, k = t, 0
            if t == 0:
                cur.copy_(chunk[k])
            else:
                torch.addmm(chunk[k], s, W, out=cur)
                if dl_on[t - 1]:
                    cur.add_(P)
            lif_step_(v, cur, lif_p, spk)
            s.copy_(spk)
            if t >= raster.shape[0]:
                raster = self._grow(raster)
            if idx is None:
                raster[t].copy_(s)
            else:
                raster[t].index_copy_(0, idx, s)
            if t < m:
                continue
            fired = spk[:, sl_pm].any(1)
            first.masked_fill_(fired & (first < 0), t)
            over = (first >= 0) & (first <= t - fb)      # first + 1 + fb <= t + 1
            n_over = int(over.sum())
            if n_over == over.shape[0]:
                n_run = t + 1
                break
            if n_over >= FAST_COMPACT_FRACTION * over.shape[0] and t + 1 < T:
                keep = torch.nonzero(~over).flatten()
                done = torch.nonzero(over).flatten()
                v_out.index_copy_(0, done if idx is None else idx[done], v[done])
                idx = keep if idx is None else idx[keep]
                v, s, first = v[keep], s[keep], first[keep]
                I_const, P = I_const[keep], P[keep]
                if noise is not None:
                    noise, noise_cols = noise[:, keep], noise_cols[keep]
                cur = torch.empty_like(v)
                spk = torch.empty(v.shape, dtype=torch.bool, device=dev)
                chunk = ()                              # rebuilt for the remaining rows
        if idx is None:
            v_out = v
        else:
            v_out.index_copy_(0, idx, v)
        self._alloc_hint = n_run
        return raster[:n_run], v_out

    def _run_fast(self, state: torch.Tensor, I_const: torch.Tensor,
                  noise: Optional[torch.Tensor], noise_cols: Optional[torch.Tensor],
                  dl_on: List[bool]) -> Tuple[torch.Tensor, torch.Tensor]:
        """The same simulation with fewer tensor operations per step (bit-identical spikes).

        * The DLPFC train is known in advance (:meth:`_dlpfc_trains`), so the plastic
          DLPFC->striatum current is one (B, N) tensor ``P`` per decision (the plastic
          projections applied once to the one-hot state), added on the steps after a DLPFC
          spike (adding the zeros of the other columns changes nothing).
        * Constant current and noise of the whole horizon are built at once (in chunks of
          ``FAST_CHUNK_ELEMENTS``), spikes go into one preallocated raster.
        * The first-spike stop is not tested on every step: from the step the previous
          decision stopped, the raster is inspected, the exact stop step computed from it,
          and the steps run beyond it (whose spikes cannot affect the earlier ones) dropped.
        """
        c = self.config
        B, N = I_const.shape
        T = self.horizon
        W = self.fixed_weights()
        lif_p = self.neurons.params
        P = self._plastic_current(state)
        raster = self._raster(B)
        steps_t = raster.unbind(0)
        first_spike = c.readout == "first_spike"
        sl_pm = self.slices["PM"]
        m = self.min_pm_step
        chunk_steps = max(1, min(T, FAST_CHUNK_ELEMENTS // max(1, B * N)))
        next_check = max(m, min(T - 1, self._stop_hint - 1))
        stop_at = T
        v = LIFState(torch.zeros(B, N, dtype=self.dtype, device=state.device))
        v_hist: List[torch.Tensor] = []
        chunk: Sequence[torch.Tensor] = ()
        s: Optional[torch.Tensor] = None
        for t in range(T):
            k = t % chunk_steps
            if k == 0:
                chunk = self._noisy_currents(I_const, noise, noise_cols, t,
                                             min(chunk_steps, T - t)).unbind(0)
            # Step 0 has no input spikes (s = 0: the product adds exact zeros).
            cur = chunk[k] if s is None else torch.addmm(chunk[k], s, W)
            if s is not None and dl_on[t - 1]:
                cur.add_(P)
            v, spk = lif_step(v, cur, lif_p)
            v_hist.append(v.v)
            if t >= raster.shape[0]:
                raster = self._grow(raster)
                steps_t = raster.unbind(0)
            s = steps_t[t]
            s.copy_(spk)
            if first_spike and stop_at == T and (t >= next_check or t == T - 1) and t >= m:
                fired_t = raster[m:t + 1, :, sl_pm].any(2)             # (t+1-m, B)
                if bool(fired_t.any(0).all()):
                    last = int(torch.argmax(fired_t.to(torch.int8), dim=0).max()) + m
                    stop_at = min(T, last + 1 + c.feedback_steps)
                next_check = t + 1
            if t + 1 >= stop_at:
                break
        n_run = min(stop_at, len(v_hist))
        self._alloc_hint = n_run
        if first_spike:
            self._recent_stops = (self._recent_stops + (n_run,))[-FAST_STOP_HISTORY:]
            self._stop_hint = min(self._recent_stops)
        return raster[:n_run], v_hist[n_run - 1]

    def weights(self) -> Dict[str, torch.Tensor]:
        """Plastic weights (B, ns, na) by projection name (magnitudes)."""
        return {name: p.weight.view(-1, self.ns, self.na) for name, p in self.plastic.items()}


class _VisitBook:
    """What the kernels know of the visit counts (a plain object: ``nn.Module`` attribute
    writes cost several microseconds): the key (address, version, shape) they were last
    checked at, whether they are whole numbers, and an upper bound of them."""

    __slots__ = ("key", "integral", "bound")

    def __init__(self) -> None:
        self.key: Tuple = ()
        self.integral = False
        self.bound = 0.0


class _Kernel:
    """The fast kernel of :class:`BDMSNN` (first-spike readout, float32, CPU): the
    sub-network that can matter for the current state, simulated with few operations per
    step (NumPy for small batches, torch arithmetic for large ones); the same spikes,
    decisions, steps and silent flags as the reference.

    *Sub-network.* For input state s only the DLPFC neuron s fires (its train is the same for
    every network and decision, :meth:`BDMSNN._dlpfc_trains`); so only StrD1/StrD2 (s, a)
    receive plastic input, and the striatal neurons of the other states (which only see the
    PM efference copy and their own lateral inhibition) all follow one trajectory per action.
    The kernel's M columns are: StrD1 (s, a), StrD2 (s, a), "StrD1 of another state" (a),
    "StrD2 of another state" (a), DLPFC s, then STN .. PM, where neurons of one population
    with the same inputs and bias (the two STN neurons) share a column: M = 18 for ns = 9,
    na = 2, against 55 neurons. The lumping is checked to be exact on the network's own
    weight matrix for every state (each member of a column receives the same summed input
    from every column), else the kernel is not used (``reason`` says why).

    *Same floating-point numbers.* The reference's current is ``C + s @ W`` (torch forms the
    product's sum first, in ascending pre-synaptic order, then adds ``C``), then the plastic
    current. A target neuron whose partial sums of input weights are all exact (at most two
    terms can be active, or every weight is a multiple of one power of two and their total
    fits float32's 24-bit significand) gets the same current from any summation order, so the
    lumped product is used. The others (STN: 1.5 - 0.2 - 0.2 depends on the order) read
    their summed input from a table computed in the reference's order, indexed by the spike
    pattern of their sources (an extra "pattern" column of the product with weights 1, 2, 4,
    ...; Mx = M + tables columns in all). Membranes: :class:`~snnctl.snn.lif.NumpyLIF` (small
    batches) or the reference's own torch operations (:func:`~snnctl.snn.lif.lif_step_split_`).
    Noise, exploration std and tie-breaks: the reference's tables and float32 operations (the
    std goes through torch once per visit count, the tie-break through torch's ``ndtr`` per
    decision, because torch's ``sqrt`` and ``ndtr`` are not IEEE-exact; both are elementwise,
    so the same values at any position). Each network's first PM spike is read
    from ``min_pm_step`` on, where the reference looks for its stop; the construction checks
    that no PM spike can come earlier.
    """

    def __init__(self, net: "BDMSNN"):
        c = net.config
        ns, na = net.ns, net.na
        sl = net.slices
        W32 = net.fixed_weights().detach().cpu().numpy().astype(np.float32)
        W64 = W32.astype(np.float64)
        N = net.n_neurons
        self.ns, self.na, self.N = ns, na, N
        self.ok = False
        self.reason = ""
        self.cspec: Optional["_CSpec"] = None
        """The compiled kernel's description (``BDMSNNConfig.compiled``), set by the network."""
        # Columns and their members (full neuron indices) for each state.
        d1, d2 = sl["StrD1"].start, sl["StrD2"].start
        if sl["STN"].start != sl["StrD2"].stop or sl["DLPFC"].start != 0:
            self.reason = "population order"
            return
        # STN .. PM: neurons of one population with the same inputs and bias share a column.
        bias_all = net.bias.detach().cpu().numpy()
        rest: List[List[int]] = []
        for name in list(sl)[3:]:
            for n in range(sl[name].start, sl[name].stop):
                if rest and rest[-1][0] >= sl[name].start and bias_all[n] == bias_all[rest[-1][0]] \
                        and np.array_equal(W32[:, n], W32[:, rest[-1][0]]):
                    rest[-1].append(n)
                else:
                    rest.append([n])
        M = 4 * na + 1 + len(rest)
        self.M = M
        self.dl_col = 4 * na
        members: List[List[List[int]]] = []
        for s in range(ns):
            cols = [[d1 + s * na + a] for a in range(na)]
            cols += [[d2 + s * na + a] for a in range(na)]
            cols += [[d1 + o * na + a for o in range(ns) if o != s] for a in range(na)]
            cols += [[d2 + o * na + a for o in range(ns) if o != s] for a in range(na)]
            cols += [[sl["DLPFC"].start + s]]
            cols += [list(r) for r in rest]
            members.append(cols)
        expand = np.full((ns, N), M, dtype=np.int64)         # M: a neuron that never fires
        for s in range(ns):
            for j, mem in enumerate(members[s]):
                expand[s, mem] = j
        self.expand = expand
        # Lumped weights (identical for every state) and the exact-lumping check.
        Wr = None
        for s in range(ns):
            cols = members[s]
            Ws = np.zeros((M, M))
            for j, mem in enumerate(cols):
                if not mem:
                    continue
                for i, src in enumerate(cols):
                    if not src:
                        continue
                    sums = W64[np.ix_(src, mem)].sum(0)          # per member of column j
                    if np.any(sums != sums[0]):
                        self.reason = "inexact lumping"
                        return
                    Ws[i, j] = sums[0]
            if Wr is None:
                Wr = Ws
            elif not np.array_equal(Wr, Ws):
                self.reason = "state-dependent lumped weights"
                return
        bias = net.bias.detach().cpu().numpy().astype(np.float32)
        C0 = np.zeros(M, dtype=np.float32)
        for j, mem in enumerate(members[0]):
            if mem:
                b = bias[mem]
                if np.any(b != b[0]):
                    self.reason = "bias differs within a column"
                    return
                C0[j] = b[0]
        C0[self.dl_col] = np.float32(bias[0] + np.float32(c.input_current))
        if np.any(C0[:na] != 0):
            self.reason = "noise columns carry a constant current"
            return
        self.C0 = C0
        # Summation order: exact columns, and tables for the others.
        groups = []                                           # (j0, j1, sources, lut)
        for j in range(M):
            lut0, srcs0, need = None, None, False
            for s in range(ns):
                for t in members[s][j]:
                    terms = [W32[k, t] for k in range(N) if W32[k, t] != 0 and expand[s, k] != M]
                    if not (len(terms) <= 2 or _exact_sums(terms, FLOAT32_SIGNIFICAND_BITS)):
                        need = True
            if not need:
                continue
            for s in range(ns):
                for t in members[s][j]:
                    terms = [(k, W32[k, t]) for k in range(N)
                             if W32[k, t] != 0 and expand[s, k] != M]
                    srcs = sorted({int(expand[s, k]) for k, _ in terms})
                    if len(srcs) > FAST_PATTERN_BITS:
                        self.reason = "order-dependent input from too many columns"
                        return
                    lut = np.zeros(1 << len(srcs), dtype=np.float32)
                    for p in range(1 << len(srcs)):
                        on = {srcs[i] for i in range(len(srcs)) if p >> i & 1}
                        acc = np.float32(0)
                        for k, w in terms:                   # ascending pre index
                            if int(expand[s, k]) in on:
                                acc = np.float32(acc + w)
                        lut[p] = acc
                    if lut0 is None:
                        lut0, srcs0 = lut, srcs
                    elif srcs != srcs0 or not np.array_equal(lut, lut0):
                        self.reason = "order-dependent input differs between members"
                        return
            if groups and groups[-1][1] == j and groups[-1][2] == srcs0 \
                    and np.array_equal(groups[-1][3], lut0):
                groups[-1] = (groups[-1][0], j + 1, srcs0, lut0)
            else:
                groups.append((j, j + 1, srcs0, lut0))
        # The product's extra "pattern" columns (one per table) are simulated as neurons that
        # nothing reads (zero rows): every per-step array has Mx = M + tables columns.
        Mx = M + len(groups)
        self.Mx = Mx
        Wx = np.zeros((Mx, Mx), dtype=np.float32)
        Wx[:M, :M] = Wr.astype(np.float32)
        for g, (j0, j1, srcs, _) in enumerate(groups):
            Wx[:, j0:j1] = 0
            for i, src in enumerate(srcs):
                Wx[src, M + g] = float(1 << i)
        self.Wx = Wx
        self.groups = [(j0, j1, M + g, lut) for g, (j0, j1, _, lut) in enumerate(groups)]
        expand[expand == M] = Mx
        C0 = np.concatenate([C0, np.zeros(len(groups), dtype=np.float32)])
        self.C0 = C0
        # Plastic projections: DLPFC s -> the state's own striatal columns.
        self.plastic = []
        post_cols = []
        for name, proj in net.plastic.items():
            spec = net.specs[name]
            if spec.source != "DLPFC":
                self.reason = "plastic projection not from DLPFC"
                return
            pre = proj.pre_idx.cpu().numpy()
            post = proj.post_idx.cpu().numpy() + sl[spec.target].start
            syn = []
            cols = None
            for s in range(ns):
                k = np.nonzero(pre == s)[0]
                cs = expand[s, post[k]]
                if cols is None:
                    cols = cs
                if not np.array_equal(cs, cols) or np.any(cs >= 2 * na) \
                        or len(set(cs.tolist())) != len(cs):
                    self.reason = "plastic targets outside the state's columns"
                    return
                syn.append(k)
            c0 = int(cols[0])
            sel = (slice(c0, c0 + len(cols)) if np.array_equal(cols, np.arange(c0, c0 + len(cols)))
                   else cols)
            self.plastic.append((name, proj.sign, np.stack(syn), sel))
            post_cols.extend(cols.tolist())
        self.post_cols = np.asarray(post_cols, dtype=np.int64)
        self.post_slice = (slice(int(self.post_cols[0]), int(self.post_cols[-1]) + 1)
                           if np.array_equal(self.post_cols, np.arange(self.post_cols[0],
                                             self.post_cols[0] + len(self.post_cols)))
                           else None)
        pm_cols = expand[0, sl["PM"].start:sl["PM"].stop]
        if not np.array_equal(pm_cols, np.arange(pm_cols[0], pm_cols[0] + na)):
            self.reason = "PM columns"
            return
        self.pm = slice(int(pm_cols[0]), int(pm_cols[0]) + na)
        self._pm_cols = [int(x) for x in pm_cols]
        # The kernel reads each network's first PM spike from min_pm_step on (where the
        # reference looks for its stop); check that no PM spike can come earlier: without
        # excitatory input a neuron stays at or below max(v_rest, v_reset) <= threshold, and
        # the PM's excitatory inputs are at least min_pm_step projections from any neuron
        # that can fire on its own (input, positive bias or exploration noise).
        p = net.neurons.params
        if max(p.v_rest, p.v_reset) > p.threshold:
            self.reason = "neurons fire without input"
            return
        spont = {"DLPFC", "StrD1"} | {q.name for q in POPULATIONS
                                      if q.bias_field and getattr(c, q.bias_field) > 0}
        dist = {q: 0 for q in spont}
        frontier = sorted(spont)
        while frontier:
            nxt = []
            for q in frontier:
                for spec in PROJECTIONS:
                    if spec.source == q and spec.sign == EXCITATORY and spec.target not in dist:
                        dist[spec.target] = dist[q] + 1
                        nxt.append(spec.target)
            frontier = nxt
        if dist.get("PM", net.min_pm_step) < net.min_pm_step:
            self.reason = "PM can fire before min_pm_step"
            return
        self.lif = NumpyLIF(p)
        self.ok = True

    def pm_any(self, spikes: np.ndarray) -> np.ndarray:
        """(B,) bool: any PM spike in the (B, Mx) spikes (an OR of the columns: several
        times faster than ``any`` over a strided slice)."""
        out = spikes[:, self._pm_cols[0]].copy()
        for col in self._pm_cols[1:]:
            out |= spikes[:, col]
        return out


def _put_rows(dest: np.ndarray, idx: np.ndarray, rows: np.ndarray) -> None:
    """``dest[idx] = rows`` for C-contiguous 2-D bool arrays, each row moved as one element
    (several times faster than NumPy's row-wise fancy assignment of short rows)."""
    row = np.dtype((np.void, dest.shape[1]))
    np.put(dest.view(row)[:, 0], idx, np.ascontiguousarray(rows).view(row)[:, 0])


def _exact_sums(weights: Sequence[float], mant: int) -> bool:
    """Every partial sum of ``weights`` (float32 values) is exactly representable with a
    ``mant``-bit significand: all are integer multiples of one power of two 2**e and their
    total magnitude is at most 2**(mant + e)."""
    e = None
    total = 0.0
    for w in weights:
        m, x = math.frexp(float(w))          # w = m * 2**x, 0.5 <= |m| < 1, 53-bit m
        k = 0
        mm = abs(m) * (1 << 53)
        while mm % 2 == 0 and k < 53:
            mm //= 2
            k += 1
        low = x - 53 + k                     # exponent of the lowest set bit
        e = low if e is None else min(e, low)
        total += abs(float(w))
    return e is None or total <= 2.0 ** (mant + e)


class _KernelRun(NamedTuple):
    """Raw result of :meth:`BDMSNN._run_kernel` (NumPy arrays)."""

    raster: np.ndarray
    """(n_run, B, M) bool spikes of the kernel's columns."""
    action: np.ndarray
    steps: np.ndarray
    silent: np.ndarray
    post_events: Optional[np.ndarray] = None
    """(3, n) (step, network, synapse) of the rule's spikes (large batches), else None."""


class _CSpec:
    """The compiled kernel's description of a :class:`_Kernel` (``Spec`` of ``_kernel.c``),
    with the arrays it points to kept alive."""

    def __init__(self, net: BDMSNN, k: _Kernel, table: torch.Tensor):
        c = net.config
        lif = k.lif
        keep = []

        def arr(x, dtype):
            a = np.ascontiguousarray(x, dtype=dtype)
            keep.append(a)
            return ckernel.ptr(a)

        spec = ckernel.Spec()
        spec.T, spec.Mx, spec.na, spec.ns = net.horizon, k.Mx, net.na, net.ns
        spec.min_pm_step, spec.feedback = net.min_pm_step, c.feedback_steps
        spec.ngroups = len(k.groups)
        offs = np.cumsum([0] + [len(g[3]) for g in k.groups])[:-1]
        spec.g_j0 = arr([g[0] for g in k.groups] or [0], np.int64)
        spec.g_j1 = arr([g[1] for g in k.groups] or [0], np.int64)
        spec.g_pc = arr([g[2] for g in k.groups] or [0], np.int64)
        spec.g_off = arr(offs if len(k.groups) else [0], np.int64)
        spec.luts = arr(np.concatenate([g[3] for g in k.groups]) if k.groups else [0.0],
                        np.float32)
        if (k.Mx > ckernel.MAX_COLS or net.na > ckernel.MAX_ACTIONS
                or len(k.plastic) > ckernel.MAX_PROJ):
            raise ValueError(f"network too large for the compiled kernel: {k.Mx} columns, "
                             f"{net.na} actions, {len(k.plastic)} plastic projections")
        W = next(w for w in ckernel.WIDTHS if w >= k.Mx)
        Wp = np.zeros((k.Mx, W), dtype=np.float32)
        Wp[:, :k.Mx] = k.Wx
        C0p = np.zeros(W, dtype=np.float32)
        C0p[:k.Mx] = k.C0
        spec.W, spec.Wp, spec.C0p = W, arr(Wp, np.float32), arr(C0p, np.float32)
        spec.dl_on = arr(k.dl_on, np.uint8)
        spec.pm = arr(k._pm_cols, np.int64)
        spec.a, spec.thr = float(lif.a), float(lif.threshold)
        spec.v_reset, spec.v_rest = float(lif.v_reset), float(lif.v_rest)
        spec.has_floor = lif.v_floor is not None
        spec.v_floor = float(lif.v_floor) if lif.v_floor is not None else 0.0
        spec.gain, spec.plain = float(lif.g), bool(lif.plain)
        spec.table = ckernel.ptr(k.table)
        ties = (TIE_BREAK_SCALE * torch.special.ndtr(table)).numpy()  # elementwise: the
        spec.ties = arr(ties, np.float32)                            # reference's values
        spec.table_size, spec.window = NOISE_TABLE_SIZE, net.noise_window
        spec.nproj = len(k.plastic)
        self.names = []
        for p, (name, sign, syn, cols) in enumerate(k.plastic):
            cols_a = (np.arange(cols.start, cols.stop) if isinstance(cols, slice)
                      else np.asarray(cols))
            spec.p_S[p] = net.plastic[name].n_synapses
            spec.p_k[p] = syn.shape[1]
            spec.p_syn[p] = arr(syn, np.int64)
            spec.p_cols[p] = arr(cols_a, np.int64)
            spec.p_sign[p] = float(sign)
            self.names.append(name)
        self._keep = keep
        self._table = k.table
        self.spec = spec
        self.ref = ctypes.byref(spec)
        self._wp = (ctypes.c_void_p * len(self.names))()
        self._projs: Optional[List[PlasticProjection]] = None
        self._w_seen: List[torch.Tensor] = []
        self._w_ptrs: List[int] = []

    def weights(self, net: BDMSNN) -> ctypes.Array:
        """Pointers to the plastic weights (B, S) of ``net``, in projection order."""
        if self._projs is None:
            self._projs = [net.plastic[n] for n in self.names]
        ws = [p._buffers["weight"] for p in self._projs]
        ptrs = list(map(torch.Tensor.data_ptr, ws))
        # by address: the tensors are held (a replaced one cannot reuse an address) and a
        # moved storage (share_memory_, set_) changes it
        if ptrs != self._w_ptrs:
            B = net._buffers["seeds"].shape[0]
            for name, w in zip(self.names, ws):
                if not (w.is_contiguous() and w.dtype == torch.float32 and w.dim() == 2
                        and w.shape[0] == B):
                    raise ValueError(f"plastic weight {name} must be a contiguous float32 "
                                     f"({B}, n_synapses) tensor; got {w.dtype} "
                                     f"{tuple(w.shape)}")
            for p, w in enumerate(ws):
                self._wp[p] = w.data_ptr()
            self._w_seen, self._w_ptrs = ws, ptrs
        return self._wp
