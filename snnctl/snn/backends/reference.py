"""The ``reference`` backend: the BDM-SNN's definition, step by step, in torch.

Every neuron of every network is simulated on every step until the last network of the batch
has decided (a network's spikes after its own ``steps`` are masked out and it learns nothing
from them), on any device and in any dtype. It is the definition the other backends are
tested against, written for clarity: a decision costs a few torch operations per step.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from snnctl.snn import plasticity as pl
from snnctl.snn.lif import LIFState, lif_step, scalars
from snnctl.snn.noise import NOISE_TABLE_SIZE, noise_table
from snnctl.snn.structure import (
    INPUT_POPULATION,
    NOISE_POPULATION,
    READOUT_POPULATION,
    Decision,
    Traces,
)

if TYPE_CHECKING:
    from snnctl.snn.bdm import BDMSNN
    from snnctl.snn.rstdp import RSTDPRule


def _t(x: Any, dtype: torch.dtype, like: torch.Tensor) -> torch.Tensor:
    """A per-network input (tensor or array) as a tensor of ``dtype`` on ``like``'s device."""
    return torch.as_tensor(x, dtype=dtype, device=like.device)


def _const(x: float, like: torch.Tensor) -> torch.Tensor:
    """``x`` as a 0-d tensor of ``like``'s dtype and device (rounded once to that dtype)."""
    return scalars((x,), like.dtype, like.device)[0]


class ReferenceBackend:
    """Torch, any device and dtype (see the module docstring)."""

    name = "reference"

    def __init__(self, net: BDMSNN):
        del net  # nothing to cache: the definition recomputes everything it needs

    # --- decisions ---------------------------------------------------------------------------
    def prepare(self, net: BDMSNN) -> None:
        """Nothing: the reference caches nothing between decisions."""

    def decide(self, net: BDMSNN, state: torch.Tensor, explore: bool,
               traces: Traces | None, record: bool) -> Decision:
        if traces is not None and traces.settle is not None:
            self.settle(traces.settle, traces.settle.has_pending, state)
        c = net.config
        B, N, na, T = net.batch, net.n_neurons, net.na, net.horizon
        dev, dt = net.bias.device, net.dtype
        rows = torch.arange(B, device=dev)
        acts = torch.arange(na, device=dev)
        f64 = torch.float64
        # The decision's window of the noise table: T*na exploration values, na tie-breaks.
        table = noise_table(dt, dev)
        vals = table[(net.noise_pos[:, None] + torch.arange(net.noise_window, device=dev))
                     % NOISE_TABLE_SIZE]                                         # (B, W)
        const = net.bias.to(f64).expand(B, N).clone()
        const[rows, net.slices[INPUT_POPULATION].start + state] += c.input_current
        noise: torch.Tensor | None = None
        if explore and c.explore_std > 0:
            vis = net.visits[rows, state].to(f64)
            sigma = (c.explore_std / torch.sqrt(1.0 + vis / c.explore_half_visits)).to(dt)
            noise = (vals[:, :T * na].reshape(B, T, na).to(f64)
                     * sigma.to(f64)[:, None, None])                             # (B, T, na)
            noise_cols = net.slices[NOISE_POPULATION].start + state[:, None] * na + acts
        net.visits[rows, state] += 1
        W = net.fixed_weights().to(f64)
        plastic: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        for name, proj in net.plastic.items():
            pre, post = net.synapses(name)
            plastic.append((pre, post, (proj.sign * proj.weight).to(f64)))
        learn = _TraceRun(net, traces, B) if traces is not None else None
        lif = net.lif_params
        pm = net.slices[READOUT_POPULATION]
        v = LIFState(torch.full((B, N), lif.v_rest, dtype=dt, device=dev))   # from rest
        spikes = torch.zeros(B, N, dtype=torch.bool, device=dev)
        running = torch.ones(B, dtype=torch.bool, device=dev)
        first = torch.full((B,), -1, dtype=torch.int64, device=dev)
        steps = torch.full((B,), T, dtype=torch.int64, device=dev)
        cand = torch.zeros(B, na, dtype=torch.bool, device=dev)
        pm_spikes = torch.zeros(B, na, dtype=torch.int64, device=dev)
        raster: list[torch.Tensor] = []
        for t in range(T):
            prev = spikes.to(f64)
            syn = prev @ W
            for pre, post, w in plastic:
                syn.index_add_(1, post, prev[:, pre] * w)
            cn = const
            if noise is not None:
                cn = const.scatter_add(1, noise_cols, noise[:, t])
            v, spk = lif_step(v, (cn + syn).to(dt), lif)
            spikes = spk & running[:, None]
            if learn is not None:
                learn.step(prev.to(dt), spikes.to(dt), running)
            if record:
                raster.append(spikes)
            pm_now = spikes[:, pm]
            pm_spikes += pm_now
            if c.readout == "first_spike":
                new = pm_now.any(1) & (first < 0)
                first = torch.where(new, t, first)
                cand = torch.where(new[:, None], pm_now, cand)
                steps = torch.where(new, torch.clamp(first + 1 + c.feedback_steps, max=T),
                                    steps)
            running = running & (steps > t + 1)
            if not bool(running.any()):
                break
        if c.readout == "first_spike":
            silent = first < 0
            cand = torch.where(silent[:, None], torch.ones_like(cand), cand)
        else:
            silent = pm_spikes.sum(1) == 0
            cand = pm_spikes == pm_spikes.max(1, keepdim=True).values
        # Ties go to the candidate with the largest tie-break value (the first if equal).
        ties = vals[:, T * na:]
        action = torch.argmax(torch.where(cand, ties, torch.full_like(ties, -torch.inf)), 1)
        if learn is not None:
            learn.finish(steps)
        net.noise_pos = (net.noise_pos + net.noise_window) % NOISE_TABLE_SIZE
        return Decision(action=action, steps=steps, silent=silent, state=state,
                        pm_spikes=pm_spikes,
                        raster=torch.stack(raster) if record else None)

    # --- the rule's reward bookkeeping -------------------------------------------------------
    def settle(self, rule: RSTDPRule, rows: Any, next_state: torch.Tensor | None) -> None:
        rows = _t(rows, torch.bool, rule.dopamine).clone()
        if not bool(rows.any()):
            return
        k = rule.constants()
        V = rule.baseline
        idx = torch.arange(V.shape[0], device=V.device)
        ls = rule.last_state
        if bool(((ls < 0) | (ls >= V.shape[1]))[rows].any()):
            raise ValueError(f"last_state holds values outside [0, {V.shape[1]}): "
                             f"{ls.tolist()}")
        v = V[idx, ls]
        v_next = (torch.zeros_like(v) if next_state is None
                  else V[idx, next_state.clamp(0, V.shape[1] - 1)])
        td = pl.td_error(rule.pending_reward, v, v_next, _const(k.one_minus_gamma, v),
                         rule.pending_discount)
        V[idx, ls] = torch.where(rows, pl.critic_step(v, td, _const(k.critic_rate, v)), v)
        rule.has_pending &= ~rows
        self.release(rule, torch.where(rows, td, torch.zeros_like(td)), rows)

    def stage_reward(self, rule: RSTDPRule, reward: Any, active: Any,
                     terminal: Any | None, discount: Any) -> None:
        """Hold ``reward`` (B,) of the ``active`` rows until the next state is known; settle
        at once the rows whose episode ended (``terminal``)."""
        d = rule.dopamine
        reward, active = _t(reward, d.dtype, d), _t(active, torch.bool, d)
        terminal = None if terminal is None else _t(terminal, torch.bool, d)
        rule.pending_reward.copy_(torch.where(active, reward, rule.pending_reward))
        rule.pending_discount.copy_(torch.where(active, _t(discount, d.dtype, d),
                                                rule.pending_discount))
        rule.has_pending |= active
        if terminal is not None:
            ended = terminal & rule.has_pending
            if bool(ended.any()):
                self.settle(rule, ended, None)

    def release(self, rule: RSTDPRule, release: Any, rows: Any) -> None:
        release = _t(release, rule.dopamine.dtype, rule.dopamine)
        rows = _t(rows, torch.bool, rule.dopamine)
        k = rule.constants()
        net = rule.network
        d = rule.dopamine
        d.copy_(torch.where(rows, pl.dopamine_step(d, release, _const(k.dopamine_decay, d)), d))
        lr = _const(k.learning_rate, d)
        for name, proj in net.plastic.items():
            w = proj.weight
            new = pl.weight_step(w, rule.eligibility(name), d[:, None], lr,
                                 _const(float(net.dopamine_sign[name]), d))
            new = new.clamp(proj.w_min, proj.w_max)
            w.copy_(torch.where(rows[:, None], new, w))


class _TraceRun:
    """The spikes one decision's eligibility integration reads, kept step by step; at the
    end :func:`..plasticity.decision_stdp` and :func:`..plasticity.eligibility_after`."""

    def __init__(self, net: BDMSNN, traces: Traces, B: int):
        pres, posts = zip(*(net.synapses(name) for name in net.plastic))
        self.pre, self.post = torch.cat(pres), torch.cat(posts)
        self.traces = traces
        self.arrivals: list[torch.Tensor] = []
        self.posts: list[torch.Tensor] = []
        self.running: list[torch.Tensor] = []

    def step(self, prev: torch.Tensor, spikes: torch.Tensor, running: torch.Tensor) -> None:
        """One step: ``prev`` / ``spikes`` (B, N) 0/1 spikes of the previous / this step."""
        self.arrivals.append(prev[:, self.pre])
        self.posts.append(spikes[:, self.post])
        self.running.append(running)

    def finish(self, steps: torch.Tensor) -> None:
        """Fold the decision into the eligibility (``steps`` (B,): each network's steps)."""
        e, p = self.traces.eligibility, self.traces.params
        d = pl.decision_stdp(torch.stack(self.arrivals), torch.stack(self.posts),
                             torch.stack(self.running), p)
        e.copy_(pl.eligibility_after(e, d, steps, p))
