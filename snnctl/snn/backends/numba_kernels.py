"""The numba backend's kernels: a decision of many networks, and the rule's bookkeeping.

Plain functions over NumPy arrays (see :mod:`.numba` for what they compute and why they are
fast); :mod:`snnctl.snn.plasticity` and :func:`snnctl.snn.lif.membrane_step` are compiled
into them from the same Python source the reference backend runs.
"""

from __future__ import annotations

import math

import numpy as np

from ... import jit
from .. import plasticity as pl
from ..lif import membrane_step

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
    """(ns, N) int64: for a decision in state s, the fewest steps from a spike of neuron j to a
    spike that the decision reports (N + 1: none). A decision reports the PM neurons' spikes
    and, through the eligibility, the spikes of the post-synaptic neurons of plastic synapses
    whose pre-synaptic neuron can spike in state s: one reachable from the state's input
    neuron, its noise neurons or an ``active`` neuron (one updated whatever its input).
    ``ptr``/``post``: every synapse (fixed and plastic) by pre-synaptic neuron;
    ``plastic_ptr``/``plastic_post``: the plastic ones. Unreachable: ``_no_reach(N)``."""
    N = ptr.shape[0] - 1
    out = np.full((ns, N), _no_reach(N), dtype=np.int64)
    can = np.zeros(N, dtype=np.bool_)
    stack = np.empty(N, dtype=np.int64)
    for s in range(ns):
        can[:] = False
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
    return out


@jit.njit
def _decide_range(b0, b1, st, visits, pos_b, table, g_bias, f_ptr, f_post, f_w, p_ptr,
                  p_post, p_sign, p_proj, p_k, p_e, post_slot, always, reach, ints, lif, ws,
                  input_cur, explore, std, half, learn, elig, tp, carry, powers, record,
                  raster, action, steps, silent, pm_spikes):
    """Decisions of networks b0..b1-1 (see the module docstring and :mod:`..reference`).

    On each step only the *dirty* neurons are updated: those of ``always``, the input and
    noise neurons, those whose membrane is off rest and those that received a spike; any
    other neuron is at rest with no input and stays so (its update would give 0 exactly).
    Unless the spikes are recorded, a neuron is also left out (and put back to rest) once its
    spikes can no longer reach a reported neuron before the decision ends: ``reach[s, j]``
    steps (a spike reaches its targets one step later) is more than the steps left after this
    one. What a decision reports (its action, steps, PM spikes, eligibility) is unchanged:
    the neurons left out could not have changed it."""
    N = g_bias.shape[0]
    SIZE = table.shape[0]
    na, T, fb, count = ints[1], ints[2], ints[3], ints[4] != 0
    in0, noise0, pm0, has_floor = ints[5], ints[6], ints[7], ints[8] != 0
    n_post, window = ints[10], ints[11]
    decay, gain, v_rest, thr, v_reset, v_floor = lif[0], lif[1], lif[2], lif[3], lif[4], lif[5]
    never = _no_reach(N)                      # >= every reach: nothing is left out
    g_pre, g_post, a_plus, a_minus, g_c = tp[0], tp[1], tp[2], tp[3], tp[4]
    S = elig.shape[1]
    zero32 = np.float32(0.0)
    one32 = np.float32(1.0)
    v = np.full(N, v_rest, dtype=np.float32)   # every decision starts from rest
    syn = np.zeros(N, dtype=np.float64)
    mark = np.full(N, -1, dtype=np.int64)         # the tick on which a neuron was last dirty
    dirty = np.empty(N, dtype=np.int64)
    off_rest = np.empty(N, dtype=np.int64)        # neurons whose membrane is not 0
    n_off = 0
    prev_f = np.zeros(N, dtype=np.bool_)          # spiked on the previous step
    now_f = np.zeros(N, dtype=np.bool_)           # spiked on this step
    now_list = np.empty(N, dtype=np.int64)
    prev_list = np.empty(N, dtype=np.int64)
    pre_live = np.empty(N, dtype=np.int64)
    pre_gen = np.full(N, -1, dtype=np.int64)
    x_pre = np.zeros(N, dtype=np.float32)
    post_live = np.empty(max(n_post, 1), dtype=np.int64)
    post_gen = np.full(max(n_post, 1), -1, dtype=np.int64)
    x_post = np.zeros(max(n_post, 1), dtype=np.float32)
    d = np.zeros(max(S, 1), dtype=np.float32)
    noise = np.zeros(na, dtype=np.float64)
    cand = np.zeros(na, dtype=np.bool_)
    counts = np.zeros(na, dtype=np.int64)
    tick = 0
    for b in range(b0, b1):
        s = st[b]
        pos = pos_b[b]
        sigma = 0.0
        if explore:
            sigma = np.float64(np.float32(std / math.sqrt(1.0 + np.float64(visits[b, s])
                                                          / half)))
        visits[b, s] += 1
        n_prev = 0
        n_pre = 0
        n_live_post = 0
        if learn:
            d[:] = 0
        counts[:] = 0
        first = -1
        end = T
        n_run = T
        in_col = in0 + s
        noise_c0 = noise0 + s * na
        rs = reach[s]
        for t in range(T):
            tick += 1
            left = never if record else end - 1 - t     # steps left after this one
            n_d = 0
            for q in range(always.shape[0]):
                j = always[q]
                if rs[j] <= left:
                    n_d = _touch(j, tick, mark, dirty, n_d)
            for q in range(n_off):
                j = off_rest[q]
                if rs[j] <= left:
                    n_d = _touch(j, tick, mark, dirty, n_d)
                else:
                    v[j] = v_rest                       # left out from now on: at rest
            extra = na if explore else 0
            for q in range(-1, extra):
                j = in_col if q < 0 else noise_c0 + q
                if rs[j] <= left:
                    n_d = _touch(j, tick, mark, dirty, n_d)
            # synaptic input from the spikes of step t - 1 (exact float64 sums)
            for q in range(n_prev):
                i = prev_list[q]
                for e in range(f_ptr[i], f_ptr[i + 1]):
                    j = f_post[e]
                    if rs[j] <= left:
                        syn[j] += f_w[e]
                        n_d = _touch(j, tick, mark, dirty, n_d)
                for e in range(p_ptr[i], p_ptr[i + 1]):
                    j = p_post[e]
                    if rs[j] <= left:
                        syn[j] += p_sign[e] * np.float64(ws[p_proj[e]][b, p_k[e]])
                        n_d = _touch(j, tick, mark, dirty, n_d)
            if explore:
                for a in range(na):
                    noise[a] = np.float64(table[(pos + t * na + a) % SIZE]) * sigma
            n_now = 0
            n_off = 0
            for q in range(n_d):
                j = dirty[q]
                c0 = g_bias[j]
                if j == in_col:
                    c0 = c0 + input_cur
                if explore and noise_c0 <= j < noise_c0 + na:
                    c0 = c0 + noise[j - noise_c0]
                cur = np.float32(c0 + syn[j])
                syn[j] = 0.0
                vn = _membrane_step(v[j], cur, decay, gain, v_rest)
                fired = vn > thr
                if fired:
                    vn = v_reset
                if has_floor and vn < v_floor:
                    vn = v_floor
                v[j] = vn
                if vn != 0:
                    off_rest[n_off] = j
                    n_off += 1
                if fired:
                    now_f[j] = True
                    now_list[n_now] = j
                    n_now += 1
                    if record:
                        raster[b, t, j] = True
            # readout
            any_pm = False
            for a in range(na):
                if now_f[pm0 + a]:
                    counts[a] += 1
                    any_pm = True
            if not count and first < 0 and any_pm:
                first = t
                for a in range(na):
                    cand[a] = now_f[pm0 + a]
                end = min(t + 1 + fb, T)
            # STDP of the plastic synapses of pre-synaptic neurons that have spiked
            if learn:
                for q in range(n_prev):
                    i = prev_list[q]
                    if p_ptr[i + 1] > p_ptr[i] and pre_gen[i] != b:
                        pre_gen[i] = b
                        x_pre[i] = zero32
                        pre_live[n_pre] = i
                        n_pre += 1
                for q in range(n_pre):
                    i = pre_live[q]
                    arr = one32 if prev_f[i] else zero32
                    xp = _trace_step(x_pre[i], arr, g_pre)
                    x_pre[i] = xp
                    for e in range(p_ptr[i], p_ptr[i + 1]):
                        j = p_post[e]
                        slot = post_slot[j]
                        xq = x_post[slot] if post_gen[slot] == b else zero32
                        post = one32 if now_f[j] else zero32
                        stdp = _stdp_term(xp, post, arr, xq, a_plus, a_minus)
                        d[p_e[e]] = _trace_step(d[p_e[e]], stdp, g_c)
                for q in range(n_now):
                    j = now_list[q]
                    slot = post_slot[j]
                    if slot >= 0 and post_gen[slot] != b:
                        post_gen[slot] = b
                        x_post[slot] = zero32
                        post_live[n_live_post] = j
                        n_live_post += 1
                for q in range(n_live_post):
                    j = post_live[q]
                    slot = post_slot[j]
                    x_post[slot] = _trace_step(x_post[slot], one32 if now_f[j] else zero32,
                                               g_post)
            # this step's spikes become the next step's arrivals
            for q in range(n_prev):
                prev_f[prev_list[q]] = False
            for q in range(n_now):
                j = now_list[q]
                now_f[j] = False
                prev_f[j] = True
                prev_list[q] = j
            n_prev = n_now
            if t + 1 >= end:
                n_run = t + 1
                break
        # back to rest for the next network
        for q in range(n_prev):
            prev_f[prev_list[q]] = False
        if v_rest == 0:                   # (then only neurons off rest were ever touched)
            for q in range(n_off):
                v[off_rest[q]] = 0
        else:
            v[:] = v_rest
        n_off = 0
        # readout and ties: the candidate with the largest tie-break value (the first if equal)
        if count:
            top = 0
            for a in range(na):
                top = max(top, counts[a])
            for a in range(na):
                cand[a] = counts[a] == top
            silent[b] = top == 0
        elif first < 0:
            cand[:] = True
            silent[b] = True
        else:
            silent[b] = False
        best = -1
        tie0 = pos + T * na
        for a in range(na):
            if cand[a] and (best < 0 or table[(tie0 + a) % SIZE] > table[(tie0 + best) % SIZE]):
                best = a
        action[b] = best
        steps[b] = n_run
        for a in range(na):
            pm_spikes[b, a] = counts[a]
        if learn:
            if carry:
                f = powers[n_run]
                for e in range(S):
                    elig[b, e] = _eligibility_carry(elig[b, e], f, d[e])
            else:
                for e in range(S):
                    elig[b, e] = d[e]
        pos_b[b] = (pos + window) % SIZE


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
def _decide(st, visits, pos_b, table, g_bias, f_ptr, f_post, f_w, p_ptr, p_post, p_sign,
            p_proj, p_k, p_e, post_slot, always, reach, ints, lif, ws, input_cur, explore, std,
            half, learn, elig, tp, carry, powers, record, raster, action, steps, silent,
            pm_spikes):
    """All networks, on this thread."""
    _check_shapes(st, visits, pos_b, ws, learn, elig, record, raster, action, steps, silent,
                  pm_spikes)
    _decide_range(0, st.shape[0], st, visits, pos_b, table, g_bias, f_ptr, f_post, f_w,
                  p_ptr, p_post, p_sign, p_proj, p_k, p_e, post_slot, always, reach, ints, lif,
                  ws, input_cur, explore, std, half, learn, elig, tp, carry, powers, record,
                  raster, action, steps, silent, pm_spikes)


@jit.njit(parallel=True)
def _decide_parallel(n_chunks, st, visits, pos_b, table, g_bias, f_ptr, f_post, f_w, p_ptr,
                     p_post, p_sign, p_proj, p_k, p_e, post_slot, always, reach, ints, lif, ws,
                     input_cur, explore, std, half, learn, elig, tp, carry, powers, record, raster,
                     action, steps, silent, pm_spikes):
    """All networks as ``n_chunks`` work items over numba's threads."""
    _check_shapes(st, visits, pos_b, ws, learn, elig, record, raster, action, steps, silent,
                  pm_spikes)
    B = st.shape[0]
    size = (B + n_chunks - 1) // n_chunks
    for k in jit.prange(n_chunks):
        _decide_range(k * size, min(B, (k + 1) * size), st, visits, pos_b, table, g_bias,
                      f_ptr, f_post, f_w, p_ptr, p_post, p_sign, p_proj, p_k, p_e, post_slot,
                      always, reach, ints, lif, ws, input_cur, explore, std, half, learn, elig, tp,
                      carry, powers, record, raster, action, steps, silent, pm_spikes)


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
