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
network, state and decision and is computed once; the plastic DLPFC->striatum current is then
one (B, N) tensor per decision, currents and noise are prepared for many steps at once, and
the stop is looked for lazily (small batches) or finished networks are dropped from the
running batch (large batches). The spikes of every step a network runs, the decisions, steps
and visits are bit-identical to the reference; the rule's eligibility (and so the weights)
equal it up to floating-point summation order. On the large-batch path a network is not
simulated after its own ``steps`` (its raster entries there stay 0; nothing reads them).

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
from .lif import LIF, LIFState, lif_step, lif_step_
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
    """(T, B, N) spikes (0/1, network dtype) of every neuron on the steps that were run
    (entries of network b at steps >= ``steps[b]`` may be 0 on the large-batch fast path)."""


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

    @torch.no_grad()
    def forward(self, state: torch.Tensor) -> Decision:
        """One decision of every network for its (B,) int64 input state."""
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
        return Decision(action=action, steps=steps, silent=silent, state=state, raster=raster)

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
