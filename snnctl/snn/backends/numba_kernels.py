"""The numba backend's kernels: the network's structure and reach, the rule's bookkeeping, and
the scalar helpers the decision kernel (:mod:`.numba_lanes`) is built from.

Plain functions over NumPy arrays (see :mod:`.numba` for what they compute and why they are
fast), grouped in named tuples: the network's constant structure (:class:`Graph`, its scalars
named by the ``I_*`` indices and its LIF constants by ``LIF_*``) and the rule's buffers and
constants (:class:`Rule`). :mod:`snnctl.snn.plasticity` and
:func:`snnctl.snn.lif.membrane_step` are compiled into them from the same Python source the
reference backend runs.

The kernels called from Python take each named tuple as the plain tuple of its fields
(``tuple(graph)``; the named tuple itself works too) and name it first thing (``Graph(*g)``):
numba's dispatcher types a plain tuple of arrays in C, a named tuple at about a microsecond
more per call (its class and field names go into the type's fingerprint).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from snnctl.common import jit
from snnctl.snn import plasticity as pl
from snnctl.snn.lif import membrane_step

_membrane_step = jit.inline(membrane_step)
_trace_step = jit.inline(pl.trace_step)
_stdp_term = jit.inline(pl.stdp_term)
_eligibility_carry = jit.inline(pl.eligibility_carry)
_td_error = jit.inline(pl.td_error)
_critic_step = jit.inline(pl.critic_step)
_dopamine_step = jit.inline(pl.dopamine_step)
_weight_step = jit.inline(pl.weight_step)



# Indices into Graph.ints (the network's scalars)
I_NS = 0
"""Input states."""
I_NA = 1
"""Actions (PM neurons, noise neurons per state)."""
I_T = 2
"""Decision horizon (steps)."""
I_FB = 3
"""Feedback steps after the first PM spike (``first`` readout)."""
I_COUNT = 4
"""1: the readout counts PM spikes over the horizon; 0: the first PM spike decides."""
I_IN0 = 5
"""First input neuron (state s drives neuron I_IN0 + s)."""
I_NOISE0 = 6
"""First noise neuron (state s, action a: I_NOISE0 + s * na + a)."""
I_PM0 = 7
"""First PM (readout) neuron."""
I_HAS_FLOOR = 8
"""1: the membrane has a floor (LIF_FLOOR)."""
I_SKIP = 9
"""1: a neuron at rest without input stays at rest (neurons may be skipped)."""
I_NPOST = 10
"""Neurons that are post-synaptic to a plastic synapse."""
I_WINDOW = 11
"""Noise table entries a decision consumes (the noise position advances by it)."""
I_SIZE = 12
"""Length of Graph.ints."""

# Indices into Graph.lif (float32)
LIF_DECAY = 0
"""Membrane decay per step."""
LIF_GAIN = 1
"""Input gain."""
LIF_REST = 2
"""Resting potential."""
LIF_THRESHOLD = 3
"""Spike threshold."""
LIF_RESET = 4
"""Potential after a spike."""
LIF_FLOOR = 5
"""Lowest potential (when I_HAS_FLOOR)."""

# Indices into Rule.td and Rule.release (float32)
TD_ONE_MINUS_GAMMA = 0
"""1 - gamma."""
TD_GAMMA = 1
"""The discount gamma."""
TD_CRITIC_RATE = 2
"""The critic's learning rate."""
REL_LEARNING_RATE = 0
"""Learning rate of the weight change."""
REL_DOPAMINE_DECAY = 1
"""Dopamine decay per release."""


class Graph(NamedTuple):
    """The network's constant structure as flat arrays (global neuron indices; N neurons, E
    fixed and S plastic synapses, ns states), rebuilt whenever a fixed weight or the bias
    changes."""

    bias: np.ndarray
    """(N,) float64 bias current."""
    f_ptr: np.ndarray
    """(N+1,) int64: the fixed synapses of pre-synaptic neuron i are f_ptr[i]..f_ptr[i+1]."""
    f_post: np.ndarray
    """(E,) int64 post-synaptic neuron."""
    f_w: np.ndarray
    """(E,) float64 signed weight."""
    p_ptr: np.ndarray
    """(N+1,) int64 plastic synapses of pre-synaptic neuron i (all projections)."""
    p_post: np.ndarray
    """(S,) int64 post-synaptic neuron."""
    p_sign: np.ndarray
    """(S,) float64 sign of the synapse's current (+1 excitatory, -1 inhibitory)."""
    p_proj: np.ndarray
    """(S,) int64 which plastic projection."""
    p_k: np.ndarray
    """(S,) int64 synapse index within its projection."""
    p_e: np.ndarray
    """(S,) int64 index into the eligibility (B, S)."""
    post_slot: np.ndarray
    """(N,) int64 index of each neuron's post-synaptic trace, -1 if it is no plastic target."""
    always: np.ndarray
    """int64 neurons updated on every step whatever their input: those with a bias current
    (every neuron when a neuron at rest without input could still change: v_rest != 0, a
    negative threshold or a positive floor)."""
    can: np.ndarray
    """(ns, N) bool: neuron j can spike in a decision in state s."""
    reach: np.ndarray
    """(ns, N) int64 steps from a spike of each neuron to a spike the decision in each state
    reports (:func:`reach_steps`): a decision leaves out the neurons that can no longer reach
    one before it ends."""
    ints: np.ndarray
    """(I_SIZE,) int64 scalars, named by the ``I_*`` indices."""
    lif: np.ndarray
    """(6,) float32 LIF constants, named by the ``LIF_*`` indices."""


class Rule(NamedTuple):
    """The R-STDP rule's buffers (views of its tensors, B rows; ns states, P plastic
    projections) and constants."""

    baseline: np.ndarray
    """(B, ns) float32 the critic V."""
    pending_reward: np.ndarray
    """(B,) float32 the reward held until the next state is known."""
    pending_discount: np.ndarray
    """(B,) float32 its discount."""
    has_pending: np.ndarray
    """(B,) bool a reward is held."""
    last_state: np.ndarray
    """(B,) int64 the state the held reward was earned in."""
    dopamine: np.ndarray
    """(B,) float32 dopamine level."""
    proj: np.ndarray
    """(P, 2) int64 each plastic projection's offset and size in the eligibility."""
    signs: np.ndarray
    """(P,) float32 each projection's dopamine sign."""
    bounds: np.ndarray
    """(P, 2) float32 each projection's weight bounds (w_min, w_max)."""
    td: np.ndarray
    """(3,) float32 TD constants, named by the ``TD_*`` indices."""
    release: np.ndarray
    """(2,) float32 release constants, named by the ``REL_*`` indices."""


def _touch_py(j: int, tick: int, mark: np.ndarray, dirty: np.ndarray, n_d: int) -> int:
    """Put neuron ``j`` on this step's list of neurons to update (``dirty[:n_d]``), once per
    step (``mark[j] == tick``); returns the list's new length."""
    if mark[j] != tick:
        mark[j] = tick
        dirty[n_d] = j
        return n_d + 1
    return n_d


_touch = jit.inline(_touch_py)


def _no_reach_py(n_neurons: int) -> int:
    """The reach of a neuron whose spikes reach no reported neuron (more than any path)."""
    return n_neurons + 1


_no_reach = jit.inline(_no_reach_py)


@jit.njit
def reach_steps(ints: np.ndarray, ptr: np.ndarray, post: np.ndarray, plastic_ptr: np.ndarray,
                plastic_post: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(reach, can): (ns, N) int64, for a decision in state s, the fewest steps from a spike of
    neuron j to a spike that the decision reports (N + 1: none); (ns, N) bool, neuron j can
    spike in a decision in state s. A decision reports the PM neurons' spikes
    and, through the eligibility, the spikes of the post-synaptic neurons of plastic synapses
    whose pre-synaptic neuron can spike in state s: one reachable from the state's input
    neuron, its noise neurons or an ``active`` neuron (one updated whatever its input).
    ``ints``: the network's scalars (:attr:`Graph.ints`); ``ptr``/``post``: every synapse
    (fixed and plastic) by pre-synaptic neuron; ``plastic_ptr``/``plastic_post``: the plastic
    ones. Unreachable: ``_no_reach(N)``."""
    ns, na, pm0 = ints[I_NS], ints[I_NA], ints[I_PM0]
    N = ptr.shape[0] - 1
    out = np.full((ns, N), _no_reach(N), dtype=np.int64)
    can_all = np.zeros((ns, N), dtype=np.bool_)
    stack = np.empty(N, dtype=np.int64)
    for s in range(ns):
        can = can_all[s]
        _can_spike(s, ints, ptr, post, active, can, stack)
        d = out[s]
        for a in range(na):
            d[pm0 + a] = 0
        for i in range(N):
            if can[i]:
                for e in range(plastic_ptr[i], plastic_ptr[i + 1]):
                    d[plastic_post[e]] = 0
        changed = True
        while changed:                            # d[i] = 1 + min of d over i's targets
            changed = False
            for i in range(N):
                for e in range(ptr[i], ptr[i + 1]):
                    if d[post[e]] + 1 < d[i]:
                        d[i] = d[post[e]] + 1
                        changed = True
    return out, can_all


@jit.njit
def _can_spike(s: int, ints: np.ndarray, ptr: np.ndarray, post: np.ndarray, active: np.ndarray,
               can: np.ndarray, stack: np.ndarray) -> None:
    """``can`` (N,) bool: the neurons that can spike in a decision in state ``s``: its input
    neuron, its noise neurons, the ``active`` ones and everything those can make spike
    (``stack``: (N,) int64 work)."""
    na, in0, noise0 = ints[I_NA], ints[I_IN0], ints[I_NOISE0]
    n = 0
    for j in range(can.shape[0]):
        if active[j] or j == in0 + s or noise0 + s * na <= j < noise0 + (s + 1) * na:
            can[j] = True
            stack[n] = j
            n += 1
    while n > 0:
        n -= 1
        i = stack[n]
        for e in range(ptr[i], ptr[i + 1]):
            if not can[post[e]]:
                can[post[e]] = True
                stack[n] = post[e]
                n += 1


@jit.njit
def _check_rule(n: int, rule: Rule, elig: np.ndarray, ws: tuple[np.ndarray, ...]) -> None:
    """The rule's arrays hold n rows."""
    if rule.baseline.shape[0] != n or rule.pending_reward.shape[0] != n \
            or rule.has_pending.shape[0] != n or rule.last_state.shape[0] != n \
            or rule.dopamine.shape[0] != n or elig.shape[0] != n:
        raise ValueError("a rule buffer does not hold one row per network")
    for w in ws:
        if w.shape[0] != n:
            raise ValueError("a plastic weight does not hold one row per network")


@jit.njit
def _settle_release(rows: np.ndarray, nxt: np.ndarray, has_next: bool, rule: Rule,
                    elig: np.ndarray, ws: tuple[np.ndarray, ...]) -> int:
    """TD settlement of ``rows`` (B,) bool (V(s') of the next states ``nxt`` (B,) int64, or 0
    without ``has_next``), then the release of the TD errors (:func:`_release`). ``rule``: a
    :class:`Rule`; ``elig`` (B, S) float32 the rule's eligibility; ``ws`` the plastic weights
    ((B, n_p) float32 per projection). Returns the number of rows whose ``last_state`` is out
    of range (those are skipped)."""
    r = Rule(*rule)
    n = rows.shape[0]
    _check_rule(n, r, elig, ws)
    if has_next and nxt.shape[0] != n:
        raise ValueError("the next states do not hold one row per network")
    if r.pending_discount.shape[0] != n:
        raise ValueError("pending_discount does not hold one row per network")
    V, last = r.baseline, r.last_state
    ns = V.shape[1]
    one_minus_g, rate = r.td[TD_ONE_MINUS_GAMMA], r.td[TD_CRITIC_RATE]
    td = np.empty(n, dtype=np.float32)
    bad = 0
    for b in range(n):
        td[b] = 0
        if not rows[b]:
            continue
        ls = last[b]
        if ls < 0 or ls >= ns:
            bad += 1
            rows[b] = False
            continue
        v = V[b, ls]
        v_next = np.float32(0.0)
        if has_next:
            v_next = V[b, min(max(nxt[b], 0), ns - 1)]
        err = _td_error(r.pending_reward[b], v, v_next, one_minus_g, r.pending_discount[b])
        V[b, ls] = _critic_step(v, err, rate)
        r.has_pending[b] = False
        td[b] = err
    _release(rows, td, r, elig, ws)
    return bad


@jit.njit
def _release(rows: np.ndarray, rel: np.ndarray, rule: Rule, elig: np.ndarray,
             ws: tuple[np.ndarray, ...]) -> None:
    """Dopamine ``rel`` (B,) float32 into ``rows`` (B,) bool and the bounded weight change of
    every plastic projection (``rule``: a :class:`Rule`, whose ``proj`` gives each
    projection's offset and size in ``elig`` (B, S) float32; ``ws``: the plastic weights)."""
    r = Rule(*rule)
    n = rows.shape[0]
    dop = r.dopamine
    if rel.shape[0] != n or dop.shape[0] != n or elig.shape[0] != n:
        raise ValueError("the release does not hold one row per network")
    for w in ws:
        if w.shape[0] != n:
            raise ValueError("a plastic weight does not hold one row per network")
    lr, decay = r.release[REL_LEARNING_RATE], r.release[REL_DOPAMINE_DECAY]
    for b in range(n):
        if not rows[b]:
            continue
        dd = _dopamine_step(dop[b], rel[b], decay)
        dop[b] = dd
        for p in range(r.proj.shape[0]):
            off, size = r.proj[p, 0], r.proj[p, 1]
            w = ws[p]
            sign, lo, hi = r.signs[p], r.bounds[p, 0], r.bounds[p, 1]
            for q in range(size):
                x = _weight_step(w[b, q], elig[b, off + q], dd, lr, sign)
                w[b, q] = min(max(x, lo), hi)
