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

The kernel, :func:`decide` (:func:`decide_parallel`: the same over numba's threads), reads a
:class:`Call` (the network's :class:`~.numba_kernels.Graph`, the call's :class:`Inputs`, its
:class:`Learning` and :class:`Outputs`) and runs the chunks of networks of one state
(:func:`lane_chunks`) one after the other (:func:`decide_chunks`); a chunk's steps are named
(:func:`_run_chunk`): idle lanes take the chunk's next network (:func:`_fill_lanes`), the
neurons to update are listed (:func:`_mark_dirty`), the previous step's spikes arrive
(:func:`_deliver`), the noise is drawn (:func:`_draw_noise`), the listed neurons are updated
(:func:`_update`), the readout counts the PM spikes (:func:`_readout`), the STDP traces follow
(:func:`_stdp`), this step's spikes become the next step's arrivals (:func:`_shift_spikes`),
and the lanes whose decision is over write their outcome and go back to rest
(:func:`_finish_lanes`). The per-call work arrays are a :class:`Work` (:class:`Lanes`,
:class:`Lists`). Every step helper is inlined into :func:`_run_chunk` (``jit.inline``), which
counts no references (see there why).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from snnctl.common import jit
from snnctl.snn.backends.numba_kernels import (
    I_COUNT,
    I_FB,
    I_HAS_FLOOR,
    I_IN0,
    I_NA,
    I_NOISE0,
    I_PM0,
    I_T,
    I_WINDOW,
    LIF_DECAY,
    LIF_FLOOR,
    LIF_GAIN,
    LIF_RESET,
    LIF_REST,
    LIF_THRESHOLD,
    Graph,
    Rule,
    _eligibility_carry,
    _membrane_step,
    _no_reach,
    _settle_release,
    _stdp_term,
    _touch,
    _trace_step,
)

# Indices into Learning.trace (float32)
TRACE_PRE_DECAY = 0
"""Decay per step of the pre-synaptic trace."""
TRACE_POST_DECAY = 1
"""Decay per step of the post-synaptic trace."""
TRACE_A_PLUS = 2
"""Amplitude of potentiation (pre before post)."""
TRACE_A_MINUS = 3
"""Amplitude of depression (post before pre)."""
TRACE_ELIG_DECAY = 4
"""Decay per step of the decision's STDP (the eligibility)."""
TRACE_SIZE = 5
"""Length of Learning.trace."""


class Inputs(NamedTuple):
    """A decision call's per-network inputs (B networks, ns states) and its exploration."""

    state: np.ndarray
    """(B,) int64 each network's input state."""
    visits: np.ndarray
    """(B, ns) float32 decisions made per state (a decision adds one)."""
    noise_pos: np.ndarray
    """(B,) int64 position in the noise table (a decision advances it by its window)."""
    table: np.ndarray
    """(SIZE,) float32 the noise table (standard normals, read cyclically)."""
    weights: tuple[np.ndarray, ...]
    """The plastic weights, (B, n_p) float32 per projection."""
    input_current: float
    """Current into the state's input neuron."""
    explore: bool
    """Noise currents into the state's noise neurons."""
    explore_std: float
    """Their std before the visit decay."""
    half_visits: float
    """Visits at which the std has fallen to 1/sqrt(2) of it."""


class Learning(NamedTuple):
    """The decision's STDP: whether it is evaluated, and where it goes."""

    learn: bool
    """Evaluate the STDP of the plastic synapses into ``elig``."""
    elig: np.ndarray
    """(B, S) float32 the eligibility ((0, 0) unless ``learn``)."""
    trace: np.ndarray
    """(TRACE_SIZE,) float32 trace constants, named by the ``TRACE_*`` indices."""
    carry: bool
    """Add the decision's STDP to the decayed eligibility (else it replaces it)."""
    powers: np.ndarray
    """(T + 1,) float32 the eligibility decay to the power of a decision's steps."""


class Outputs(NamedTuple):
    """A decision call's per-network outputs (written for every network)."""

    record: bool
    """Record every spike into ``raster`` (and leave no neuron out)."""
    raster: np.ndarray
    """(B, T, N) bool the spikes, by network, step and neuron ((1, 1, 1) unless ``record``)."""
    action: np.ndarray
    """(B,) int64 the action chosen."""
    steps: np.ndarray
    """(B,) int64 the steps the decision took."""
    silent: np.ndarray
    """(B,) bool no PM neuron spiked (the action is the noise table's tie-break)."""
    pm_spikes: np.ndarray
    """(B, na) int64 spikes of each PM neuron."""


class Call(NamedTuple):
    """Everything a decision call reads and writes, grouped."""

    graph: Graph
    """The network's structure."""
    inputs: Inputs
    """The per-network inputs."""
    learning: Learning
    """The decision's STDP."""
    outputs: Outputs
    """The per-network outputs."""


class Chunks(NamedTuple):
    """The batch's networks sorted into chunks (:func:`lane_chunks`)."""

    order: np.ndarray
    """(B,) int64 the networks, chunk after chunk."""
    starts: np.ndarray
    """(C + 1,) int64 chunk c is ``order[starts[c]:starts[c + 1]]``."""
    parts: np.ndarray
    """(n_parts + 1,) int64 part k (a thread's work) holds chunks parts[k]..parts[k+1]-1."""


class Lanes(NamedTuple):
    """The per-lane work arrays of a call (L lanes; row q, or column q, is lane q's)."""

    v: np.ndarray
    """(N, L) float32 membrane potential."""
    prev: np.ndarray
    """(N, L) float32 0/1: spiked on the previous step."""
    now: np.ndarray
    """(N, L) float32 0/1: spiked on this step."""
    x_pre: np.ndarray
    """(N, L) float32 pre-synaptic traces."""
    x_post: np.ndarray
    """(N, L) float32 post-synaptic traces."""
    d: np.ndarray
    """(max(S, 1), L) float32 the decision's STDP, by plastic synapse."""
    syn: np.ndarray
    """(N, L) float64 synaptic input arriving on this step."""
    pw: np.ndarray
    """(max(S, 1), L) float64 signed plastic weights of the lane's network."""
    noise: np.ndarray
    """(na, L) float64 this step's noise currents."""
    sigma: np.ndarray
    """(L,) float64 the lane's noise std."""
    net: np.ndarray
    """(L,) int64 the lane's network."""
    t_of: np.ndarray
    """(L,) int64 the lane's step in its decision."""
    pos: np.ndarray
    """(L,) int64 the lane's noise position at its decision's start."""
    first: np.ndarray
    """(L,) int64 the step of its first PM spike (-1: none yet)."""
    end: np.ndarray
    """(L,) int64 the step its decision ends on."""
    lefts: np.ndarray
    """(L,) int64 its steps left after this one (-1: no network)."""
    at: np.ndarray
    """(L,) int64 its noise table index on this step."""
    counts: np.ndarray
    """(na, L) int64 its PM spikes."""
    alive: np.ndarray
    """(L,) bool the lane has a network."""
    cand: np.ndarray
    """(na, L) bool its readout's candidates."""


class Lists(NamedTuple):
    """Per-neuron bookkeeping of a call, shared by the lanes ((N,) each; a list's length is
    kept by the kernel)."""

    mark: np.ndarray
    """int64 the tick a neuron was last listed on (-1: never)."""
    dirty: np.ndarray
    """int64 the neurons to update on this step."""
    off: np.ndarray
    """int64 the neurons off rest in some lane."""
    now: np.ndarray
    """int64 the neurons that spiked in some lane on this step."""
    prev: np.ndarray
    """int64 ... on the previous step."""
    pre: np.ndarray
    """int64 the plastic synapses' pre-synaptic neurons that can spike in the state."""
    post: np.ndarray
    """int64 ... and their post-synaptic neurons."""
    post_mark: np.ndarray
    """int64 the chunk a neuron was last put on ``post`` in (-1: never)."""
    pre_on: np.ndarray
    """bool a neuron of ``pre`` has spiked in some lane of the chunk."""


class Work(NamedTuple):
    """The per-call work arrays."""

    lanes: Lanes
    """By lane."""
    lists: Lists
    """Shared by the lanes."""


class Chunk(NamedTuple):
    """One chunk of networks (``order[a0:a1]``), all in state ``s``, and what the state
    fixes."""

    order: np.ndarray
    """(B,) int64 the call's networks, chunk after chunk."""
    a0: int
    """Start of the chunk in ``order``."""
    a1: int
    """End of the chunk in ``order``."""
    s: int
    """The state."""
    nl: int
    """Lanes in use: min(L, a1 - a0)."""
    reach: np.ndarray
    """(N,) int64 the state's reach (:attr:`~.numba_kernels.Graph.reach`)."""
    in_col: int
    """The state's input neuron."""
    noise0: int
    """The state's first noise neuron."""
    n_pre: int
    """Length of ``Lists.pre``."""
    n_post: int
    """Length of ``Lists.post``."""


@jit.njit
def lane_chunks(st: np.ndarray, ns: int, n_parts: int) -> Chunks:
    """The batch cut into ``n_parts`` contiguous parts (a thread's work: it writes only its
    own networks' rows), each part's networks sorted by state (stable), as :class:`Chunks`:
    chunk c (``order[starts[c]:starts[c + 1]]``) is the networks of one part in one state,
    part k holds chunks ``parts[k]..parts[k + 1] - 1``."""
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
    return Chunks(order, starts[:c + 1], parts)


@jit.inline
def _work(call: Call, L: int) -> Work:
    """The work arrays of a call on ``L`` lanes (a few allocations), at rest."""
    g = call.graph
    N = g.bias.shape[0]
    na = g.ints[I_NA]
    S1 = max(g.p_post.shape[0], 1)
    NL = N * L
    f32 = np.zeros(5 * NL + S1 * L, dtype=np.float32)
    f64 = np.zeros(NL + S1 * L + na * L + L, dtype=np.float64)
    i64 = np.zeros(8 * N + 7 * L + na * L, dtype=np.int64)
    bools = np.zeros(N + L + na * L, dtype=np.bool_)
    o64 = NL + S1 * L                                 # (offsets into f64 and i64)
    oi = 8 * N
    lanes = Lanes(
        v=f32[:NL].reshape((N, L)), prev=f32[NL:2 * NL].reshape((N, L)),
        now=f32[2 * NL:3 * NL].reshape((N, L)), x_pre=f32[3 * NL:4 * NL].reshape((N, L)),
        x_post=f32[4 * NL:5 * NL].reshape((N, L)), d=f32[5 * NL:].reshape((S1, L)),
        syn=f64[:NL].reshape((N, L)), pw=f64[NL:o64].reshape((S1, L)),
        noise=f64[o64:o64 + na * L].reshape((na, L)), sigma=f64[o64 + na * L:],
        net=i64[oi:oi + L], t_of=i64[oi + L:oi + 2 * L], pos=i64[oi + 2 * L:oi + 3 * L],
        first=i64[oi + 3 * L:oi + 4 * L], end=i64[oi + 4 * L:oi + 5 * L],
        lefts=i64[oi + 5 * L:oi + 6 * L], at=i64[oi + 6 * L:oi + 7 * L],
        counts=i64[oi + 7 * L:].reshape((na, L)),
        alive=bools[N:N + L], cand=bools[N + L:].reshape((na, L)))
    lists = Lists(mark=i64[:N], dirty=i64[N:2 * N], off=i64[2 * N:3 * N],
                  now=i64[3 * N:4 * N], prev=i64[4 * N:5 * N], pre=i64[5 * N:6 * N],
                  post=i64[6 * N:7 * N], post_mark=i64[7 * N:8 * N], pre_on=bools[:N])
    lanes.v[:, :] = g.lif[LIF_REST]
    lists.mark[:] = -1
    lists.post_mark[:] = -1
    return Work(lanes, lists)


@jit.inline
def _chunk(c: int, chunks: Chunks, call: Call, w: Work, L: int) -> Chunk:
    """Chunk ``c`` of ``chunks``: its state, and its plastic synapses whose pre-synaptic
    neuron can spike in the state (``w.lists.pre``, their post neurons ``w.lists.post``)."""
    g, lists = call.graph, w.lists
    a0, a1 = chunks.starts[c], chunks.starts[c + 1]
    s = call.inputs.state[chunks.order[a0]]
    cs = g.can[s]
    p_ptr, p_post = g.p_ptr, g.p_post
    pre_list, post_list, post_mark, pre_on = lists.pre, lists.post, lists.post_mark, lists.pre_on
    n_pre = 0
    n_post = 0
    for i in range(g.bias.shape[0]):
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
    na = g.ints[I_NA]
    return Chunk(order=chunks.order, a0=a0, a1=a1, s=s, nl=min(L, a1 - a0), reach=g.reach[s],
                 in_col=g.ints[I_IN0] + s, noise0=g.ints[I_NOISE0] + s * na, n_pre=n_pre,
                 n_post=n_post)


@jit.inline
def _fill_lanes(k: Chunk, nxt: int, n_alive: int, call: Call, lanes: Lanes,
                lists: Lists) -> tuple[int, int]:
    """Idle lanes take the chunk's next networks (from ``order[nxt]`` on): their noise std,
    visit, noise position, counters and plastic weights. Returns (nxt, n_alive)."""
    g, inp = call.graph, call.inputs
    na, T, SIZE = g.ints[I_NA], g.ints[I_T], inp.table.shape[0]
    s, a1, nl, n_pre, order = k.s, k.a1, k.nl, k.n_pre, k.order
    visits, pos_b, ws = inp.visits, inp.noise_pos, inp.weights
    explore, std, half = inp.explore, inp.explore_std, inp.half_visits
    p_ptr, p_sign, p_proj, p_k, pre_list = g.p_ptr, g.p_sign, g.p_proj, g.p_k, lists.pre
    alive, net, sigma, pos, t_of = lanes.alive, lanes.net, lanes.sigma, lanes.pos, lanes.t_of
    at, first, end, counts, pw = lanes.at, lanes.first, lanes.end, lanes.counts, lanes.pw
    for q in range(nl):
        if alive[q] or nxt >= a1:
            continue
        b = order[nxt]
        nxt += 1
        sig = 0.0
        if explore:
            sig = np.float64(np.float32(std / math.sqrt(1.0 + np.float64(visits[b, s]) / half)))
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
    return nxt, n_alive


@jit.inline
def _steps_left(k: Chunk, call: Call, lanes: Lanes) -> int:
    """Each lane's steps left after this one (``lanes.lefts``; every neuron's reach when
    spikes are recorded, -1 without a network); returns the most in any lane."""
    never = _no_reach(call.graph.bias.shape[0])
    record = call.outputs.record
    alive, end, t_of, lefts = lanes.alive, lanes.end, lanes.t_of, lanes.lefts
    left = -1
    for q in range(k.nl):
        lq = -1
        if alive[q]:
            lq = never if record else end[q] - 1 - t_of[q]
        lefts[q] = lq
        left = max(left, lq)
    return left


@jit.inline
def _mark_dirty(k: Chunk, tick: int, left: int, n_off: int, call: Call, w: Work) -> int:
    """List this step's neurons to update that still reach a reported neuron in some lane
    (``left``: the most steps left): the ``always`` ones, those off rest (a neuron off rest
    that no longer reaches one goes to rest in every lane), the input and noise neurons.
    Returns the list's length."""
    g, v, lists = call.graph, w.lanes.v, w.lists
    rs, mark, dirty, off_list, always = k.reach, lists.mark, lists.dirty, lists.off, g.always
    nl, in_col, noise0 = k.nl, k.in_col, k.noise0
    v_rest = g.lif[LIF_REST]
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
                v[j, q] = v_rest                      # left out from now on: at rest
    extra = g.ints[I_NA] if call.inputs.explore else 0
    for r in range(-1, extra):
        j = in_col if r < 0 else noise0 + r
        if rs[j] <= left:
            n_d = _touch(j, tick, mark, dirty, n_d)
    return n_d


@jit.inline
def _deliver(k: Chunk, tick: int, n_d: int, n_prev: int, g: Graph, w: Work) -> int:
    """The spikes of the previous step arrive: each lane where a listed neuron spiked adds
    the weights of its fixed and plastic synapses into ``syn`` of their targets that still
    reach a reported neuron in that lane, and the targets are listed. Returns the list's
    length."""
    lanes, lists = w.lanes, w.lists
    rs, nl, prev, lefts, syn, pw = k.reach, k.nl, lanes.prev, lanes.lefts, lanes.syn, lanes.pw
    mark, dirty, prev_list, pre_on = lists.mark, lists.dirty, lists.prev, lists.pre_on
    f_ptr, f_post, f_w, p_ptr, p_post = g.f_ptr, g.f_post, g.f_w, g.p_ptr, g.p_post
    for r in range(n_prev):
        i = prev_list[r]
        left_i = -1                                   # the most steps left where i spiked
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
    return n_d


@jit.inline
def _draw_noise(k: Chunk, na: int, table: np.ndarray, lanes: Lanes) -> None:
    """This step's noise currents of each lane: ``table[(pos + t na + a) % SIZE]`` times its
    std."""
    SIZE = table.shape[0]
    nl, at, noise, sigma = k.nl, lanes.at, lanes.noise, lanes.sigma
    for a in range(na):
        for q in range(nl):
            i = at[q] + a
            i = i - SIZE if i >= SIZE else i
            noise[a, q] = np.float64(table[i]) * sigma[q]


@jit.inline
def _update(k: Chunk, n_d: int, call: Call, w: Work) -> tuple[int, int]:
    """The LIF step of the listed neurons in every lane (bias, input, noise and synaptic
    current; a neuron left out in a lane stays at rest there), their spikes into
    ``lanes.now`` (and the raster when recording). Returns (n_now, n_off): the lengths of
    the lists of neurons that spiked and of those off rest in some lane."""
    g, inp, out, lanes, lists = call.graph, call.inputs, call.outputs, w.lanes, w.lists
    lif, ints = g.lif, g.ints
    decay, gain, v_rest = lif[LIF_DECAY], lif[LIF_GAIN], lif[LIF_REST]
    thr, v_reset, v_floor = lif[LIF_THRESHOLD], lif[LIF_RESET], lif[LIF_FLOOR]
    has_floor, na, explore = ints[I_HAS_FLOOR] != 0, ints[I_NA], inp.explore
    v, now, syn, noise, lefts = lanes.v, lanes.now, lanes.syn, lanes.noise, lanes.lefts
    bias, dirty, off_list, now_list = g.bias, lists.dirty, lists.off, lists.now
    nl, rs, in_col, noise0, input_cur = k.nl, k.reach, k.in_col, k.noise0, inp.input_current
    record, raster, net, t_of = out.record, out.raster, lanes.net, lanes.t_of
    zero32 = np.float32(0.0)
    n_now = 0
    n_off = 0
    for r in range(n_d):
        j = dirty[r]
        c_j = bias[j]
        if j == in_col:
            c_j = c_j + input_cur
        a_n = j - noise0 if explore and noise0 <= j < noise0 + na else -1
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
            if r_j > lefts[q]:                        # left out in this lane: at rest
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
    return n_now, n_off


@jit.inline
def _readout(k: Chunk, ints: np.ndarray, lanes: Lanes) -> None:
    """Each lane's PM spikes of this step: counted, and (``first`` readout) the first step
    with one fixes the candidates and ends the decision ``feedback`` steps later."""
    na, pm0, T, fb = ints[I_NA], ints[I_PM0], ints[I_T], ints[I_FB]
    count = ints[I_COUNT] != 0
    now, first, alive, counts = lanes.now, lanes.first, lanes.alive, lanes.counts
    cand, end, t_of = lanes.cand, lanes.end, lanes.t_of
    for q in range(k.nl):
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


@jit.inline
def _stdp(k: Chunk, g: Graph, trace: np.ndarray, w: Work) -> None:
    """The STDP traces of the plastic synapses whose pre-synaptic neuron has spiked in some
    lane (``trace``: :attr:`Learning.trace`), in every lane with a network."""
    lanes, lists = w.lanes, w.lists
    g_pre, g_post, g_c = trace[TRACE_PRE_DECAY], trace[TRACE_POST_DECAY], trace[TRACE_ELIG_DECAY]
    a_plus, a_minus = trace[TRACE_A_PLUS], trace[TRACE_A_MINUS]
    alive, prev, now, x_pre, x_post, d = (lanes.alive, lanes.prev, lanes.now, lanes.x_pre,
                                          lanes.x_post, lanes.d)
    nl, pre_list, pre_on, post_list = k.nl, lists.pre, lists.pre_on, lists.post
    p_ptr, p_post = g.p_ptr, g.p_post
    for r in range(k.n_pre):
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
                    stdp = _stdp_term(x_pre[i, q], now[j, q], prev[i, q], x_post[j, q],
                                      a_plus, a_minus)
                    d[e, q] = _trace_step(d[e, q], stdp, g_c)
    for r in range(k.n_post):
        j = post_list[r]
        for q in range(nl):
            if alive[q]:
                x_post[j, q] = _trace_step(x_post[j, q], now[j, q], g_post)


@jit.inline
def _shift_spikes(k: Chunk, n_prev: int, n_now: int, w: Work) -> int:
    """This step's spikes become the next step's arrivals (``prev``; ``now`` cleared).
    Returns the length of the new ``prev`` list."""
    prev, now, prev_list, now_list = w.lanes.prev, w.lanes.now, w.lists.prev, w.lists.now
    nl = k.nl
    zero32 = np.float32(0.0)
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
    return n_now


@jit.inline
def _outcome(b: int, q: int, call: Call, lanes: Lanes) -> None:
    """Lane q's readout into network b's outputs: the candidates, ties to the largest
    tie-break value of its window (the first if equal), silence, PM spike counts."""
    ints, table, out = call.graph.ints, call.inputs.table, call.outputs
    na, T, SIZE = ints[I_NA], ints[I_T], table.shape[0]
    counts, cand, silent, pm_spikes = lanes.counts, lanes.cand, out.silent, out.pm_spikes
    if ints[I_COUNT] != 0:
        top = 0
        for a in range(na):
            top = max(top, counts[a, q])
        for a in range(na):
            cand[a, q] = counts[a, q] == top
        silent[b] = top == 0
    elif lanes.first[q] < 0:
        for a in range(na):
            cand[a, q] = True
        silent[b] = True
    else:
        silent[b] = False
    best = -1
    tie0 = lanes.pos[q] + T * na
    for a in range(na):
        if cand[a, q] and (best < 0 or table[(tie0 + a) % SIZE] > table[(tie0 + best) % SIZE]):
            best = a
    out.action[b] = best
    for a in range(na):
        pm_spikes[b, a] = counts[a, q]


@jit.inline
def _store_eligibility(b: int, q: int, g: Graph, learning: Learning, lanes: Lanes) -> None:
    """Lane q's STDP into network b's eligibility: added to the eligibility decayed over the
    decision's steps (``carry``), or in its place."""
    elig, d, p_e = learning.elig, lanes.d, g.p_e
    S = g.p_post.shape[0]
    if learning.carry:
        f = learning.powers[lanes.t_of[q]]
        for e in range(S):
            elig[b, p_e[e]] = _eligibility_carry(elig[b, p_e[e]], f, d[e, q])
    else:
        for e in range(S):
            elig[b, p_e[e]] = d[e, q]


@jit.inline
def _rest_lane(q: int, k: Chunk, n_prev: int, n_off: int, g: Graph, w: Work) -> None:
    """Lane q back to rest: its spikes, potentials, traces and STDP."""
    lanes, lists = w.lanes, w.lists
    prev, v, x_pre, x_post, d = lanes.prev, lanes.v, lanes.x_pre, lanes.x_post, lanes.d
    prev_list, off_list, pre_list, post_list = lists.prev, lists.off, lists.pre, lists.post
    p_ptr = g.p_ptr
    zero32 = np.float32(0.0)
    v_rest = g.lif[LIF_REST]
    for r in range(n_prev):
        prev[prev_list[r], q] = zero32
    if v_rest == 0:
        for r in range(n_off):
            v[off_list[r], q] = zero32
    else:
        for j in range(g.bias.shape[0]):
            v[j, q] = v_rest
    for r in range(k.n_pre):
        i = pre_list[r]
        x_pre[i, q] = zero32
        for e in range(p_ptr[i], p_ptr[i + 1]):
            d[e, q] = zero32
    for r in range(k.n_post):
        x_post[post_list[r], q] = zero32


@jit.inline
def _finish_lanes(k: Chunk, n_alive: int, n_prev: int, n_off: int, call: Call,
                  w: Work) -> int:
    """Every lane with a network moves on a step; a lane whose decision is over writes its
    network's outcome, steps, eligibility and noise position, and goes back to rest.
    Returns the lanes with a network left."""
    g, lanes, learning = call.graph, w.lanes, call.learning
    na, window, SIZE = g.ints[I_NA], g.ints[I_WINDOW], call.inputs.table.shape[0]
    at, t_of, alive, end, net, pos = lanes.at, lanes.t_of, lanes.alive, lanes.end, lanes.net, \
        lanes.pos
    steps, pos_b, learn = call.outputs.steps, call.inputs.noise_pos, learning.learn
    for q in range(k.nl):
        if not alive[q]:
            continue
        t_of[q] += 1
        at[q] = at[q] + na - SIZE if at[q] + na >= SIZE else at[q] + na
        if t_of[q] < end[q]:
            continue
        alive[q] = False
        n_alive -= 1
        b = net[q]
        _outcome(b, q, call, lanes)
        steps[b] = t_of[q]
        if learn:
            _store_eligibility(b, q, g, learning, lanes)
        pos_b[b] = (pos[q] + window) % SIZE
        _rest_lane(q, k, n_prev, n_off, g, w)
    return n_alive


@jit.njit(_nrt=False)
def _run_chunk(k: Chunk, tick: int, call: Call, w: Work) -> int:
    """The decisions of chunk ``k``'s networks, step by step over the lanes (see the module
    docstring); ``tick`` counts the steps of the call (returned, advanced). Every lane ends
    at rest: the next chunk starts clean.

    Compiled without numba's reference counting (``_nrt=False``): it allocates nothing and
    keeps no array beyond the call (they belong to the caller's ``call`` and ``w``). With
    counting, each step helper inlined here would count a reference to every array of the
    named tuples it takes, on every step (hundreds of atomic operations a step: several times
    the work of a step of a one-plate decision)."""
    g, inp = call.graph, call.inputs
    nxt, n_alive, n_prev, n_off = k.a0, 0, 0, 0
    w.lanes.alive[:] = False
    while True:
        nxt, n_alive = _fill_lanes(k, nxt, n_alive, call, w.lanes, w.lists)
        if n_alive == 0:
            break
        tick += 1
        left = _steps_left(k, call, w.lanes)
        n_d = _mark_dirty(k, tick, left, n_off, call, w)
        n_d = _deliver(k, tick, n_d, n_prev, g, w)
        if inp.explore:
            _draw_noise(k, g.ints[I_NA], inp.table, w.lanes)
        n_now, n_off = _update(k, n_d, call, w)
        _readout(k, g.ints, w.lanes)
        if call.learning.learn:
            _stdp(k, g, call.learning.trace, w)
        n_prev = _shift_spikes(k, n_prev, n_now, w)
        n_alive = _finish_lanes(k, n_alive, n_prev, n_off, call, w)
    return tick


@jit.njit
def decide_chunks(c0: int, c1: int, chunks: Chunks, call: Call, lanes: int) -> None:
    """Decisions of the networks of chunks c0..c1-1 on ``lanes`` lanes (see the module
    docstring)."""
    w = _work(call, lanes)
    tick = 0
    for c in range(c0, c1):
        tick = _run_chunk(_chunk(c, chunks, call, w, lanes), tick, call, w)


@jit.njit
def _check_shapes(call: Call) -> None:
    """Every per-network array holds B = len(state) rows (the kernels index them by
    network)."""
    inp, learning, out = call.inputs, call.learning, call.outputs
    B = inp.state.shape[0]
    if inp.visits.shape[0] != B or inp.noise_pos.shape[0] != B:
        raise ValueError("visits / noise_pos do not hold one row per network")
    for w in inp.weights:
        if w.shape[0] != B:
            raise ValueError("a plastic weight does not hold one row per network")
    if learning.learn and learning.elig.shape[0] != B:
        raise ValueError("the eligibility does not hold one row per network")
    if out.record and out.raster.shape[0] != B:
        raise ValueError("the raster does not hold one row per network")
    if out.action.shape[0] != B or out.steps.shape[0] != B or out.silent.shape[0] != B \
            or out.pm_spikes.shape[0] != B:
        raise ValueError("an output does not hold one row per network")


@jit.njit
def _settle_first(settle: bool, rule: Rule, call: Call) -> int:
    """The TD settlement of the rule's pending rewards with the call's states as their next
    states (when ``settle``); the number of rows with a ``last_state`` out of range (then
    nothing else happens)."""
    if not settle:
        return 0
    return _settle_release(rule.has_pending.copy(), call.inputs.state, True, rule,
                          call.learning.elig, call.inputs.weights)


@jit.njit
def _named(graph: Graph, inputs: Inputs, learning: Learning, outputs: Outputs) -> Call:
    """The kernels' arguments (plain tuples of their fields, or the named tuples) as a
    :class:`Call`."""
    return Call(Graph(*graph), Inputs(*inputs), Learning(*learning), Outputs(*outputs))


@jit.njit
def decide(settle: bool, rule: Rule, graph: Graph, inputs: Inputs, learning: Learning,
           outputs: Outputs, lanes: int) -> int:
    """Every network's decision, on this thread, the networks of each state on ``lanes``
    lanes; first, when ``settle``, the TD settlement of ``rule`` (a
    :class:`~.numba_kernels.Rule`, see :func:`_settle_first`). ``graph``, ``inputs``,
    ``learning``, ``outputs``: a :class:`~.numba_kernels.Graph`, :class:`Inputs`,
    :class:`Learning`, :class:`Outputs` (each as the plain tuple of its fields: see
    :mod:`.numba_kernels`). Returns the rows :func:`_settle_first` could not settle (no
    decision is made then)."""
    call = _named(graph, inputs, learning, outputs)
    _check_shapes(call)
    bad = _settle_first(settle, Rule(*rule), call)
    if bad:
        return bad
    chunks = lane_chunks(call.inputs.state, call.graph.reach.shape[0], 1)
    decide_chunks(0, chunks.starts.shape[0] - 1, chunks, call,
                  min(lanes, call.inputs.state.shape[0]))
    return 0


@jit.njit(parallel=True)
def decide_parallel(n_parts: int, settle: bool, rule: Rule, graph: Graph, inputs: Inputs,
                    learning: Learning, outputs: Outputs, lanes: int) -> int:
    """:func:`decide` over numba's threads: ``n_parts`` contiguous parts of the batch (see
    :func:`lane_chunks`), one work item each (the settlement runs first, on one thread).

    The threaded loop names its arguments inside: numba hands it no named tuple made
    elsewhere, nor a tuple inside a tuple (so the inputs cross it field by field)."""
    call = _named(graph, inputs, learning, outputs)
    _check_shapes(call)
    bad = _settle_first(settle, Rule(*rule), call)
    if bad:
        return bad
    order, starts, parts = lane_chunks(call.inputs.state, call.graph.reach.shape[0], n_parts)
    L = min(lanes, call.inputs.state.shape[0])
    state, visits, noise_pos, table, weights, current, explore, std, half = inputs
    for k in jit.prange(parts.shape[0] - 1):
        flat = Inputs(state, visits, noise_pos, table, weights, current, explore, std, half)
        decide_chunks(parts[k], parts[k + 1], Chunks(order, starts, parts),
                      _named(graph, flat, learning, outputs), L)
    return 0
