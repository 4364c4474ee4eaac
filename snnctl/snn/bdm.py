"""The BDM-SNN: what the basal-ganglia decision network is, apart from how it runs.

Populations (``ns`` >= 1 states, ``na`` >= 2 actions) and the projection table below are the
whole description: sizes follow from ns and na, every weight is a field of
:class:`~snnctl.snn.config.BDMSNNConfig`. A backend (:mod:`snnctl.snn.backends`) simulates it;
:meth:`BDMSNN.forward` validates the input once and hands it over; :class:`Decision` has one
contract.

Dynamics. Every neuron is the LIF of :mod:`snnctl.snn.lif`. The network is updated
synchronously: a spike emitted on step t reaches its targets on step t + 1 (one-step
synaptic delay on every projection). Each decision starts from rest and runs:

* DLPFC: one-hot input current ``input_current`` into the neuron of the current state.
* StrD1 (s, a) races StrD1 (s, a') - plastic weight from DLPFC s, exploration noise, lateral
  inhibition within the state; the winner inhibits GPi a (direct pathway, Go). StrD2 (s, a)
  inhibits GPe a, which releases GPi a (indirect pathway, NoGo). STN drives GPi and GPe;
  GPe inhibits STN.
* GPi is tonically active (bias current) and holds Th silent; a step without GPi a lets Th a
  fire (Th is driven by DLPFC); Th a drives PM a; PM neurons inhibit each other.
* PM a feeds back to the striatal neurons of action a (efference copy): the chosen action's
  StrD1/StrD2 neurons fire after their DLPFC input, so the eligibility follows the choice.
* Readout ``first_spike``: the action of the first step with a PM spike, then
  ``feedback_steps`` more steps for the efference copy; a network silent for ``max_steps``
  takes a random action. ``count``: the PM neuron with most spikes over
  ``count_window_steps``. Ties go to the candidate with the largest tie-break value (seeded).
* Exploration: Gaussian noise current into the current state's StrD1 neurons, std
  ``explore_std / sqrt(1 + visits/explore_half_visits)`` (visits per network and state).

Currents (the precision both backends follow, so that their spikes agree bit for bit): the
input of neuron j on step t is ``(const_j + noise_j) + syn_j`` in float64, rounded once to the
network's dtype, with ``const`` the bias (plus the input current), ``noise`` = table value *
std, and ``syn`` the sum of the (signed) weights of the synapses whose pre-synaptic neuron
spiked on step t - 1 (weights of the network's dtype: their float64 sum is exact, so its
order does not matter).

Randomness is per network, so that B networks in one call equal B single calls: a fixed table
of ``NOISE_TABLE_SIZE`` standard normals (seed ``NOISE_TABLE_SEED``) is read by each network
from its own position (``noise_pos``: start drawn from the network's seed, advanced by
``noise_window`` per decision: ``horizon * na`` exploration values, then ``na`` tie-breaks).
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from snnctl.snn.backends import select_backend
from snnctl.snn.config import BDMSNNConfig
from snnctl.snn.lif import LIFParams
from snnctl.snn.nograd import no_grad
from snnctl.snn.noise import mix_seed
from snnctl.snn.projections import PlasticProjection, Projection, make_mask
from snnctl.snn.structure import (
    POPULATIONS,
    PROJECTIONS,
    Decision,
    Traces,
    population_sizes,
)
from snnctl.snn.typed import ModuleMap, buffers

Seeds = Sequence[int] | np.ndarray | torch.Tensor
"""(B,) integer seeds of B networks: a sequence, an array or a tensor."""

_VERSION = operator.attrgetter("_version")
"""A tensor's version counter (grows with every in-place change)."""
SMALL_BATCH = 64
"""Up to this many networks, input states are range-checked in Python (a reduction costs
more at that size)."""


class BDMSNN(nn.Module):
    """B independent BDM-SNNs (batch first); ``forward(state)`` makes one decision each.

    Args:
        config: network constants (``config.backend`` picks the backend).
        n_states: ns (one DLPFC neuron per state), >= 1.
        n_actions: na (one PM neuron per action), >= 2.
        batch: B networks.
        seeds: (B,) seed of each network (its exploration and tie-breaks); default 0..B-1.
    """

    bias: torch.Tensor
    """(N,) bias current of every neuron (a buffer)."""
    visits: torch.Tensor
    """(B, ns) decisions taken in each state (a buffer; drives the exploration's decay)."""
    noise_pos: torch.Tensor
    """(B,) int64 position of each network in the noise table (a buffer)."""
    seeds: torch.Tensor
    """(B,) int64 seed of each network (a buffer)."""

    def __init__(self, config: BDMSNNConfig, n_states: int, n_actions: int = 2,
                 batch: int = 1, seeds: Seeds | None = None):
        super().__init__()
        for name, v, low in (("n_states", n_states, 1), ("n_actions", n_actions, 2)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < low:
                raise ValueError(f"{name}={v!r} must be an integer >= {low}")
        self.config = config
        self.ns, self.na = int(n_states), int(n_actions)
        self.dtype = getattr(torch, config.dtype)
        sizes = population_sizes(self.ns, self.na)
        self.slices: dict[str, slice] = {}
        start = 0
        for name, n in sizes.items():
            self.slices[name] = slice(start, start + n)
            start += n
        self.n_neurons = start
        self.lif_params: LIFParams = config.lif_params()
        """The parameters of every neuron (one LIF type for every population)."""
        bias = torch.zeros(self.n_neurons, dtype=self.dtype)
        for p in POPULATIONS:
            if p.bias_field is not None:
                bias[self.slices[p.name]] = getattr(config, p.bias_field)
        self.register_buffer("bias", bias)
        self.fixed: ModuleMap[Projection] = ModuleMap()
        self.plastic: ModuleMap[PlasticProjection] = ModuleMap()
        self.dopamine_sign: dict[str, int] = {}
        for spec in PROJECTIONS:
            mask = make_mask(spec.pattern, sizes[spec.source], sizes[spec.target], self.na)
            w = float(getattr(config, spec.weight_field))
            if spec.plastic:
                self.plastic[spec.name] = PlasticProjection(
                    mask, spec.sign, w, config.w_min, float(getattr(config, spec.w_max_field)),
                    self.na, dtype=self.dtype)
                self.dopamine_sign[spec.name] = spec.dopamine_sign
            else:
                self.fixed[spec.name] = Projection(mask, spec.sign, w, dtype=self.dtype)
        self.specs = {s.name: s for s in PROJECTIONS}
        sizes_p = [p.n_synapses for p in self.plastic.values()]
        self.synapse_offsets: dict[str, int] = dict(
            zip(self.plastic.keys(), np.cumsum([0] + sizes_p[:-1]).tolist()))
        """Start of each plastic projection's synapses in a rule's (B, S) eligibility."""
        self.n_plastic_synapses = int(sum(sizes_p))
        self.explore = True
        """Exploration noise on (learning) or off (evaluation)."""
        self._w_key: tuple = ()
        self._w_cache: torch.Tensor | None = None
        self._checked: tuple = (torch.zeros(0), -1)
        self.register_buffer("visits", torch.zeros(0))
        self.register_buffer("noise_pos", torch.zeros(0, dtype=torch.int64))
        self.register_buffer("seeds", torch.zeros(0, dtype=torch.int64))
        self.backend = select_backend(config.backend, self)
        """The backend that simulates the decisions (``backend.name``)."""
        self.resize(batch, seeds)

    # ------------------------------------------------------------------------------------
    @property
    def batch(self) -> int:
        return int(buffers(self)["seeds"].shape[0])


    @property
    def horizon(self) -> int:
        """Steps of one decision at most."""
        c = self.config
        return c.max_steps if c.readout == "first_spike" else c.count_window_steps

    @property
    def noise_window(self) -> int:
        """Table values one decision reads (fixed, so the stream does not depend on timing)."""
        return self.horizon * self.na + self.na

    def resize(self, batch: int, seeds: Seeds | None = None) -> None:
        """Fresh networks (initial weights, no visits) for ``batch`` seeds."""
        if not isinstance(batch, (int, np.integer)) or batch < 1:
            raise ValueError(f"batch={batch!r} must be an integer >= 1")
        seeds_t = (torch.arange(batch, dtype=torch.int64) if seeds is None
                   else torch.as_tensor(np.asarray(seeds, dtype=np.int64)))
        if seeds_t.shape != (batch,):
            raise ValueError(f"seeds must have shape ({batch},); got {tuple(seeds_t.shape)}")
        dev = self.bias.device
        self.seeds = seeds_t.to(dev)
        self.noise_pos = mix_seed(self.seeds)
        self.visits = torch.zeros(batch, self.ns, dtype=self.dtype, device=dev)
        for proj in self.plastic.values():
            proj.resize(batch)
        self.reset_state()

    def reseed(self, seeds: Seeds) -> None:
        """New seeds (B,) for the networks' noise streams; weights and visits are kept."""
        seeds_t = torch.as_tensor(np.asarray(seeds, dtype=np.int64))
        if seeds_t.shape != (self.batch,):
            raise ValueError(f"seeds must have shape ({self.batch},); got "
                             f"{tuple(seeds_t.shape)}")
        self.seeds = seeds_t.to(self.bias.device)
        self.noise_pos = mix_seed(self.seeds)

    def reset_state(self) -> None:
        """Clear every membrane (weights and visits are kept). Every decision starts from
        rest anyway: nothing of a decision carries into the next but the weights, the visit
        counts and the noise positions."""

    def _apply(self, fn: Callable[[torch.Tensor], torch.Tensor], *args: Any,
               **kwargs: Any) -> BDMSNN:
        out = super()._apply(fn, *args, **kwargs)
        self._w_key, self._w_cache, self._checked = (), None, (torch.zeros(0), -1)
        self.__dict__.pop("_watch", None)
        self.dtype = self.bias.dtype
        self.backend = select_backend(self.config.backend, self)   # re-checked for the new
        return out                                                 # dtype / device

    # --- read-only views for backends and rules ----------------------------------------------
    def __setattr__(self, name: str, value: torch.Tensor | nn.Module) -> None:
        if name == "bias":
            self.__dict__["_bias_generation"] = self.__dict__.get("_bias_generation", 0) + 1
        super().__setattr__(name, value)

    def weight_key(self) -> tuple[int, int, int]:
        """Changes whenever a fixed weight, a mask or the bias changes: in place (the sum of
        the tensors' version counters, which only grow) or replaced (generation counters)."""
        watch = self.__dict__.get("_watch")
        gens = (Projection.generation, self.__dict__.get("_bias_generation", 0))
        if watch is None or watch[0] != gens:
            ts = [t for p in self.fixed.values() for t in (buffers(p)["weight"],
                                                           buffers(p)["mask"])]
            watch = (gens, ts + [buffers(self)["bias"]])
            self.__dict__["_watch"] = watch
        return gens + (sum(map(_VERSION, watch[1])),)

    def fan_out(self) -> torch.Tensor:
        """(N,) float64: how many synapses each neuron's spike reaches (every projection, fixed
        and plastic: the structure, whatever the weights), for synaptic-operation counts."""
        out = torch.zeros(self.n_neurons, dtype=torch.float64)
        for name, proj in self.fixed.items():
            src = self.slices[self.specs[name].source]
            out[src] += proj.mask.to(torch.float64).sum(dim=1)
        for name, plastic in self.plastic.items():
            src = self.slices[self.specs[name].source]
            out[src] += torch.bincount(plastic.pre_idx.to(torch.int64),
                                       minlength=src.stop - src.start).to(torch.float64)
        return out

    def fixed_weights(self) -> torch.Tensor:
        """(N, N) signed weights [pre, post] of every fixed projection (cached)."""
        key = self.weight_key()
        if self._w_cache is None or key != self._w_key:
            W = torch.zeros(self.n_neurons, self.n_neurons, dtype=self.dtype,
                            device=self.bias.device)
            for name, proj in self.fixed.items():
                spec = self.specs[name]
                W[self.slices[spec.source], self.slices[spec.target]] += proj.effective()
            self._w_cache, self._w_key = W, key
        return self._w_cache

    def synapses(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(pre, post) global neuron indices of plastic projection ``name``'s synapses."""
        spec, proj = self.specs[name], self.plastic[name]
        return (self.slices[spec.source].start + proj.pre_idx,
                self.slices[spec.target].start + proj.post_idx)

    def population(self, raster: torch.Tensor, name: str) -> torch.Tensor:
        """The columns of population ``name`` of a (..., N) tensor."""
        return raster[..., self.slices[name]]

    def weights(self) -> dict[str, torch.Tensor]:
        """Plastic weights (B, ns, na) by projection name (magnitudes)."""
        return {name: p.weight.view(-1, self.ns, self.na) for name, p in self.plastic.items()}

    # --- decisions ------------------------------------------------------------------------
    def check_state(self, state: Any) -> torch.Tensor:
        """``state`` (a tensor or an array-like) as the (B,) int64 tensor a decision takes (on
        the network's device); raises ``ValueError`` for a wrong shape or a value outside
        [0, ns)."""
        cached, version = self._checked
        if state is cached and state._version == version:
            return state
        B = self.batch
        dev = buffers(self)["bias"].device
        if isinstance(state, torch.Tensor):
            st = state
            if st.dtype is not torch.int64 or st.device != dev:
                if st.is_floating_point() and not bool((st == st.round()).all()):
                    raise ValueError(f"state values must be whole numbers; got {st.tolist()}")
                st = st.detach().to(dtype=torch.int64, device=dev)
        else:
            a = np.asarray(state)
            if a.dtype.kind == "f" and not np.array_equal(a, np.round(a)):
                raise ValueError(f"state values must be whole numbers; got {a.tolist()}")
            st = torch.from_numpy(np.ascontiguousarray(a, dtype=np.int64)).to(dev)
        if st.shape != (B,):
            raise ValueError(f"state must have shape ({B},); got {tuple(st.shape)}")
        if not st.is_contiguous():
            st = st.contiguous()
        if B <= SMALL_BATCH and st.is_cpu:
            vals = st.numpy().tolist()               # (cheaper than a reduction when small)
            lo, hi = min(vals), max(vals)
        else:
            lo, hi = (int(x) for x in torch.aminmax(st))
        if lo < 0 or hi >= self.ns:
            raise ValueError(f"state values must be in [0, {self.ns}); got min {lo}, max {hi}")
        self.__dict__["_checked"] = (st, st._version)   # (not Module.__setattr__: a hot path)
        return st

    @no_grad
    def prepare(self) -> None:
        """Have the backend build what it caches for this network now (its first decision
        then costs what every later one does)."""
        self.backend.prepare(self)

    def forward(self, state: torch.Tensor, traces: Traces | None = None,
                record: bool = False) -> Decision:
        """One decision of every network for its (B,) input state.

        Args:
            state: (B,) int64 state of each network (a tensor or an array).
            traces: integrate these eligibility traces during the decision (a learning rule
                passes them through its forward pre-hook); None: no learning bookkeeping.
            record: keep every neuron's spikes (:attr:`Decision.raster`).
        """
        st = self.check_state(state)
        if traces is not None:
            e = traces.eligibility
            if e.shape != (self.batch, self.n_plastic_synapses) or e.dtype != self.dtype:
                raise ValueError(f"eligibility must be a ({self.batch}, "
                                 f"{self.n_plastic_synapses}) {self.dtype} tensor; got "
                                 f"{e.dtype} {tuple(e.shape)} (resize the rule with the network)")
        return self.backend.decide(self, st, self.explore, traces, record)
