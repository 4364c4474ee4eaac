"""The numba backend's kernels: the network's reach, the rule's bookkeeping, and the scalar
helpers the decision kernel (:mod:`.numba_lanes`) is built from.

Plain functions over NumPy arrays (see :mod:`.numba` for what they compute and why they are
fast); :mod:`snnctl.snn.plasticity` and :func:`snnctl.snn.lif.membrane_step` are compiled
into them from the same Python source the reference backend runs.
"""

from __future__ import annotations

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


def _touch_py(j, tick, mark, dirty, n_d):
    """Put neuron ``j`` on this step's list of neurons to update (``dirty[:n_d]``), once per
    step (``mark[j] == tick``); returns the list's new length."""
    if mark[j] != tick:
        mark[j] = tick
        dirty[n_d] = j
        return n_d + 1
    return n_d


_touch = jit.inline(_touch_py)


def _no_reach_py(n_neurons):
    """The reach of a neuron whose spikes reach no reported neuron (more than any path)."""
    return n_neurons + 1


_no_reach = jit.inline(_no_reach_py)


@jit.njit
def reach_steps(ns, na, in0, noise0, pm0, ptr, post, plastic_ptr, plastic_post, active):
    """(reach, can): (ns, N) int64, for a decision in state s, the fewest steps from a spike of
    neuron j to a spike that the decision reports (N + 1: none); (ns, N) bool, neuron j can
    spike in a decision in state s. A decision reports the PM neurons' spikes
    and, through the eligibility, the spikes of the post-synaptic neurons of plastic synapses
    whose pre-synaptic neuron can spike in state s: one reachable from the state's input
    neuron, its noise neurons or an ``active`` neuron (one updated whatever its input).
    ``ptr``/``post``: every synapse (fixed and plastic) by pre-synaptic neuron;
    ``plastic_ptr``/``plastic_post``: the plastic ones. Unreachable: ``_no_reach(N)``."""
    N = ptr.shape[0] - 1
    out = np.full((ns, N), _no_reach(N), dtype=np.int64)
    can_all = np.zeros((ns, N), dtype=np.bool_)
    stack = np.empty(N, dtype=np.int64)
    for s in range(ns):
        can = can_all[s]
        n = 0
        for j in range(N):
            if active[j] or j == in0 + s or noise0 + s * na <= j < noise0 + (s + 1) * na:
                can[j] = True
                stack[n] = j
                n += 1
        while n > 0:                              # everything those can make spike
            n -= 1
            i = stack[n]
            for e in range(ptr[i], ptr[i + 1]):
                if not can[post[e]]:
                    can[post[e]] = True
                    stack[n] = post[e]
                    n += 1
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
def _check_shapes(st, visits, pos_b, ws, learn, elig, record, raster, action, steps, silent,
                  pm_spikes):
    """Every per-network array holds B = len(st) rows (the kernels index them by network)."""
    B = st.shape[0]
    if visits.shape[0] != B or pos_b.shape[0] != B:
        raise ValueError("visits / noise_pos do not hold one row per network")
    for w in ws:
        if w.shape[0] != B:
            raise ValueError("a plastic weight does not hold one row per network")
    if learn and elig.shape[0] != B:
        raise ValueError("the eligibility does not hold one row per network")
    if record and raster.shape[0] != B:
        raise ValueError("the raster does not hold one row per network")
    if action.shape[0] != B or steps.shape[0] != B or silent.shape[0] != B \
            or pm_spikes.shape[0] != B:
        raise ValueError("an output does not hold one row per network")


@jit.njit
def _check_rule(n, V, pend, has_pend, last, dop, elig, ws):
    """The rule's arrays hold n rows."""
    if V.shape[0] != n or pend.shape[0] != n or has_pend.shape[0] != n or last.shape[0] != n \
            or dop.shape[0] != n or elig.shape[0] != n:
        raise ValueError("a rule buffer does not hold one row per network")
    for w in ws:
        if w.shape[0] != n:
            raise ValueError("a plastic weight does not hold one row per network")


@jit.njit
def _settle_release(rows, nxt, has_next, V, pend, pdisc, has_pend, last, td_k, td, dop, elig,
                    ws, rule_ints, signs, bounds, rel_k):
    """TD settlement of ``rows`` (V(s') of ``nxt``, or 0 without ``has_next``), then the
    release of the TD errors. Returns the number of rows whose ``last`` state is out of range
    (those are skipped)."""
    _check_rule(rows.shape[0], V, pend, has_pend, last, dop, elig, ws)
    if has_next and nxt.shape[0] != rows.shape[0]:
        raise ValueError("the next states do not hold one row per network")
    if pdisc.shape[0] != rows.shape[0]:
        raise ValueError("pending_discount does not hold one row per network")
    ns = V.shape[1]
    one_minus_g, rate = td_k[0], td_k[2]
    bad = 0
    for b in range(rows.shape[0]):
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
        err = _td_error(pend[b], v, v_next, one_minus_g, pdisc[b])
        V[b, ls] = _critic_step(v, err, rate)
        has_pend[b] = False
        td[b] = err
    _release(rows, td, dop, elig, ws, rule_ints, signs, bounds, rel_k)
    return bad


@jit.njit
def _release(rows, rel, dop, elig, ws, rule_ints, signs, bounds, rel_k):
    """Dopamine ``rel`` into ``rows`` and the bounded weight change of every plastic
    projection (``rule_ints[p]``: its offset and size in ``elig``)."""
    if rel.shape[0] != rows.shape[0] or dop.shape[0] != rows.shape[0] \
            or elig.shape[0] != rows.shape[0]:
        raise ValueError("the release does not hold one row per network")
    for w in ws:
        if w.shape[0] != rows.shape[0]:
            raise ValueError("a plastic weight does not hold one row per network")
    lr, decay = rel_k[0], rel_k[1]
    for b in range(rows.shape[0]):
        if not rows[b]:
            continue
        dd = _dopamine_step(dop[b], rel[b], decay)
        dop[b] = dd
        for p in range(rule_ints.shape[0]):
            off, n = rule_ints[p, 0], rule_ints[p, 1]
            w = ws[p]
            sign, lo, hi = signs[p], bounds[p, 0], bounds[p, 1]
            for q in range(n):
                x = _weight_step(w[b, q], elig[b, off + q], dd, lr, sign)
                w[b, q] = min(max(x, lo), hi)
