"""Reward-modulated STDP as hook-based learning-rule objects (no autograd anywhere).

A rule attaches to a :class:`~snnctl.snn.bdm.BDMSNN` with forward hooks on the network: at
the start of a decision it clears its bookkeeping, at the end it turns the decision's raster
(pre-synaptic arrivals and post-synaptic spikes of every plastic synapse, read from the
raster's columns) into STDP and eligibility. :meth:`RSTDPRule.reward` then delivers
dopamine and changes the weights in place under ``torch.no_grad()``. Traces, eligibility, dopamine and the reward baseline are buffers
(``state_dict()`` holds them). D1 and D2 are modulated with opposite signs
(``ProjectionSpec.dopamine_sign``).

The STDP of a decision is computed when it ends, from the recorded spikes (a trace is a
linear filter, so the result equals the step-by-step recursion; one batched operation per
decision instead of several per step). Spike times: a pre-synaptic spike *arrives* at a synapse on the step after it is emitted
(the network's one-step delay); STDP pairs arrivals with post-synaptic spikes. A pairing on
the same step counts as pre before post (the arrival caused the spike).

On the CPU in float32 with the fast path (:meth:`RSTDPRule._fast`) the bookkeeping works on
NumPy views of the buffers, or in the compiled kernel (``_kernel.c``: ``rule_accumulate``,
``rule_settle_pending``, ``rule_reward_td``, ``rule_release``), which performs the same
float32 operations in the same order: the same numbers bit for bit. Elsewhere (float64,
another device, the reference path) it is torch.

Rules:

* ``snnctl`` (:class:`SnnctlRSTDP`, the paper's description):
  x_pre <- x_pre*exp(-dt/tau+) + pre, x_post <- x_post*exp(-dt/tau-) + post,
  stdp = A+ * x_pre (*) post - A- * pre (*) x_post(previous step);
  the STDP traces start from zero with every decision (the neurons do too);
  eligibility c <- c*exp(-dt/tau_c) + stdp, every step, carried across decisions;
  dopamine d <- d*exp(-1/tau_d) + release, dw = eta * sign * d * c, bounded to
  [w_min, w_max]. The release is a reward-prediction error. Default (``baseline="td"``): the
  temporal-difference error of a per-network, per-state critic V (the striatum's value, as
  in actor-critic models of the basal ganglia), delta = (1-g)*r + g*V(s') - V(s),
  V(s) <- V(s) + rate*delta; the reward of a decision waits (``pending_reward``) until the
  next decision names s' (the forward pre-hook settles it before that decision runs, so it
  meets the eligibility of the decision that earned it) or, when the episode terminated, is
  settled at once with V(s') = 0. ``baseline="state"``: r - a running reward average of
  the state (a one-step prediction error); ``"none"``: r.
* ``braincog`` (:class:`BraincogRSTDP`, the reference's rule, fixed): x <- 0.99*x + pre;
  e <- 0.8*e + outer(x, post) (potentiation only), reset every decision; at a reward r:
  R = 1 except R = r on the synapses (s, chosen a); dW = sign * R (*) e; on the row of state s
  the entries are z-scored, added to W, divided by the row maximum and clamped >= 0.
  Fixes: a row with (near) zero std is left unchanged (the reference gives NaN), every one of
  the na entries is normalised (the reference normalises two), a row whose maximum is <= 0 is
  not divided; the row maximum is scaled to ``w_max`` and the result bounded to
  [w_min, w_max] so the network's weight range is kept.
"""

from __future__ import annotations

import ctypes
import math
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import nn

from . import ckernel
from .bdm import BDMSNN, Decision
from .config import BDMSNNConfig
from .nograd import no_grad


def decay_kernel(T: int, decay: float, inclusive: bool, dtype: torch.dtype,
                 device: torch.device) -> torch.Tensor:
    """(T, T) K with trace[t] = sum_k K[t, k] * spikes[k] for a trace x <- decay*x + spikes.

    ``inclusive``: the trace on step t includes step t (K[t, k] = decay^(t-k), k <= t);
    otherwise it is the trace of the previous step (decay^(t-1-k), k < t).
    """
    t = torch.arange(T, device=device, dtype=dtype)
    lag = t[:, None] - t[None, :]
    if not inclusive:
        lag = lag - 1
    K = torch.where(lag >= 0, torch.as_tensor(decay, dtype=dtype, device=device) ** lag.clamp_min(0),
                    torch.zeros((), dtype=dtype, device=device))
    return K


def _row_array(x, n: int, what: str) -> np.ndarray:
    """``x`` (a CPU tensor or array-like) as an (n,) NumPy array (a view where it can be); a
    wrong shape raises ``ValueError`` naming ``what``."""
    a = x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if a.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},); got {tuple(a.shape)}")
    return a


def _flat_array(x, dtype, n: int, what: str) -> np.ndarray:
    """:func:`_row_array` as a C-contiguous array of ``dtype`` (converted as ``astype``)."""
    a = _row_array(x, n, what)
    if a.dtype != dtype or not a.flags.c_contiguous:
        a = np.ascontiguousarray(a, dtype=dtype)
    return a


def _stage_in(dest: np.ndarray, x, what: str) -> None:
    """Copy :func:`_row_array` of ``x`` into the (n,) array ``dest``, converting as
    ``astype`` would."""
    np.copyto(dest, _row_array(x, dest.shape[0], what), casting="unsafe")


def _check_last_state(bad: int, rule: "RSTDPRule") -> None:
    """Raise if the compiled kernel skipped rows whose ``last_state`` is out of range (a
    corrupted checkpoint or a direct write; NumPy would raise IndexError)."""
    if bad:
        ls = rule.last_state
        raise ValueError(f"last_state holds values outside [0, {rule.baseline.shape[1]}) in "
                         f"{bad} rows (min {int(ls.min())}, max {int(ls.max())}); those rows "
                         f"were not settled")


def _dopamine_decay(c: BDMSNNConfig) -> float:
    """Per-decision dopamine decay exp(-1/tau_d) (0 when tau_d = 0: no carry-over)."""
    return math.exp(-1.0 / c.tau_dopamine_decisions) if c.tau_dopamine_decisions > 0 else 0.0


class RSTDPRule(nn.Module):
    """Common machinery: hooks, per-projection eligibility buffers, the last decision."""

    settles_td = False
    """The rule delivers TD errors (holds rewards until the next state: ``_settle_np``)."""

    def __init__(self, network: BDMSNN, config: Optional[BDMSNNConfig] = None):
        super().__init__()
        self.config = config or network.config
        self.names: List[str] = list(network.plastic.keys())
        self._network = [network]  # not a submodule: the rule's state_dict holds only its own
        self._pre: Dict[str, List[torch.Tensor]] = {n: [] for n in self.names}
        self._handles: list = []
        self._allocate(network.batch)
        self.attach()

    @property
    def network(self) -> BDMSNN:
        return self._network[0]

    def _allocate(self, batch: int) -> None:
        net = self.network
        dev, dt = net.bias.device, net.dtype
        sizes = [net.plastic[n].n_synapses for n in self.names]
        self._offsets = dict(zip(self.names, torch.tensor([0] + sizes).cumsum(0).tolist()))
        self._sizes = dict(zip(self.names, sizes))
        self.register_buffer("elig", torch.zeros(batch, sum(sizes), dtype=dt, device=dev))
        cols = [net.slices[net.specs[n].target].start + net.plastic[n].post_idx
                for n in self.names]
        self.register_buffer("post_cols", torch.cat(cols).to(dev), persistent=False)
        pcols = [net.slices[net.specs[n].source].start + net.plastic[n].pre_idx
                 for n in self.names]
        self.register_buffer("pre_cols", torch.cat(pcols).to(dev), persistent=False)
        self._ar = torch.zeros(0, dtype=torch.int64)
        self._pow_cache: Dict = {}
        self._active: Optional[torch.Tensor] = None
        self._arrivals: Optional[torch.Tensor] = None
        self._arrivals_key: tuple = ()
        self._active_key: tuple = ()
        self._kernels: Dict = {}
        self.register_buffer("dopamine", torch.zeros(batch, dtype=dt, device=dev))
        self.register_buffer("baseline", torch.zeros(batch, net.ns, dtype=dt, device=dev))
        self.register_buffer("last_state", torch.zeros(batch, dtype=torch.int64, device=dev))
        self.register_buffer("last_action", torch.zeros(batch, dtype=torch.int64, device=dev))
        self.register_buffer("has_decision", torch.zeros(batch, dtype=torch.bool, device=dev))
        # A reward waiting for the next state (baseline "td": the TD error needs V(s')).
        self.register_buffer("pending_reward", torch.zeros(batch, dtype=dt, device=dev))
        self.register_buffer("has_pending", torch.zeros(batch, dtype=torch.bool, device=dev))

    def resize(self, batch: int) -> None:
        """Fresh rule state for ``batch`` networks."""
        self._allocate(batch)

    def eligibility(self, name: str) -> torch.Tensor:
        """(B, n_synapses) eligibility of projection ``name`` (a view into ``elig``)."""
        o = self._offsets[name]
        return self.elig[:, o:o + self._sizes[name]]

    # --- hooks ------------------------------------------------------------------------------
    def attach(self) -> None:
        """Register the forward hooks (idempotent)."""
        if self._handles:
            return
        net = self.network
        self._handles.append(net.register_forward_pre_hook(self._on_decision_start))
        self._handles.append(net.register_forward_hook(self._on_decision_end))

    def detach(self) -> None:
        """Remove the hooks; the network then runs without learning bookkeeping."""
        for h in self._handles:
            h.remove()
        self._handles = []

    def _fast(self) -> bool:
        """The CPU float32 bookkeeping (NumPy views of the buffers, or the compiled kernel)
        applies: the fast path on the CPU in float32."""
        e = self._buffers["elig"]
        cached = self.__dict__.get("_fast_for")
        if cached is not None and cached[0] is e:
            return cached[1]
        fast = (self.network.config.fast_path and e.device.type == "cpu"
                and e.dtype == torch.float32)
        self.__dict__["_fast_for"] = (e, fast)
        return fast

    def _lib(self):
        """The compiled kernel when ``compiled`` is on and it could be built, else None."""
        cached = self.__dict__.get("_lib_for")
        cfg = self.network.config
        if cached is not None and cached[0] is cfg:
            return cached[1]
        lib = ckernel.library() if cfg.compiled else None
        self.__dict__["_lib_for"] = (cfg, lib)
        return lib

    def _on_decision_start(self, module, inputs) -> None:
        for lst in self._pre.values():
            lst.clear()
        if self.settles_td and self.config.baseline == "td" and self._fast():
            B = self._buffers["has_pending"].shape[0]
            state = inputs[0]
            lib = self._lib()
            if not (isinstance(state, torch.Tensor) and state.shape == (B,)
                    and state.dtype == torch.int64 and state.device.type == "cpu"
                    and state.is_contiguous()):
                # as the forward reads it (it raises on a wrong shape)
                state = (state.detach().cpu().numpy() if isinstance(state, torch.Tensor)
                         else np.asarray(state))
                if state.shape != (B,):
                    return
                state = torch.from_numpy(np.ascontiguousarray(state, dtype=np.int64))
            if lib is not None:
                bad = lib.rule_settle_pending(self._rule_spec(), 0, B, state.data_ptr())
                _check_last_state(bad, self)
                # the buffers were checked for this decision: its post-hook reuses the key
                self.__dict__["_decision_key"] = self.__dict__["_rule_spec_cache"][0]
                return
            hp = self.has_pending.numpy()
            if hp.any():
                self._settle_np(hp.copy(), state.numpy())
            return
        if bool(self.has_pending.any()):
            # The state of this decision is the s' of the pending reward's decision.
            state = torch.as_tensor(inputs[0], dtype=torch.int64, device=self.dopamine.device)
            self._settle(self.has_pending, state.reshape(-1))

    def _active_synapses(self) -> Optional[torch.Tensor]:
        """(ns, k) indices into ``elig`` of the synapses whose pre-synaptic neuron is the
        DLPFC neuron of each state, or None when the decision's STDP must be computed on
        every synapse.

        When the network's DLPFC train is known (:meth:`BDMSNN._dlpfc_trains`: only the
        current state's DLPFC neuron ever fires) every other synapse has no arrival and so
        no STDP (0 * trace = 0 exactly): the decision then only adds to these k synapses and
        only decays the others, with the same result."""
        net = self.network
        key = (net.config.fast_path, net.ns, self._buffers["pre_cols"].device)
        if self._active_key == key:
            return self._active
        self._active, self._active_key = None, key
        sl = net.slices["DLPFC"]
        if not net.config.fast_path or net._dlpfc_trains() is None:
            return None
        if bool(((self.pre_cols < sl.start) | (self.pre_cols >= sl.stop)).any()):
            return None
        rows = [torch.nonzero(self.pre_cols == sl.start + st).flatten() for st in range(net.ns)]
        if len({r.numel() for r in rows}) != 1:
            return None
        self._active = torch.stack(rows)
        return self._active

    @no_grad
    def _on_decision_end(self, module, inputs, out: Decision) -> None:
        active = self._active_synapses()
        if (out.post is not None and active is not None
                and self._buffers["elig"].device.type == "cpu"):
            # The network's kernel hands over exactly the spikes the rule reads: the
            # post-synaptic neurons of the input state's synapses, in the order of ``active``
            # (projections in order, then synapses); their arrivals are the DLPFC train.
            if self._accumulate_c(out, active):
                return
            st = out.state.numpy()
            self._accumulate_shared(self._arrival_train(self.network.horizon), out.post,
                                    out.steps, torch.from_numpy(active.numpy()[st]))
            self.last_state.numpy()[:] = st
            self.last_action.numpy()[:] = out.action.numpy()
            self.has_decision.numpy()[:] = True
            return
        raster = out.raster
        T, B = raster.shape[0], raster.shape[1]
        if active is not None:
            # Only the current state's synapses have arrivals, all of them the DLPFC train.
            syn = active[out.state]                                       # (B, k)
            flat = (self._arange(B)[:, None] * raster.shape[2] + self.post_cols[syn]).flatten()
            post = raster.reshape(T, -1).index_select(1, flat).view(T, B, -1)
            self._accumulate_shared(self._arrival_train(T), post, out.steps, syn)
        else:
            valid = (self._arange(T)[:, None] < out.steps[None, :]).to(raster.dtype)[..., None]
            post = raster[:, :, self.post_cols] * valid
            # Arrivals: the pre-synaptic spike of step t - 1 reaches the synapse on step t.
            pre = torch.zeros_like(post)
            torch.mul(raster[:T - 1, :, self.pre_cols], valid[1:], out=pre[1:])
            self._accumulate(pre, post, out.steps)
        self.last_state.copy_(out.state)
        self.last_action.copy_(out.action)
        self.has_decision.fill_(True)

    def _accumulate_c(self, out: Decision, active: torch.Tensor) -> bool:
        """The kernel's decision folded into the eligibility by the compiled kernel
        (``rule_accumulate``: the NumPy bookkeeping's numbers); False where it does not
        apply (no compiled kernel, the NumPy kernel's sparse spikes, another rule)."""
        return False

    def _arrival_train(self, T: int) -> torch.Tensor:
        """(T,) arrivals at the current state's synapses: the DLPFC train one step late."""
        train = self.network._dlpfc_trains()[1]
        key = (T, train.data_ptr())
        if self._arrivals_key != key:
            a = torch.zeros(T, dtype=train.dtype, device=train.device)
            a[1:] = train[:T - 1]
            self._arrivals, self._arrivals_key = a, key
        return self._arrivals

    def _accumulate_shared(self, pre: torch.Tensor, post: torch.Tensor, steps: torch.Tensor,
                           syn: torch.Tensor) -> None:
        """:meth:`_accumulate` when every given synapse has the same arrivals ``pre`` (T,)
        (masking beyond each network's ``steps`` is left to the decision weights, which are
        0 there); the others had none. ``post``: (T, B, k) unmasked spikes of synapses
        ``syn`` (B, k). Equal to :meth:`_accumulate` up to floating-point rounding."""
        raise NotImplementedError

    def _shared_G(self, pre: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """(T, B) G with delta[b, j] = sum_t post[t, b, j] G[t, b] for arrivals ``pre`` (T,)
        shared by every synapse, for networks that ran ``steps`` (B,) steps."""
        raise NotImplementedError

    def _shared_delta(self, pre: torch.Tensor, post: torch.Tensor, steps: torch.Tensor
                      ) -> torch.Tensor:
        """(B, k) delta[b, j] = sum_t post[t, b, j] G[t, b] (:meth:`_shared_G`) for the
        (T', B, k) spikes ``post`` (0/1 or bool, T' <= T steps; dense, or sparse COO holding
        the spikes' coordinates). On the CPU G depends on a
        network only through its ``steps``, so it is read from a table of every step count
        (computed once per arrival train) at the post spikes and summed per synapse with
        NumPy (a few operations, for any batch; float64 sums)."""
        Tp = post.shape[0]
        if post.device.type != "cpu":
            G = self._shared_G(pre, steps)[:Tp]
            return torch.einsum("tb,tbj->bj", G, post.to(G.dtype))
        G = self._G_table(pre)
        B, k = post.shape[1], post.shape[2]
        if post.is_sparse:                                   # the spikes' coordinates
            t, b, j = post._indices().numpy()
        else:   # the (few) post spikes, found in a (B, T' * k) copy (faster than strided)
            flat = np.flatnonzero(post.numpy().transpose(1, 0, 2).reshape(B, Tp * k))
            b, r = np.divmod(flat, Tp * k)
            t, j = np.divmod(r, k)
        delta = np.bincount(b * k + j, weights=G[steps.numpy()[b], t], minlength=B * k)
        return torch.from_numpy(delta.reshape(B, k).astype(G.dtype))

    def _G_table(self, pre: torch.Tensor) -> np.ndarray:
        """(T + 1, T) float :meth:`_shared_G` of every step count 0..T for arrivals ``pre``
        (T,) on the CPU: row n is G of a network that ran n steps (cached per train)."""
        key = (pre.data_ptr(), pre.shape[0], self.dopamine.dtype)
        cache = self.__dict__.get("_G_tables")
        if cache is None or cache[0] != key:
            n = torch.arange(pre.shape[0] + 1, device=pre.device)
            cache = (key, self._shared_G(pre, n).T.contiguous().numpy())   # (T + 1, T)
            self.__dict__["_G_tables"] = cache
        return cache[1]

    def _arange(self, T: int) -> torch.Tensor:
        if self._ar.numel() < T:
            self._ar = torch.arange(max(T, 64), device=self.dopamine.device)
        return self._ar[:T]

    def _powers(self, decay: float, n: int) -> torch.Tensor:
        """decay ** k for k = 0..n-1 (a slice of one cached table per decay)."""
        size = max(n, self.network.horizon + 2)
        table = self._pow_cache.get(decay)
        if table is None or table.shape[0] < size:
            table = (torch.as_tensor(decay, dtype=torch.float64)
                     ** torch.arange(size, dtype=torch.float64)).to(self.dopamine.dtype)
            self._pow_cache[decay] = table
        return table[:n]

    def _kernel(self, T: int, decay: float, inclusive: bool) -> torch.Tensor:
        """decay_kernel(T, ...) as the top-left block of one cached kernel."""
        key = (decay, inclusive)
        size = max(T, self.network.horizon)
        if key not in self._kernels or self._kernels[key].shape[0] < size:
            self._kernels[key] = decay_kernel(size, decay, inclusive, self.dopamine.dtype,
                                              self.dopamine.device)
        return self._kernels[key][:T, :T]

    def _decision_weights(self, decay: float, steps: torch.Tensor, T: int) -> torch.Tensor:
        """(T, B) decay ** (steps - 1 - t) for t < steps (0 beyond)."""
        pw = self._powers(decay, T + 1)
        lag = steps[None, :] - 1 - self._arange(T)[:, None]
        return torch.where(lag >= 0, pw[lag.clamp(0, T)], torch.zeros((), dtype=pw.dtype))

    def _accumulate(self, pre: torch.Tensor, post: torch.Tensor, steps: torch.Tensor,
                    syn: Optional[torch.Tensor] = None) -> None:
        """Fold one decision's (T, B, S) arrivals and post spikes into the eligibility.

        ``syn``: (B, S) indices into ``elig`` of the S synapses given (default: every synapse,
        in order); the others had no arrival in this decision."""
        raise NotImplementedError

    # --- rule state -------------------------------------------------------------------------
    def reset_state(self, rows: Optional[torch.Tensor] = None) -> None:
        """Clear traces, eligibility and dopamine (of ``rows``, default all); baseline kept."""
        sel = slice(None) if rows is None else rows
        self.elig[sel] = 0
        self.dopamine[sel] = 0
        self.has_decision[sel] = False
        self.has_pending[sel] = False
        for lst in self._pre.values():
            lst.clear()

    def _reward_rows(self, r: torch.Tensor, mask: Optional[torch.Tensor]
                     ) -> Tuple[torch.Tensor, torch.Tensor]:
        """``r`` as a (B,) tensor of the rule's dtype, and the rows that learn from it (a
        decision to credit, and in ``mask``); a wrong shape raises ``ValueError``."""
        r = torch.as_tensor(r, dtype=self.dopamine.dtype, device=self.dopamine.device)
        if r.shape != self.dopamine.shape:
            raise ValueError(f"reward must have shape {tuple(self.dopamine.shape)}; "
                             f"got {tuple(r.shape)}")
        if mask is not None:
            mask = torch.as_tensor(mask, dtype=torch.bool, device=self.dopamine.device)
        active = self.has_decision if mask is None else (self.has_decision & mask)
        return r, active

    def reward(self, r: torch.Tensor, mask: Optional[torch.Tensor] = None,
               terminal: Optional[torch.Tensor] = None) -> None:
        """Deliver reward ``r`` (B,) for the last decision; rows where ``mask`` is False skip.

        ``terminal`` (B,) bool: the reward ended the row's episode (no next state). Each may
        be a tensor or an array (converted to the rule's dtype / bool); a wrong shape raises
        ``ValueError``."""
        raise NotImplementedError

    def _settle(self, rows: torch.Tensor, next_state: Optional[torch.Tensor]) -> None:
        """Deliver the pending rewards of ``rows`` (B,) bool, given the next state (B,) of
        each row (None: terminal, no next state)."""
        raise NotImplementedError

    def _settle_np(self, rows: np.ndarray, next_state: Optional[np.ndarray]) -> None:
        """:meth:`_settle` on NumPy arrays (the CPU float32 bookkeeping, :meth:`_fast`);
        ``rows`` must not be a view of ``has_pending``."""
        raise NotImplementedError


class SnnctlRSTDP(RSTDPRule):
    """snnctl's R-STDP: STDP +/-, eligibility across decisions, dopamine with decay."""

    settles_td = True

    @no_grad
    def _accumulate(self, pre, post, steps, syn=None) -> None:
        c = self.config
        T = pre.shape[0]
        g_plus = math.exp(-c.dt_steps / c.tau_plus_steps)
        g_minus = math.exp(-c.dt_steps / c.tau_minus_steps)
        g_c = math.exp(-c.dt_steps / c.tau_elig_steps)
        x_pre = (self._kernel(T, g_plus, True) @ pre.reshape(T, -1)).view_as(pre)
        x_post_prev = (self._kernel(T, g_minus, False) @ post.reshape(T, -1)).view_as(post)
        stdp = c.a_plus * x_pre * post - c.a_minus * x_post_prev * pre       # (T, B, S)
        # c_end = c * g_c^steps + sum_{t < steps} g_c^(steps-1-t) stdp[t]
        w = self._decision_weights(g_c, steps, T)
        carry = self._powers(g_c, T + 2)[steps.clamp_max(T + 1)]
        delta = torch.einsum("tb,tbs->bs", w, stdp)
        self.elig.mul_(carry[:, None])
        if syn is None:
            self.elig.add_(delta)
        else:
            self.elig.scatter_add_(1, syn, delta)

    def _shared_G(self, pre, steps):
        # delta[b, j] = sum_t w[t, b] (A+ x_pre[t] post[t, b, j] - A- pre[t] x_post_prev[t, b, j])
        #             = sum_k post[k, b, j] G[k, b],  G = w A+ x_pre - K-^T (w A- pre)
        c = self.config
        T = pre.shape[0]
        g_plus = math.exp(-c.dt_steps / c.tau_plus_steps)
        g_minus = math.exp(-c.dt_steps / c.tau_minus_steps)
        g_c = math.exp(-c.dt_steps / c.tau_elig_steps)
        x_pre = self._kernel(T, g_plus, True) @ pre                              # (T,)
        w = self._decision_weights(g_c, steps, T)                                # (T, B)
        G = w * (c.a_plus * x_pre)[:, None]
        return G.sub_(self._kernel(T, g_minus, False).T @ (w * (c.a_minus * pre)[:, None]))

    def _accumulate_c(self, out: Decision, active: torch.Tensor) -> bool:
        lib = self._lib()
        if (lib is None or out.columns is None or out.post is None or out.post.is_sparse
                or not self._fast()):
            return False
        spikes = out.spikes
        if spikes.dtype != torch.bool or spikes.stride(2) != 1:
            return False
        net = self.network
        k = net._kernel_obj
        bufs = self._buffers
        B = out.state.shape[0]
        if bufs["elig"].shape[0] != B:
            raise ValueError(f"the decision has {B} networks, the rule {bufs['elig'].shape[0]}:"
                             f" call rule.resize({B}) after network.resize")
        rkey = self.__dict__.pop("_decision_key", None)   # set by this decision's pre-hook
        if rkey is None:
            self._rule_spec()
            rkey = self.__dict__["_rule_spec_cache"][0]
        key = (id(k), id(active), rkey)
        cache = self.__dict__.get("_acc_cache")
        if cache is None or cache[0] != key:
            c = self.config
            T = net.horizon
            G = self._G_table(self._arrival_train(T))
            carry = self._powers(math.exp(-c.dt_steps / c.tau_elig_steps), T + 2).numpy()
            act = np.ascontiguousarray(active.numpy(), dtype=np.int64)
            cols = np.ascontiguousarray(k.post_cols, dtype=np.int64)
            e = bufs["elig"]
            ptr = ckernel.ptr
            spec = ckernel.AccSpec(cols.shape[0], ptr(cols), ptr(act), ptr(G), T, ptr(carry),
                                   e.data_ptr(), e.shape[1], bufs["last_state"].data_ptr(),
                                   bufs["last_action"].data_ptr(),
                                   bufs["has_decision"].data_ptr())
            # (the arrays and tensors it points to are held with it)
            cache = (key, ctypes.byref(spec),
                     (spec, G, carry, act, cols, k, list(bufs.values())))
            self.__dict__["_acc_cache"] = cache
        ref = cache[1]
        args = (out.state.data_ptr(), out.steps.data_ptr(), out.action.data_ptr(),
                spikes.data_ptr(), spikes.shape[0], spikes.stride(0), spikes.stride(1))
        if B < ckernel.THREAD_MIN_BATCH:
            lib.rule_accumulate(ref, 0, B, *args)
        else:
            ckernel.run_ranges(lambda b0, b1: lib.rule_accumulate(ref, b0, b1, *args), B)
        return True

    @no_grad
    def _accumulate_shared(self, pre, post, steps, syn) -> None:
        c = self.config
        T = pre.shape[0]
        g_c = math.exp(-c.dt_steps / c.tau_elig_steps)
        delta = self._shared_delta(pre, post, steps)
        carry = self._powers(g_c, T + 2)[steps.clamp_max(T + 1)]
        if self.elig.device.type == "cpu":
            e = self.elig.numpy()
            e *= carry.numpy()[:, None]
            e[np.arange(e.shape[0])[:, None], syn.numpy()] += delta.numpy()
        else:
            self.elig.mul_(carry[:, None]).scatter_add_(1, syn, delta)

    @no_grad
    def reward(self, r: torch.Tensor, mask: Optional[torch.Tensor] = None,
               terminal: Optional[torch.Tensor] = None) -> None:
        c = self.config
        if c.baseline == "td" and self._fast():
            self._reward_td_fast(r, mask, terminal)
            return
        r, active = self._reward_rows(r, mask)
        if c.baseline == "td":
            # The TD error needs V(s'): kept until the next decision names s' (the forward
            # pre-hook settles it), settled now with V(s') = 0 where the episode terminated.
            self.pending_reward.copy_(torch.where(active, r, self.pending_reward))
            self.has_pending |= active
            if terminal is not None:
                term = torch.as_tensor(terminal, dtype=torch.bool,
                                       device=active.device).reshape(-1) & self.has_pending
                if bool(term.any()):
                    self._settle(term, None)
            return
        rows = torch.arange(r.shape[0], device=r.device)
        if c.baseline == "state":
            b = self.baseline[rows, self.last_state]
            release = r - b
            self.baseline[rows, self.last_state] = b + c.baseline_rate * (r - b) * active.to(r.dtype)
        else:
            release = r
        self._release(release, active)

    @no_grad
    def _settle(self, rows: torch.Tensor, next_state: Optional[torch.Tensor]) -> None:
        c = self.config
        g = c.td_discount
        rows = rows.clone()                      # may be has_pending itself, cleared below
        ls = self.last_state[:, None]
        v = self.baseline.gather(1, ls)                                           # (B, 1)
        # td = (1 - g) * r + g * V(s') - V(s)   (V(s') = 0 at a terminal)
        td = self.pending_reward[:, None] * (1.0 - g)
        if next_state is not None:
            nxt = next_state.clamp(0, self.baseline.shape[1] - 1)[:, None]
            td.add_(self.baseline.gather(1, nxt), alpha=g)
        td.sub_(v)
        act = rows.to(td.dtype)[:, None]
        self.baseline.scatter_add_(1, ls, td * act * c.baseline_rate)
        self.has_pending.logical_and_(rows.logical_not())
        self._release(td[:, 0], rows)

    def _rule_spec(self):
        """ctypes reference to the compiled kernel's ``RuleSpec`` of the current buffers
        (rebuilt when the address of a buffer or weight changed: resize, ``.to()``,
        ``share_memory_()``)."""
        projs = self.__dict__.get("_projs")
        if projs is None:
            projs = [self.network.plastic[n] for n in self.names]
            self.__dict__["_projs"] = projs
        bufs = self._buffers
        ws = [p._buffers["weight"] for p in projs]
        # Keyed by address: the cache holds every tensor it points into, so a replaced tensor
        # cannot reuse an address, and a moved storage (share_memory_, set_) changes it.
        key = (tuple(map(torch.Tensor.data_ptr, bufs.values())),
               tuple(map(torch.Tensor.data_ptr, ws)))
        cache = self.__dict__.get("_rule_spec_cache")
        if cache is not None and cache[0] == key:
            return cache[1]
        c, net = self.config, self.network
        B = bufs["elig"].shape[0]
        for n, w in zip(self.names, ws):
            if w.shape[0] != B:
                raise ValueError(f"the network has {w.shape[0]} rows of {n} weights, the rule "
                                 f"{B}: call rule.resize({w.shape[0]}) after network.resize")
        r = ckernel.RuleSpec()
        r.ns, r.S, r.nproj = bufs["baseline"].shape[1], bufs["elig"].shape[1], len(projs)
        for field, name in (("V", "baseline"), ("pending", "pending_reward"),
                            ("dopamine", "dopamine"), ("elig", "elig"),
                            ("has_pending", "has_pending"), ("has_decision", "has_decision"),
                            ("last_state", "last_state")):
            t = bufs[name]
            if not t.is_contiguous():
                raise ValueError(f"rule buffer {name} must be contiguous")
            setattr(r, field, t.data_ptr())
        r.one_minus_g, r.g = 1.0 - c.td_discount, c.td_discount
        r.rate, r.lr = c.baseline_rate, c.learning_rate
        r.decay = _dopamine_decay(c)
        for i, (n, p, w) in enumerate(zip(self.names, projs, ws)):
            if not (w.is_contiguous() and w.dtype == torch.float32):
                raise ValueError(f"plastic weight {n} must be contiguous float32")
            r.weights[i], r.p_S[i], r.p_off[i] = w.data_ptr(), p.n_synapses, self._offsets[n]
            r.p_sign[i] = float(net.dopamine_sign[n])
            r.p_wmin[i], r.p_wmax[i] = p.w_min, p.w_max
        ref = ctypes.byref(r)
        # The tensors are held with the spec, so that no address in it can be reused.
        self.__dict__["_rule_spec_cache"] = (key, ref, r, list(bufs.values()), ws)
        return ref

    def _reward_td_fast(self, r, mask, terminal) -> None:
        """:meth:`reward` with the TD baseline on the CPU float32 bookkeeping."""
        B = self._buffers["dopamine"].shape[0]
        lib = self._lib()
        if lib is not None:
            stage = self.__dict__.get("_stage")
            if stage is None or stage[0] != B:
                # Persistent inputs of rule_reward_td (a tensor's address costs far less
                # to read than a NumPy array's): reward, mask, terminal.
                ts = (torch.empty(B, dtype=torch.float32), torch.empty(B, dtype=torch.bool),
                      torch.empty(B, dtype=torch.bool))
                stage = (B, [t.numpy() for t in ts], [t.data_ptr() for t in ts], ts)
                self.__dict__["_stage"] = stage
            _, arrs, ptrs, _ = stage
            _stage_in(arrs[0], r, "reward")
            mp = tp = 0                                   # NULL: no mask / no terminal
            if mask is not None:
                _stage_in(arrs[1], mask, "mask")
                mp = ptrs[1]
            if terminal is not None:
                _stage_in(arrs[2], terminal, "terminal")
                tp = ptrs[2]
            bad = lib.rule_reward_td(self._rule_spec(), 0, B, ptrs[0], mp, tp)
            _check_last_state(bad, self)
            return
        r = _flat_array(r, np.float32, B, "reward")
        m = None if mask is None else _flat_array(mask, np.bool_, B, "mask")
        term = None if terminal is None else _flat_array(terminal, np.bool_, B, "terminal")
        act = self.has_decision.numpy() if m is None else self.has_decision.numpy() & m
        pend, hp = self.pending_reward.numpy(), self.has_pending.numpy()
        np.copyto(pend, r, where=act)
        hp |= act
        if term is not None:
            term = term & hp
            if term.any():
                self._settle_np(term, None)

    def _settle_np(self, rows: np.ndarray, next_state: Optional[np.ndarray]) -> None:
        # The same TD error and critic update as _settle, in float32 NumPy operations
        # (each rounded once, in this order: the compiled kernel's settle_row).
        c = self.config
        g = np.float32(c.td_discount)
        one_minus_g = np.float32(1.0 - c.td_discount)
        rate = np.float32(c.baseline_rate)
        V, pend = self.baseline.numpy(), self.pending_reward.numpy()
        hp, ls = self.has_pending.numpy(), self.last_state.numpy()
        ns = V.shape[1]
        td = np.zeros(rows.shape[0], dtype=np.float32)
        idx = np.flatnonzero(rows)
        last = ls[idx]
        vs = V[idx, last]
        t = pend[idx] * one_minus_g
        if next_state is not None:
            nxt = np.clip(next_state[idx], 0, ns - 1)
            t = t + V[idx, nxt] * g
        t = t - vs
        V[idx, last] = vs + t * rate
        hp[idx] = False
        td[idx] = t
        self._release_np(td, rows)

    def _release_np(self, release: np.ndarray, rows: np.ndarray) -> None:
        """:meth:`_release` on NumPy arrays (float32 operations in the order of the
        compiled kernel's ``release_row``)."""
        c = self.config
        net = self.network
        g_d = np.float32(_dopamine_decay(c))
        lr = np.float32(c.learning_rate)
        d, e = self.dopamine.numpy(), self.elig.numpy()
        idx = np.flatnonzero(rows)
        dd = d[idx] * g_d + release[idx]
        d[idx] = dd
        scale = dd * lr
        for n in self.names:
            p = net.plastic[n]
            w = p.weight.numpy()
            o = self._offsets[n]
            sc = scale * np.float32(net.dopamine_sign[n])
            x = w[idx] + sc[:, None] * e[idx, o:o + p.n_synapses]
            w[idx] = np.minimum(np.maximum(x, np.float32(p.w_min)), np.float32(p.w_max))

    @no_grad
    def _release(self, release: torch.Tensor, active: torch.Tensor) -> None:
        """Dopamine d <- d*exp(-1/tau_d) + release on ``active`` rows; dw = eta*sign*d*c."""
        if self._fast():
            B = self._buffers["dopamine"].shape[0]
            rel = _flat_array(release, np.float32, B, "release")
            act = _flat_array(active, np.bool_, B, "the rows that learn (reward mask)")
            lib = self._lib()
            if lib is not None:
                lib.rule_release(self._rule_spec(), 0, act.shape[0], ckernel.ptr(act),
                                 ckernel.ptr(rel))
            else:
                self._release_np(rel, act)
            return
        c = self.config
        net = self.network
        g_d = _dopamine_decay(c)
        d = self.dopamine
        d.copy_(torch.where(active, d * g_d + release, d))
        scale = (d * active.to(d.dtype)).mul_(c.learning_rate)[:, None]
        for n in self.names:
            proj = net.plastic[n]
            proj.weight.addcmul_(scale, self.eligibility(n), value=float(net.dopamine_sign[n]))
            proj.clamp_()


class BraincogRSTDP(RSTDPRule):
    """The reference (BrainCog) rule with its NaN faults fixed; traces reset every decision."""

    @no_grad
    def _accumulate(self, pre, post, steps, syn=None) -> None:
        c = self.config
        T = pre.shape[0]
        x = (self._kernel(T, c.braincog_trace_decay, True) @ pre.reshape(T, -1)).view_as(pre)
        w = self._decision_weights(c.braincog_elig_decay, steps, T)
        delta = torch.einsum("tb,tbs->bs", w, x * post)
        if syn is None:
            self.elig.copy_(delta)
        else:
            self.elig.zero_().scatter_(1, syn, delta)

    def _shared_G(self, pre, steps):
        c = self.config
        T = pre.shape[0]
        x = self._kernel(T, c.braincog_trace_decay, True) @ pre                   # (T,)
        return self._decision_weights(c.braincog_elig_decay, steps, T) * x[:, None]

    @no_grad
    def _accumulate_shared(self, pre, post, steps, syn) -> None:
        delta = self._shared_delta(pre, post, steps)
        if self.elig.device.type == "cpu":
            e = self.elig.numpy()
            e[...] = 0
            e[np.arange(e.shape[0])[:, None], syn.numpy()] = delta.numpy()
        else:
            self.elig.zero_().scatter_(1, syn, delta)

    @no_grad
    def reward(self, r: torch.Tensor, mask: Optional[torch.Tensor] = None,
               terminal: Optional[torch.Tensor] = None) -> None:
        c = self.config
        net = self.network
        r, active = self._reward_rows(r, mask)
        self.dopamine.copy_(torch.where(active, r, self.dopamine))
        for n in self.names:
            proj = net.plastic[n]
            sign = float(net.dopamine_sign[n])
            row = proj.pre_idx[None, :] == self.last_state[:, None]            # (B, S)
            chosen = row & (proj.post_action[None, :] == self.last_action[:, None])
            R = torch.where(chosen, r[:, None], torch.ones_like(proj.weight))
            dW = sign * R * self.eligibility(n)
            rowf = row.to(dW.dtype)
            cnt = rowf.sum(1, keepdim=True)
            mean = (dW * rowf).sum(1, keepdim=True) / cnt
            var = (((dW - mean) * rowf) ** 2).sum(1, keepdim=True) / (cnt - 1).clamp_min(1)
            std = var.sqrt()
            ok = (std > c.braincog_std_eps) & active[:, None]
            z = torch.where(ok & row, (dW - mean) / std.clamp_min(c.braincog_std_eps),
                            torch.zeros_like(dW))
            w = proj.weight / c.w_max + z          # the reference's [0, 1] scale
            wmax = torch.where(row, w, torch.full_like(w, -math.inf)).amax(1, keepdim=True)
            scaled = torch.where(row & ok & (wmax > 0), w / wmax.clamp_min(1e-12), w)
            new = (scaled.clamp_min(0) * c.w_max).clamp(proj.w_min, proj.w_max)
            proj.weight.copy_(torch.where(row & ok, new, proj.weight))


RULE_CLASSES = {"snnctl": SnnctlRSTDP, "braincog": BraincogRSTDP}


def make_rule(network: BDMSNN, config: Optional[BDMSNNConfig] = None) -> RSTDPRule:
    """The rule named by ``config.rule`` attached to ``network``."""
    cfg = config or network.config
    if cfg.rule not in RULE_CLASSES:
        raise ValueError(f"rule={cfg.rule!r} is unknown; allowed: {sorted(RULE_CLASSES)}")
    return RULE_CLASSES[cfg.rule](network, cfg)
