"""The numba backend's decision kernel: networks in the same state decide side by side.

The networks of a call are sorted by their input state (a counting sort, per contiguous part
of the batch when it runs on several threads) and each state's networks run on ``lanes``
*lanes*: every per-neuron quantity is a row of ``lanes`` values, so the bookkeeping of a step
(which neurons to update, which spiked, where their spikes go) is done once for all lanes and
the arithmetic runs over contiguous rows. Lanes are not in step: each lane is at its own step
of its own network's decision, and a lane whose decision is over takes the state's next
network (a decision takes 7 to 40 steps; lanes in lock-step would wait for the longest).

What each lane computes is what its network alone computes, operation for operation (the
reference's order and precision, see :mod:`snnctl.snn.bdm`):

* a neuron is updated on a step when, in some lane, it has a bias, receives the input or the
  noise, is off rest or receives a spike; in a lane where it has none of these it is at rest
  with no input, and its update gives rest again exactly (``v_rest == 0``; otherwise every
  neuron is updated on every step);
* synaptic input is summed in float64 from the neurons that spiked in some lane; a lane
  where the neuron did not spike adds zero, which leaves the (exact) sum unchanged;
* the STDP traces of the plastic synapses whose pre-synaptic neuron can spike in the state
  are evaluated from the first step on which that neuron spiked in some lane; before its
  first spike in a lane, that lane's traces are zero and stay zero exactly;
* unless spikes are recorded, a neuron is left out in a lane (held at rest, its input
  dropped) once its spikes can no longer reach a reported neuron before that lane's
  decision ends (``reach``), and nowhere updated when that holds in every lane;
* a finished lane's neurons, spikes and traces go back to rest before its next network.

So the actions, steps, spikes, visits, noise positions and eligibility equal the reference's
(``tests/test_backends.py``).
"""

from __future__ import annotations

import math

import numpy as np

from snnctl.common import jit
from snnctl.snn.backends.numba_kernels import (
    _check_shapes,
    _eligibility_carry,
    _membrane_step,
    _no_reach,
    _settle_release,
    _stdp_term,
    _touch,
    _trace_step,
)


@jit.njit
def lane_chunks(st, ns, n_parts):
    """(order, starts, parts): the batch cut into ``n_parts`` contiguous parts (a thread's
    work: it writes only its own networks' rows), each part's networks sorted by state
    (stable); chunk c (``order[starts[c]:starts[c + 1]]``) is the networks of one part in one
    state, part k holds chunks ``parts[k]..parts[k + 1] - 1``."""
    B = st.shape[0]
    n_parts = max(1, min(n_parts, B))
    order = np.empty(B, dtype=np.int64)
    starts = np.empty(n_parts * ns + 1, dtype=np.int64)
    parts = np.empty(n_parts + 1, dtype=np.int64)
    cnt = np.zeros(ns + 1, dtype=np.int64)
    fill = np.zeros(ns, dtype=np.int64)
    c = 0
    for k in range(n_parts):
        b0, b1 = k * B // n_parts, (k + 1) * B // n_parts
        parts[k] = c
        cnt[:] = 0
        for b in range(b0, b1):
            cnt[st[b] + 1] += 1
        cnt[0] = b0
        for s in range(ns):
            cnt[s + 1] += cnt[s]
        fill[:] = cnt[:ns]
        for b in range(b0, b1):
            order[fill[st[b]]] = b
            fill[st[b]] += 1
        for s in range(ns):
            if cnt[s + 1] > cnt[s]:
                starts[c] = cnt[s]
                c += 1
    parts[n_parts] = c
    starts[c] = B
    return order, starts[:c + 1], parts


@jit.njit
def decide_chunks(c0, c1, order, starts, st, visits, pos_b, table, g_bias, f_ptr, f_post, f_w,
                  p_ptr, p_post, p_sign, p_proj, p_k, p_e, post_slot, always, reach, can, ints,
                  lif, ws, input_cur, explore, std, half, learn, elig, tp, carry, powers,
                  record, raster, action, steps, silent, pm_spikes, lanes):
    """Decisions of the networks of chunks c0..c1-1 (see the module docstring)."""
    N = g_bias.shape[0]
    SIZE = table.shape[0]
    na, T, fb, count = ints[1], ints[2], ints[3], ints[4] != 0
    in0, noise0, pm0, has_floor = ints[5], ints[6], ints[7], ints[8] != 0
    window = ints[11]
    decay, gain, v_rest, thr, v_reset, v_floor = lif[0], lif[1], lif[2], lif[3], lif[4], lif[5]
    never = _no_reach(N)
    g_pre, g_post, a_plus, a_minus, g_c = tp[0], tp[1], tp[2], tp[3], tp[4]
    S = p_post.shape[0]
    L = lanes
    zero32 = np.float32(0.0)
    S1 = max(S, 1)
    NL = N * L
    f32 = np.zeros(5 * NL + S1 * L, dtype=np.float32)     # (a few allocations per call)
    v = f32[:NL].reshape((N, L))
    v[:, :] = v_rest
    prev = f32[NL:2 * NL].reshape((N, L))             # 0/1: spiked on the previous step
    now = f32[2 * NL:3 * NL].reshape((N, L))          # 0/1: spiked on this step
    x_pre = f32[3 * NL:4 * NL].reshape((N, L))
    x_post = f32[4 * NL:5 * NL].reshape((N, L))
    d = f32[5 * NL:].reshape((S1, L))                 # the decision's STDP, by synapse
    f64 = np.zeros(NL + S1 * L + na * L + L, dtype=np.float64)
    syn = f64[:NL].reshape((N, L))
    pw = f64[NL:NL + S1 * L].reshape((S1, L))         # signed plastic weights of the lanes
    noise = f64[NL + S1 * L:NL + S1 * L + na * L].reshape((na, L))
    sigma = f64[NL + S1 * L + na * L:]
    i64 = np.zeros(8 * N + 7 * L + na * L, dtype=np.int64)
    mark = i64[:N]                                    # the tick a neuron was last dirty on
    mark[:] = -1
    dirty = i64[N:2 * N]
    off_list = i64[2 * N:3 * N]                       # off rest in some lane
    now_list = i64[3 * N:4 * N]                       # spiked in some lane on this step
    prev_list = i64[4 * N:5 * N]
    pre_list = i64[5 * N:6 * N]                       # plastic pre neurons that can spike
    post_list = i64[6 * N:7 * N]                      # ... and their post neurons
    post_mark = i64[7 * N:8 * N]
    post_mark[:] = -1
    net = i64[8 * N:8 * N + L]                        # the lane's network
    t_of = i64[8 * N + L:8 * N + 2 * L]               # the lane's step in its decision
    pos = i64[8 * N + 2 * L:8 * N + 3 * L]            # the lane's noise position
    first = i64[8 * N + 3 * L:8 * N + 4 * L]          # the step of its first PM spike
    end = i64[8 * N + 4 * L:8 * N + 5 * L]            # the step its decision ends on
    lefts = i64[8 * N + 5 * L:8 * N + 6 * L]          # its steps left after this one
    at = i64[8 * N + 6 * L:8 * N + 7 * L]            # its noise table index on this step
    counts = i64[8 * N + 7 * L:].reshape((na, L))     # its PM spikes
    bools = np.zeros(N + L + na * L, dtype=np.bool_)
    pre_on = bools[:N]                                # a plastic pre neuron has spiked
    alive = bools[N:N + L]                            # the lane has a network
    cand = bools[N + L:].reshape((na, L))             # its readout's candidates
    tick = 0
    for c in range(c0, c1):
        a0, a1 = starts[c], starts[c + 1]
        s = st[order[a0]]
        rs = reach[s]
        cs = can[s]
        in_col = in0 + s
        noise_c0 = noise0 + s * na
        # the plastic synapses whose pre-synaptic neuron can spike in this state
        n_pre = 0
        n_post = 0
        for i in range(N):
            if cs[i] and p_ptr[i + 1] > p_ptr[i]:
                pre_list[n_pre] = i
                n_pre += 1
                pre_on[i] = False
                for e in range(p_ptr[i], p_ptr[i + 1]):
                    j = p_post[e]
                    if post_mark[j] != c:
                        post_mark[j] = c
                        post_list[n_post] = j
                        n_post += 1
        nl = min(L, a1 - a0)
        nxt = a0
        n_alive = 0
        n_prev = 0
        n_off = 0
        for q in range(L):
            alive[q] = False
        while True:
            # idle lanes take the chunk's next network
            for q in range(nl):
                if alive[q] or nxt >= a1:
                    continue
                b = order[nxt]
                nxt += 1
                sig = 0.0
                if explore:
                    sig = np.float64(np.float32(std / math.sqrt(1.0 + np.float64(visits[b, s])
                                                                / half)))
                visits[b, s] += 1
                net[q], sigma[q], pos[q], t_of[q] = b, sig, pos_b[b], 0
                at[q] = pos_b[b] % SIZE
                alive[q], first[q], end[q] = True, -1, T
                n_alive += 1
                for a in range(na):
                    counts[a, q] = 0
                for r in range(n_pre):
                    i = pre_list[r]
                    for e in range(p_ptr[i], p_ptr[i + 1]):
                        pw[e, q] = p_sign[e] * np.float64(ws[p_proj[e]][b, p_k[e]])
            if n_alive == 0:
                break
            tick += 1
            left = -1                                 # the most steps left in any lane
            for q in range(nl):
                lq = -1                               # (a lane without a network: none)
                if alive[q]:
                    lq = never if record else end[q] - 1 - t_of[q]
                lefts[q] = lq
                left = max(left, lq)
            n_d = 0
            for r in range(always.shape[0]):
                j = always[r]
                if rs[j] <= left:
                    n_d = _touch(j, tick, mark, dirty, n_d)
            for r in range(n_off):
                j = off_list[r]
                if rs[j] <= left:
                    n_d = _touch(j, tick, mark, dirty, n_d)
                else:
                    for q in range(nl):
                        v[j, q] = v_rest              # left out from now on: at rest
            extra = na if explore else 0
            for r in range(-1, extra):
                j = in_col if r < 0 else noise_c0 + r
                if rs[j] <= left:
                    n_d = _touch(j, tick, mark, dirty, n_d)
            for r in range(n_prev):                  # the spikes of the previous step arrive
                i = prev_list[r]
                left_i = -1                           # the most steps left where i spiked
                for q in range(nl):
                    if prev[i, q] != 0:
                        left_i = max(left_i, lefts[q])
                for e in range(f_ptr[i], f_ptr[i + 1]):
                    j = f_post[e]
                    r_j = rs[j]
                    if r_j <= left_i:
                        w64 = f_w[e]
                        got = False
                        for q in range(nl):
                            hit = prev[i, q] != 0 and r_j <= lefts[q]
                            syn[j, q] += w64 if hit else 0.0
                            got |= hit
                        if got:
                            n_d = _touch(j, tick, mark, dirty, n_d)
                for e in range(p_ptr[i], p_ptr[i + 1]):
                    j = p_post[e]
                    r_j = rs[j]
                    if r_j <= left_i:
                        got = False
                        for q in range(nl):
                            hit = prev[i, q] != 0 and r_j <= lefts[q]
                            syn[j, q] += pw[e, q] if hit else 0.0
                            got |= hit
                        if got:
                            n_d = _touch(j, tick, mark, dirty, n_d)
                pre_on[i] = True
            if explore:                               # (table[(pos + t na + a) % SIZE])
                for a in range(na):
                    for q in range(nl):
                        k = at[q] + a
                        k = k - SIZE if k >= SIZE else k
                        noise[a, q] = np.float64(table[k]) * sigma[q]
            n_now = 0
            n_off = 0
            for r in range(n_d):
                j = dirty[r]
                c_j = g_bias[j]
                if j == in_col:
                    c_j = c_j + input_cur
                a_n = j - noise_c0 if explore and noise_c0 <= j < noise_c0 + na else -1
                r_j = rs[j]
                any_f = False
                any_off = False
                for q in range(nl):
                    c_q = c_j + noise[a_n, q] if a_n >= 0 else c_j
                    cur = np.float32(c_q + syn[j, q])
                    syn[j, q] = 0.0
                    vn = _membrane_step(v[j, q], cur, decay, gain, v_rest)
                    fired = vn > thr
                    if fired:
                        vn = v_reset
                    if has_floor and vn < v_floor:
                        vn = v_floor
                    if r_j > lefts[q]:                # left out in this lane: at rest
                        vn = v_rest
                        fired = False
                    v[j, q] = vn
                    now[j, q] = np.float32(1.0) if fired else zero32
                    any_f |= fired
                    any_off |= vn != 0
                if any_off:
                    off_list[n_off] = j
                    n_off += 1
                if any_f:
                    now_list[n_now] = j
                    n_now += 1
                    if record:
                        for q in range(nl):
                            if now[j, q] != 0:
                                raster[net[q], t_of[q], j] = True
            # readout
            for q in range(nl):
                if not alive[q]:
                    continue
                any_pm = False
                for a in range(na):
                    if now[pm0 + a, q] != 0:
                        counts[a, q] += 1
                        any_pm = True
                if not count and first[q] < 0 and any_pm:
                    first[q] = t_of[q]
                    for a in range(na):
                        cand[a, q] = now[pm0 + a, q] != 0
                    end[q] = min(t_of[q] + 1 + fb, T)
            # STDP of the plastic synapses whose pre-synaptic neuron has spiked in some lane
            if learn:
                for r in range(n_pre):
                    i = pre_list[r]
                    if not pre_on[i]:
                        continue
                    for q in range(nl):
                        if alive[q]:
                            x_pre[i, q] = _trace_step(x_pre[i, q], prev[i, q], g_pre)
                    for e in range(p_ptr[i], p_ptr[i + 1]):
                        j = p_post[e]
                        for q in range(nl):
                            if alive[q]:
                                stdp = _stdp_term(x_pre[i, q], now[j, q], prev[i, q],
                                                  x_post[j, q], a_plus, a_minus)
                                d[e, q] = _trace_step(d[e, q], stdp, g_c)
                for r in range(n_post):
                    j = post_list[r]
                    for q in range(nl):
                        if alive[q]:
                            x_post[j, q] = _trace_step(x_post[j, q], now[j, q], g_post)
            # this step's spikes become the next step's arrivals
            for r in range(n_prev):
                i = prev_list[r]
                for q in range(nl):
                    prev[i, q] = zero32
            for r in range(n_now):
                j = now_list[r]
                for q in range(nl):
                    prev[j, q] = now[j, q]
                    now[j, q] = zero32
                prev_list[r] = j
            n_prev = n_now
            # lanes whose decision is over: their outcome, then the lane back to rest
            for q in range(nl):
                if not alive[q]:
                    continue
                t_of[q] += 1
                at[q] = at[q] + na - SIZE if at[q] + na >= SIZE else at[q] + na
                if t_of[q] < end[q]:
                    continue
                alive[q] = False
                n_alive -= 1
                b = net[q]
                _outcome(b, q, count, first, counts, cand, table, pos, T, na, SIZE, action,
                         silent, pm_spikes)
                steps[b] = t_of[q]
                if learn:
                    if carry:
                        f = powers[t_of[q]]
                        for e in range(S):
                            elig[b, p_e[e]] = _eligibility_carry(elig[b, p_e[e]], f, d[e, q])
                    else:
                        for e in range(S):
                            elig[b, p_e[e]] = d[e, q]
                pos_b[b] = (pos[q] + window) % SIZE
                for r in range(n_prev):
                    prev[prev_list[r], q] = zero32
                if v_rest == 0:
                    for r in range(n_off):
                        v[off_list[r], q] = zero32
                else:
                    for j in range(N):
                        v[j, q] = v_rest
                for r in range(n_pre):
                    i = pre_list[r]
                    x_pre[i, q] = zero32
                    for e in range(p_ptr[i], p_ptr[i + 1]):
                        d[e, q] = zero32
                for r in range(n_post):
                    x_post[post_list[r], q] = zero32
        # (every lane is at rest again: the next chunk starts clean)


def _outcome_py(b, q, count, first, counts, cand, table, pos, T, na, SIZE, action, silent,
                pm_spikes):
    """Lane q's readout into network b's outputs: the candidates, ties to the largest
    tie-break value of its window (the first if equal), silence, PM spike counts."""
    if count:
        top = 0
        for a in range(na):
            top = max(top, counts[a, q])
        for a in range(na):
            cand[a, q] = counts[a, q] == top
        silent[b] = top == 0
    elif first[q] < 0:
        for a in range(na):
            cand[a, q] = True
        silent[b] = True
    else:
        silent[b] = False
    best = -1
    tie0 = pos[q] + T * na
    for a in range(na):
        if cand[a, q] and (best < 0 or table[(tie0 + a) % SIZE] > table[(tie0 + best) % SIZE]):
            best = a
    action[b] = best
    for a in range(na):
        pm_spikes[b, a] = counts[a, q]


_outcome = jit.inline(_outcome_py)


@jit.njit
def _settle_first(settle, rule, st, elig, ws):
    """The TD settlement of the rule's pending rewards with ``st`` as their next states (when
    ``settle``); the number of rows with a ``last_state`` out of range (then nothing else
    happens)."""
    if not settle:
        return 0
    V, pend, pdisc, has_pend, last, dop, rule_ints, signs, bounds, td_k, rel_k = rule
    return _settle_release(has_pend.copy(), st, True, V, pend, pdisc, has_pend, last, td_k,
                           np.empty(st.shape[0], dtype=np.float32), dop, elig, ws, rule_ints,
                           signs, bounds, rel_k)


@jit.njit
def decide(settle, rule, st, visits, pos_b, table, g_bias, f_ptr, f_post, f_w, p_ptr, p_post,
           p_sign, p_proj, p_k, p_e, post_slot, always, reach, can, ints, lif, ws, input_cur,
           explore, std, half, learn, elig, tp, carry, powers, record, raster, action, steps,
           silent, pm_spikes, lanes):
    """Every network's decision, on this thread, the networks of each state on ``lanes``
    lanes; first, when ``settle``, the TD settlement of ``rule`` (the rule's buffers, see
    :func:`_settle_first`). Returns the rows :func:`_settle_first` could not settle (no
    decision is made then)."""
    _check_shapes(st, visits, pos_b, ws, learn, elig, record, raster, action, steps, silent,
                  pm_spikes)
    bad = _settle_first(settle, rule, st, elig, ws)
    if bad:
        return bad
    order, starts, _ = lane_chunks(st, reach.shape[0], 1)
    decide_chunks(0, starts.shape[0] - 1, order, starts, st, visits, pos_b, table, g_bias,
                  f_ptr, f_post, f_w, p_ptr, p_post, p_sign, p_proj, p_k, p_e, post_slot,
                  always, reach, can, ints, lif, ws, input_cur, explore, std, half, learn,
                  elig, tp, carry, powers, record, raster, action, steps, silent, pm_spikes,
                  min(lanes, st.shape[0]))
    return 0


@jit.njit(parallel=True)
def decide_parallel(n_parts, settle, rule, st, visits, pos_b, table, g_bias, f_ptr, f_post,
                    f_w, p_ptr, p_post, p_sign, p_proj, p_k, p_e, post_slot, always, reach, can,
                    ints, lif, ws, input_cur, explore, std, half, learn, elig, tp, carry,
                    powers, record, raster, action, steps, silent, pm_spikes, lanes):
    """:func:`decide` over numba's threads: ``n_parts`` contiguous parts of the batch (see
    :func:`lane_chunks`), one work item each (the settlement runs first, on one thread)."""
    _check_shapes(st, visits, pos_b, ws, learn, elig, record, raster, action, steps, silent,
                  pm_spikes)
    bad = _settle_first(settle, rule, st, elig, ws)
    if bad:
        return bad
    order, starts, parts = lane_chunks(st, reach.shape[0], n_parts)
    L = min(lanes, st.shape[0])
    for k in jit.prange(parts.shape[0] - 1):
        decide_chunks(parts[k], parts[k + 1], order, starts, st, visits, pos_b, table, g_bias,
                      f_ptr, f_post, f_w, p_ptr, p_post, p_sign, p_proj, p_k, p_e, post_slot,
                      always, reach, can, ints, lif, ws, input_cur, explore, std, half, learn,
                      elig, tp, carry, powers, record, raster, action, steps, silent, pm_spikes,
                      L)
    return 0
