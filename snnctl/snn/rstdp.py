"""Reward-modulated STDP as learning-rule objects attached to a BDM-SNN by forward hooks.

A rule owns its state as buffers (``state_dict()`` holds them): the eligibility of every
plastic synapse, the dopamine, the per-state critic or reward average (``baseline``), the
last decision and the reward waiting for the next state. Its maths is in
:mod:`snnctl.snn.plasticity`; the network's backend evaluates it, so a rule is thin:

* the forward **pre-hook** settles a pending TD reward now that the new decision names the
  next state s' (before that decision runs, so the reward meets the eligibility of the
  decision that earned it), and asks the decision to integrate the rule's eligibility traces
  (:class:`~snnctl.snn.bdm.Traces`);
* the forward **hook** records the decision (state, action) for the credit;
* :meth:`RSTDPRule.reward` delivers the environment's answer: dopamine and the bounded
  weight change (no autograd anywhere; nothing requires grad).

Rules:

* ``snnctl`` (:class:`SnnctlRSTDP`, the paper's description): STDP with potentiation and
  depression from pre and post traces (``tau_plus_steps``, ``tau_minus_steps``), eligibility
  carried across decisions (``tau_elig_steps``), dopamine with decay
  (``tau_dopamine_decisions``), dw = eta * sign * d * c bounded to [w_min, w_max]. The
  release is a reward-prediction error: ``baseline="td"`` (default) the TD error of a
  per-network, per-state critic V (the striatum's value, as in actor-critic models of the
  basal ganglia), delivered when s' is known (at the next decision, or at once with
  V(s') = 0 when the episode ended); ``"state"`` the reward minus a running average of the
  state's rewards; ``"none"`` the reward itself.
* ``braincog`` (:class:`BraincogRSTDP`, the reference's rule, fixed): x <- 0.99*x + arrival,
  e <- 0.8*e + x*post (potentiation only), reset every decision; at a reward r: R = 1 except
  R = r on the synapses (s, chosen a); dW = sign * R * e; the row of state s is z-scored, added
  to W, divided by its maximum and clamped >= 0. Fixes: a row with (near) zero std is left
  unchanged (the reference gives NaN), all na entries are normalised (it normalises two), a
  row whose maximum is <= 0 is not divided; the row maximum is scaled to ``w_max`` and the
  result bounded to [w_min, w_max].
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from snnctl.snn.bdm import BDMSNN
from snnctl.snn.config import BDMSNNConfig
from snnctl.snn.nograd import no_grad
from snnctl.snn.plasticity import TraceParams, decay_factor
from snnctl.snn.structure import Decision, Traces
from snnctl.snn.typed import buffers

_NUMPY_DTYPES: dict[torch.dtype, np.dtype] = {torch.float32: np.dtype(np.float32),
                                               torch.float64: np.dtype(np.float64),
                                               torch.bool: np.dtype(np.bool_)}


class RewardConstants(NamedTuple):
    """The constants of the reward bookkeeping (:mod:`snnctl.snn.plasticity`)."""

    learning_rate: float
    dopamine_decay: float
    """Per decision: exp(-1 / tau_dopamine_decisions) (0 when tau is 0)."""
    gamma: float
    """The critic's discount per decision."""
    one_minus_gamma: float
    critic_rate: float


class RSTDPRule(nn.Module):
    """Common machinery: buffers, hooks, reward rows; subclasses give the maths' constants."""

    settles_td = False
    """The rule holds rewards until the next decision names s' (the TD release)."""

    # Buffers (per network; allocated by ``resize``):
    elig: torch.Tensor
    """(B, S) eligibility of every plastic synapse (``BDMSNN.synapse_offsets``)."""
    dopamine: torch.Tensor
    """(B,) dopamine level."""
    baseline: torch.Tensor
    """(B, ns) the critic V (``td``) or the running reward average (``state``) per state."""
    last_state: torch.Tensor
    """(B,) int64 state of the last decision."""
    last_action: torch.Tensor
    """(B,) int64 action of the last decision."""
    has_decision: torch.Tensor
    """(B,) bool: a decision waits for its reward."""
    pending_reward: torch.Tensor
    """(B,) reward held until the next state is known (baseline ``td``)."""
    pending_discount: torch.Tensor
    """(B,) factor of V(s') in the pending reward's TD error."""
    has_pending: torch.Tensor
    """(B,) bool: a reward is pending."""

    def __init__(self, network: BDMSNN, config: BDMSNNConfig | None = None):
        super().__init__()
        self.config = config or network.config
        self.names = list(network.plastic.keys())
        self._network = [network]   # not a submodule: the rule's state_dict holds only its own
        self._handles: list = []
        self._allocate(network.batch)
        self.attach()

    @property
    def network(self) -> BDMSNN:
        return self._network[0]

    def _allocate(self, batch: int) -> None:
        net = self.network
        dev, dt = net.bias.device, net.dtype
        self.register_buffer("elig", torch.zeros(batch, net.n_plastic_synapses, dtype=dt,
                                                 device=dev))
        self.register_buffer("dopamine", torch.zeros(batch, dtype=dt, device=dev))
        self.register_buffer("baseline", torch.zeros(batch, net.ns, dtype=dt, device=dev))
        self.register_buffer("last_state", torch.zeros(batch, dtype=torch.int64, device=dev))
        self.register_buffer("last_action", torch.zeros(batch, dtype=torch.int64, device=dev))
        self.register_buffer("has_decision", torch.zeros(batch, dtype=torch.bool, device=dev))
        # A reward waiting for the next state (baseline "td": the TD error needs V(s')).
        self.register_buffer("pending_reward", torch.zeros(batch, dtype=dt, device=dev))
        # ... and the factor of V(s') in its TD error (gamma; gamma^k after a hold of k steps).
        self.register_buffer("pending_discount", torch.full((batch,), self.config.td_discount,
                                                            dtype=dt, device=dev))
        self.register_buffer("has_pending", torch.zeros(batch, dtype=torch.bool, device=dev))

    def resize(self, batch: int) -> None:
        """Fresh rule state for ``batch`` networks."""
        self._allocate(batch)

    def eligibility(self, name: str) -> torch.Tensor:
        """(B, n_synapses) eligibility of projection ``name`` (a view into ``elig``)."""
        o = self.network.synapse_offsets[name]
        return self.elig[:, o:o + self.network.plastic[name].n_synapses]

    # --- what the backend evaluates ---------------------------------------------------------
    def trace_params(self) -> TraceParams:
        """How a decision integrates this rule's eligibility."""
        raise NotImplementedError

    def constants(self) -> RewardConstants:
        """The reward bookkeeping's constants (cached per config)."""
        cached = self.__dict__.get("_constants")
        if cached is None or cached[0] is not self.config:
            c = self.config
            dec = (math.exp(-1.0 / c.tau_dopamine_decisions) if c.tau_dopamine_decisions > 0
                   else 0.0)
            k = RewardConstants(c.learning_rate, dec, c.td_discount, 1.0 - c.td_discount,
                                c.baseline_rate)
            cached = (self.config, k, Traces(self.trace_params(), self.elig))
            self.__dict__["_constants"] = cached
        return cached[1]

    def _traces(self) -> Traces:
        self.constants()
        cached = self.__dict__["_constants"][2]
        settle = self if self.settles_td else None
        if cached.eligibility is not self.elig or cached.settle is not settle:
            cached = cached._replace(eligibility=self.elig, settle=settle)   # (resized, loaded)
            self.__dict__["_constants"] = self.__dict__["_constants"][:2] + (cached,)
        return cached

    # --- hooks ------------------------------------------------------------------------------
    def attach(self) -> None:
        """Register the forward hooks (idempotent)."""
        if self._handles:
            return
        net = self.network
        self._handles.append(net.register_forward_pre_hook(self._on_decision_start,
                                                           with_kwargs=True))
        self._handles.append(net.register_forward_hook(self._on_decision_end))

    def detach(self) -> None:
        """Remove the hooks; the network then runs without learning bookkeeping."""
        for h in self._handles:
            h.remove()
        self._handles = []

    def _on_decision_start(self, module: BDMSNN, args: tuple, kwargs: dict[str, Any]
                           ) -> tuple[tuple, dict[str, Any]]:
        state = module.check_state(args[0] if args else kwargs.pop("state"))
        bufs = buffers(self)
        if bufs["elig"].shape[0] != state.shape[0]:
            raise ValueError(f"the rule holds {bufs['elig'].shape[0]} networks, the "
                             f"network {state.shape[0]}: call rule.resize({state.shape[0]}) "
                             f"after network.resize")
        # With a TD critic, this decision's state is the s' of the pending rewards' decisions:
        # the backend settles them before it decides (_traces() asks for it).
        kwargs["traces"] = self._traces()
        return (state,), kwargs

    def _on_decision_end(self, module: BDMSNN, args: tuple, out: Decision) -> None:
        bufs = buffers(self)
        bufs["last_state"].copy_(out.state)
        bufs["last_action"].copy_(out.action)
        bufs["has_decision"].fill_(True)

    # --- rule state -------------------------------------------------------------------------
    def reset_state(self, rows: torch.Tensor | None = None) -> None:
        """Clear eligibility, dopamine, the last decision and any pending reward (of ``rows``
        (B,) bool or indices, default all); the critic / reward average is kept."""
        sel = slice(None) if rows is None else rows
        bufs = buffers(self)
        for name in ("elig", "dopamine", "has_decision", "has_pending", "pending_reward"):
            bufs[name][sel] = 0

    def _reward_rows(self, r: Any, mask: Any, terminal: Any) -> tuple[Any, Any, Any]:
        """``r`` as (B,) values of the rule's dtype, the rows that learn from it (a decision to
        credit, and in ``mask``) and ``terminal`` as bool; a wrong shape raises. On the CPU
        these are NumPy arrays (cheaper at small batches), elsewhere tensors."""
        bufs = buffers(self)
        d = bufs["dopamine"]
        B = d.shape[0]
        cpu = d.is_cpu

        def rows(x: Any, dtype: torch.dtype, what: str) -> Any:
            a: np.ndarray | torch.Tensor
            if cpu:
                a = x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
                npd = _NUMPY_DTYPES[dtype]
                a = a if a.dtype == npd else a.astype(npd)
                shape = a.shape
            else:
                a = torch.as_tensor(x, dtype=dtype, device=d.device)
                shape = tuple(a.shape)
            if shape != (B,):
                raise ValueError(f"{what} must have shape ({B},); got {shape}")
            return a

        rt = rows(r, d.dtype, "reward")
        has = bufs["has_decision"]
        active = has.numpy() if cpu else has
        if mask is not None:
            active = active & rows(mask, torch.bool, "mask")
        term = None if terminal is None else rows(terminal, torch.bool, "terminal")
        return rt, active, term

    def _discount(self, discount: Any) -> Any:
        """The (B,) factor of V(s') (a number, None for ``td_discount``, or per row)."""
        d = buffers(self)["dopamine"]
        B = d.shape[0]
        if discount is None:
            discount = self.config.td_discount
        if isinstance(discount, float) or np.ndim(discount) == 0:
            g = float(discount)
            if not 0 <= g <= 1:
                raise ValueError(f"discount={g!r} must be in [0, 1]")
            key = (B, g, d.dtype, "cpu" if d.is_cpu else d.device)
            cached = self.__dict__.get("_disc")
            if cached is None or cached[0] != key:
                arr = (np.full(B, g, dtype=_NUMPY_DTYPES[d.dtype]) if d.device.type == "cpu"
                       else torch.full((B,), g, dtype=d.dtype, device=d.device))
                cached = (key, arr)
                self.__dict__["_disc"] = cached
            return cached[1]
        out = torch.as_tensor(discount, dtype=d.dtype, device=d.device)
        if out.shape != (B,):
            raise ValueError(f"discount must be a number or have shape ({B},); got "
                             f"{tuple(out.shape)}")
        return out.numpy() if d.device.type == "cpu" else out

    def reward(self, r: Any, mask: Any = None, terminal: Any = None,
               discount: Any = None) -> None:
        """Deliver reward ``r`` (B,) for the last decision; rows where ``mask`` is False skip.
        ``terminal`` (B,) bool: the reward ended the row's episode (no next state).
        ``discount`` (B,) or a number: the factor of V(s') in the TD error (default
        ``td_discount``; gamma^k when the decision held its action k steps and ``r`` is the
        hold's rewards summed with gamma^i). Each may be a tensor or an array; a wrong shape
        raises ``ValueError``."""
        raise NotImplementedError

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str,
                              *args: Any, **kwargs: Any) -> None:
        # Checkpoints from before holds have no pending_discount: it was td_discount.
        key = prefix + "pending_discount"
        if key not in state_dict and prefix + "pending_reward" in state_dict:
            state_dict[key] = torch.full_like(state_dict[prefix + "pending_reward"],
                                              self.config.td_discount)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class SnnctlRSTDP(RSTDPRule):
    """snnctl's R-STDP: STDP +/-, eligibility across decisions, dopamine with decay."""

    def __init__(self, network: BDMSNN, config: BDMSNNConfig | None = None):
        super().__init__(network, config)
        self.settles_td = self.config.baseline == "td"

    def trace_params(self) -> TraceParams:
        c = self.config
        return TraceParams(pre_decay=decay_factor(c.dt_steps, c.tau_plus_steps),
                           post_decay=decay_factor(c.dt_steps, c.tau_minus_steps),
                           a_plus=c.a_plus, a_minus=c.a_minus,
                           elig_decay=decay_factor(c.dt_steps, c.tau_elig_steps), carry=True)

    @no_grad
    def reward(self, r: Any, mask: Any = None, terminal: Any = None,
               discount: Any = None) -> None:
        c = self.config
        rt, active, term = self._reward_rows(r, mask, terminal)
        backend = self.network.backend
        if c.baseline == "td":
            backend.stage_reward(self, rt, active, term, self._discount(discount))
            return
        dev = self.dopamine.device
        rt = torch.as_tensor(rt, device=dev)
        active = torch.as_tensor(active, device=dev)
        if c.baseline == "state":
            rows = torch.arange(rt.shape[0], device=dev)
            b = self.baseline[rows, self.last_state]
            release = rt - b
            self.baseline[rows, self.last_state] = torch.where(
                active, b + c.baseline_rate * release, b)
        else:
            release = rt
        backend.release(self, release, active)


class BraincogRSTDP(RSTDPRule):
    """The reference (BrainCog) rule with its NaN faults fixed; traces reset every decision."""

    def trace_params(self) -> TraceParams:
        c = self.config
        return TraceParams(pre_decay=c.braincog_trace_decay, post_decay=0.0, a_plus=1.0,
                           a_minus=0.0, elig_decay=c.braincog_elig_decay, carry=False)

    @no_grad
    def reward(self, r: Any, mask: Any = None, terminal: Any = None,
               discount: Any = None) -> None:
        c = self.config
        net = self.network
        rt, active, _ = self._reward_rows(r, mask, terminal)
        rt = torch.as_tensor(rt, device=self.dopamine.device)
        active = torch.as_tensor(active, device=self.dopamine.device)
        self.dopamine.copy_(torch.where(active, rt, self.dopamine))
        for n in self.names:
            proj = net.plastic[n]
            sign = float(net.dopamine_sign[n])
            row = proj.pre_idx[None, :] == self.last_state[:, None]            # (B, S)
            chosen = row & (proj.post_action[None, :] == self.last_action[:, None])
            R = torch.where(chosen, rt[:, None], torch.ones_like(proj.weight))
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


def make_rule(network: BDMSNN, config: BDMSNNConfig | None = None) -> RSTDPRule:
    """The rule named by ``config.rule`` attached to ``network``."""
    cfg = config or network.config
    if cfg.rule not in RULE_CLASSES:
        raise ValueError(f"rule={cfg.rule!r} is unknown; allowed: {sorted(RULE_CLASSES)}")
    return RULE_CLASSES[cfg.rule](network, cfg)
