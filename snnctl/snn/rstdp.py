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

Rules:

* ``snnctl`` (:class:`SnnctlRSTDP`, the paper's description):
  x_pre <- x_pre*exp(-dt/tau+) + pre, x_post <- x_post*exp(-dt/tau-) + post,
  stdp = A+ * x_pre (*) post - A- * pre (*) x_post(previous step);
  the STDP traces start from zero with every decision (the neurons do too);
  eligibility c <- c*exp(-dt/tau_c) + stdp, every step, carried across decisions;
  at a reward r: dopamine d <- d*exp(-1/tau_d) + (r - baseline), with the baseline a running
  reward average per network and state (a reward-prediction error; ``baseline="none"``:
  release = r); dw = eta * sign * d * c, bounded to [w_min, w_max].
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

import math
from typing import Dict, List, Optional, Tuple

import torch
from torch import nn

from .bdm import BDMSNN, Decision
from .config import BDMSNNConfig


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


class RSTDPRule(nn.Module):
    """Common machinery: hooks, per-projection eligibility buffers, the last decision."""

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

    def _on_decision_start(self, module, inputs) -> None:
        for lst in self._pre.values():
            lst.clear()

    def _active_synapses(self) -> Optional[torch.Tensor]:
        """(ns, k) indices into ``elig`` of the synapses whose pre-synaptic neuron is the
        DLPFC neuron of each state, or None when the decision's STDP must be computed on
        every synapse.

        When the network's DLPFC train is known (:meth:`BDMSNN._dlpfc_trains`: only the
        current state's DLPFC neuron ever fires) every other synapse has no arrival and so
        no STDP (0 * trace = 0 exactly): the decision then only adds to these k synapses and
        only decays the others, with the same result."""
        net = self.network
        key = (net.config.fast_path, net.ns, str(self.pre_cols.device))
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

    @torch.no_grad()
    def _on_decision_end(self, module, inputs, out: Decision) -> None:
        raster = out.raster
        T, B = raster.shape[0], raster.shape[1]
        valid = (self._arange(T)[:, None] < out.steps[None, :]).to(raster.dtype)[..., None]
        active = self._active_synapses()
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
        active = self.has_decision if mask is None else (self.has_decision & mask)
        return r, active

    def reward(self, r: torch.Tensor, mask: Optional[torch.Tensor] = None) -> None:
        """Deliver reward ``r`` (B,) for the last decision; rows where ``mask`` is False skip."""
        raise NotImplementedError


class SnnctlRSTDP(RSTDPRule):
    """snnctl's R-STDP: STDP +/-, eligibility across decisions, dopamine with decay."""

    @torch.no_grad()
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

    @torch.no_grad()
    def _accumulate_shared(self, pre, post, steps, syn) -> None:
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
        G.sub_(self._kernel(T, g_minus, False).T @ (w * (c.a_minus * pre)[:, None]))
        delta = torch.einsum("tb,tbj->bj", G, post)
        carry = self._powers(g_c, T + 2)[steps.clamp_max(T + 1)]
        self.elig.mul_(carry[:, None]).scatter_add_(1, syn, delta)

    @torch.no_grad()
    def reward(self, r: torch.Tensor, mask: Optional[torch.Tensor] = None) -> None:
        c = self.config
        net = self.network
        r, active = self._reward_rows(r, mask)
        act = active.to(r.dtype)
        rows = torch.arange(r.shape[0], device=r.device)
        if c.baseline == "state":
            b = self.baseline[rows, self.last_state]
            release = r - b
            self.baseline[rows, self.last_state] = b + c.baseline_rate * (r - b) * act
        else:
            release = r
        g_d = math.exp(-1.0 / c.tau_dopamine_decisions) if c.tau_dopamine_decisions > 0 else 0.0
        self.dopamine.copy_(torch.where(active, self.dopamine * g_d + release, self.dopamine))
        for n in self.names:
            proj = net.plastic[n]
            sign = net.dopamine_sign[n]
            dw = (c.learning_rate * sign) * (self.dopamine * act)[:, None] * self.eligibility(n)
            proj.weight.add_(dw)
            proj.clamp_()


class BraincogRSTDP(RSTDPRule):
    """The reference (BrainCog) rule with its NaN faults fixed; traces reset every decision."""

    @torch.no_grad()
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

    @torch.no_grad()
    def _accumulate_shared(self, pre, post, steps, syn) -> None:
        c = self.config
        T = pre.shape[0]
        x = self._kernel(T, c.braincog_trace_decay, True) @ pre                   # (T,)
        G = self._decision_weights(c.braincog_elig_decay, steps, T) * x[:, None]
        self.elig.zero_().scatter_(1, syn, torch.einsum("tb,tbj->bj", G, post))

    @torch.no_grad()
    def reward(self, r: torch.Tensor, mask: Optional[torch.Tensor] = None) -> None:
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
