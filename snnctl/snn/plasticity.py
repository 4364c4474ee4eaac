"""The maths of R-STDP as pure functions (traces, STDP, eligibility, TD error, dopamine, weights).

Each function is one arithmetic expression over its arguments, written with operators only,
so that the same function runs on torch tensors (the ``reference`` backend, batched), NumPy
arrays, and, compiled by numba (:func:`snnctl.common.jit.inline`), on scalars inside the ``numba``
backend's kernels. Every backend therefore performs the same floating-point operations in the
same order: their numbers agree bit for bit when the operands have the same precision. The
constants (decays, amplitudes, rates) are passed in the network's dtype.

Time: network steps within a decision (``dt_steps`` each), decisions across them. The
network's one-step synaptic delay makes a pre-synaptic spike of step t - 1 *arrive* at its
synapses on step t; STDP pairs arrivals with post-synaptic spikes, a pairing on the same step
counting as pre before post (the arrival caused the spike).

Per decision (the backends run it for the steps each network ran, from zero traces)::

    x_pre   <- trace_step(x_pre, arrival, pre_decay)                (arrivals include step t)
    stdp     = stdp_term(x_pre, post, arrival, x_post, a_plus, a_minus)  (x_post of step t-1)
    d       <- trace_step(d, stdp, elig_decay)                      (this decision's part)
    x_post  <- trace_step(x_post, post, post_decay)

and at the end ``c <- eligibility_carry(c, carry_factor, d)`` with ``carry_factor`` =
``elig_decay ** steps`` (:func:`decay_powers`): the eligibility c decays through the decision
and gains its STDP, c_end = c * g^steps + sum_t g^(steps-1-t) * stdp[t]. A rule that resets
its eligibility every decision (``braincog``) takes c_end = d.

After the environment's answer (the ``snnctl`` rule, ``baseline="td"``)::

    td  = td_error(r, V(s), V(s'), 1 - gamma, gamma)     (V(s') = 0 when the episode ended)
    V(s) <- critic_step(V(s), td, rate)
    d   <- dopamine_step(d, td, dopamine_decay)
    w   <- clamp(weight_step(w, c, d, learning_rate, sign), w_min, w_max)   (sign: +1 D1, -1 D2)
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch

from snnctl.snn.lif import scalars

Array = Any
"""A torch tensor, a NumPy array or a scalar: the functions below accept any of them."""


def trace_step(x: Array, spikes: Array, decay: Array) -> Array:
    """A trace one step later: ``x * decay + spikes``."""
    return x * decay + spikes


def stdp_term(x_pre: Array, post: Array, arrival: Array, x_post_prev: Array, a_plus: Array,
              a_minus: Array) -> Array:
    """STDP of one step: potentiation ``a_plus * x_pre * post`` (the pre trace including this
    step's arrival, at a post spike) minus depression ``a_minus * arrival * x_post_prev`` (an
    arrival after post spikes: the post trace of the previous step)."""
    return a_plus * x_pre * post - a_minus * arrival * x_post_prev


def eligibility_carry(c: Array, carry_factor: Array, d: Array) -> Array:
    """The eligibility after a decision: ``c * carry_factor + d`` (carry_factor =
    elig_decay ** steps; d: the decision's own discounted STDP)."""
    return c * carry_factor + d


def td_error(reward: Array, v: Array, v_next: Array, one_minus_gamma: Array,
             gamma: Array) -> Array:
    """Temporal-difference error of a critic in reward units:
    ``(1 - gamma) * reward + gamma * V(s') - V(s)``."""
    return one_minus_gamma * reward + gamma * v_next - v


def critic_step(v: Array, error: Array, rate: Array) -> Array:
    """A running estimate moved toward its target: ``v + rate * error``."""
    return v + rate * error


def dopamine_step(d: Array, release: Array, decay: Array) -> Array:
    """Dopamine after a release: ``d * decay + release``."""
    return d * decay + release


def weight_step(w: Array, c: Array, d: Array, learning_rate: Array, sign: Array) -> Array:
    """Weight before its bounds: ``w + ((d * learning_rate) * sign) * c`` (sign +1 for D1,
    -1 for D2: dopamine potentiates the direct pathway and depresses the indirect one)."""
    return w + ((d * learning_rate) * sign) * c


def decision_stdp(arrival: torch.Tensor, post: torch.Tensor, running: torch.Tensor,
                  params: TraceParams) -> torch.Tensor:
    """The eligibility a decision adds, d, from its spikes (the equations above, step by step).

    Args:
        arrival: (T, B, S) 0/1 pre-synaptic arrivals at each synapse (pre spikes one step late).
        post: (T, B, S) 0/1 post-synaptic spikes of each synapse's target.
        running: (T, B) bool: the network's decision was still running on that step.
        params: the trace constants (in the spikes' dtype).
    Returns:
        (B, S) d: sum over the running steps t of elig_decay^(steps-1-t) * stdp[t].
    """
    k = scalars((params.pre_decay, params.post_decay, params.a_plus, params.a_minus,
                 params.elig_decay), post.dtype, post.device)
    x_pre = torch.zeros_like(post[0])
    x_post = torch.zeros_like(post[0])
    d = torch.zeros_like(post[0])
    for t in range(post.shape[0]):
        x_pre = trace_step(x_pre, arrival[t], k[0])
        stdp = stdp_term(x_pre, post[t], arrival[t], x_post, k[2], k[3])
        d = torch.where(running[t][:, None], trace_step(d, stdp, k[4]), d)
        x_post = trace_step(x_post, post[t], k[1])
    return d


def eligibility_after(c: torch.Tensor, d: torch.Tensor, steps: torch.Tensor,
                      params: TraceParams) -> torch.Tensor:
    """(B, S) the eligibility after a decision of ``steps`` (B,) network steps that added d:
    ``c * elig_decay^steps + d`` (:func:`eligibility_carry`), or d for a rule whose eligibility
    restarts with every decision."""
    if not params.carry:
        return d.clone()
    powers = decay_powers(params.elig_decay, int(steps.max()) + 1, c.dtype).to(c.device)
    return eligibility_carry(c, powers[steps][:, None], d)


def decay_factor(dt_steps: float, tau_steps: float) -> float:
    """exp(-dt / tau): a trace's factor over one step (0 when tau is 0: no memory)."""
    return math.exp(-dt_steps / tau_steps) if tau_steps > 0 else 0.0


def decay_powers(decay: float, n: int, dtype: torch.dtype) -> torch.Tensor:
    """(n,) ``decay ** k`` for k = 0..n-1, computed in float64 and rounded once to
    ``dtype`` (the carry factors of :func:`eligibility_carry`)."""
    k = torch.arange(n, dtype=torch.float64)
    return (torch.as_tensor(decay, dtype=torch.float64) ** k).to(dtype)


class TraceParams(NamedTuple):
    """What a decision integrates into a rule's eligibility (the STDP of its plastic synapses).

    The rule hands these, with its eligibility buffer, to the network's forward
    (:class:`~snnctl.snn.network.Traces`); the backend evaluates the equations of this
    module during the simulation, so no spike raster has to be kept for learning.
    """

    pre_decay: float
    """Factor of the pre-synaptic trace per step."""
    post_decay: float
    """Factor of the post-synaptic trace per step."""
    a_plus: float
    """Potentiation amplitude."""
    a_minus: float
    """Depression amplitude (0: potentiation only)."""
    elig_decay: float
    """Factor of the eligibility per step."""
    carry: bool
    """True: the eligibility carries across decisions (c_end = c * g^steps + d); False: it
    restarts with every decision (c_end = d)."""
