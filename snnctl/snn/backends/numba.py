"""The ``numba`` backend: the BDM-SNN's decisions and its rule's bookkeeping as compiled kernels.

CPU, float32. The networks of a call are grouped by input state and each state's networks
run side by side on ``LANES`` lanes (:mod:`.numba_lanes`); a lane whose decision is over takes
the state's next network, so no network waits for another. Batches of at least
``PARALLEL_MIN_BATCH`` networks are split into one contiguous part per thread
(``torch.get_num_threads()``; the networks are independent, so the split changes no number).
The kernels perform the reference's floating-point operations in the same order and
precision (the currents of :mod:`snnctl.snn.bdm`, the LIF step of :mod:`snnctl.snn.lif`, the
functions of :mod:`snnctl.snn.plasticity` compiled from the same Python source), so spikes,
decisions, visits, noise positions, traces, weights and critic equal the reference's.

What makes it fast: the bookkeeping of a step (which neurons to update, where spikes go) is
done once for all lanes and the arithmetic runs over rows of lanes; a neuron at rest with no
input in every lane is skipped (it stays at rest); synaptic input is propagated from the
neurons that spiked only (sparse rows of the connectivity); the STDP is evaluated for the
plastic synapses whose pre-synaptic neuron can spike in the state; and, unless the spikes are
recorded, a neuron is left out in a lane once its spikes can no longer reach a reported
neuron (PM, or a plastic synapse's post-synaptic neuron of the state) before that lane's
decision ends (``Graph.reach``). A rule with a TD critic has its pending rewards settled in
the same kernel call as the decision (``Traces.settle``). Kernels get NumPy views of the
network's tensors on every call and keep nothing between calls but the network's structure
(rebuilt whenever a fixed weight or the bias changes).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from snnctl.common import jit
from snnctl.snn import plasticity as pl
from snnctl.snn.backends.numba_kernels import (
    Graph,
    Rule,
    _release,
    _settle_release,
    reach_steps,
)
from snnctl.snn.backends.numba_lanes import Inputs, Learning, Outputs, decide, decide_parallel
from snnctl.snn.noise import noise_table
from snnctl.snn.structure import (
    INPUT_POPULATION,
    NOISE_POPULATION,
    READOUT_POPULATION,
    Decision,
    Traces,
)
from snnctl.snn.typed import buffers

if TYPE_CHECKING:
    from snnctl.snn.bdm import BDMSNN
    from snnctl.snn.rstdp import RSTDPRule

PARALLEL_MIN_BATCH = 512
"""From this many networks on, a decision runs on several threads."""
LANES = 64
"""Networks of one state a decision kernel runs side by side (:mod:`.numba_lanes`): each
finished network's lane takes the next network of that state, so a long decision does not
hold the others up."""

_ANNOUNCED: set[Callable[..., Any]] = set()
_EMPTY_F32_2D = np.zeros((0, 0), dtype=np.float32)
_EMPTY_BOOL_3D = np.zeros((1, 1, 1), dtype=np.bool_)
_EMPTY_I64 = np.zeros(0, dtype=np.int64)
_EMPTY_F32 = np.zeros(0, dtype=np.float32)
_NO_RULE = tuple(Rule(
    baseline=_EMPTY_F32_2D, pending_reward=_EMPTY_F32, pending_discount=_EMPTY_F32,
    has_pending=np.zeros(0, dtype=np.bool_), last_state=_EMPTY_I64, dopamine=_EMPTY_F32,
    proj=np.zeros((0, 2), dtype=np.int64), signs=_EMPTY_F32,
    bounds=np.zeros((0, 2), dtype=np.float32), td=_EMPTY_F32, release=_EMPTY_F32))
"""The kernels' ``rule`` tuple of a decision that settles nothing (the types of a rule's)."""


def unavailable(net: BDMSNN) -> str | None:
    """Why this backend cannot run ``net`` (None: it can)."""
    if jit.UNAVAILABLE is not None:
        return jit.UNAVAILABLE
    if net.dtype != torch.float32:
        return f"it runs float32 networks; this one is {net.dtype} (use backend=reference)"
    if net.bias.device.type != "cpu":
        return f"it runs on the CPU; this network is on {net.bias.device}"
    return None


def _graph(net: BDMSNN) -> Graph:
    """The network's structure (:class:`~.numba_kernels.Graph`)."""
    c = net.config
    N, na = net.n_neurons, net.na
    W = net.fixed_weights()
    pre, post = torch.nonzero(W, as_tuple=True)                 # row-major: by pre neuron
    f_ptr = np.zeros(N + 1, dtype=np.int64)
    np.cumsum(np.bincount(pre.numpy(), minlength=N), out=f_ptr[1:])
    rows: list[tuple[int, int, float, int, int, int]] = []
    for p, (name, proj) in enumerate(net.plastic.items()):
        gpre, gpost = net.synapses(name)
        off = net.synapse_offsets[name]
        for k, (i, j) in enumerate(zip(gpre.tolist(), gpost.tolist())):
            rows.append((i, j, float(proj.sign), p, k, off + k))
    rows.sort(key=lambda r: r[0])                               # stable: projection order
    cols = list(zip(*rows))
    p_ptr = np.zeros(N + 1, dtype=np.int64)
    np.cumsum(np.bincount(np.asarray(cols[0], dtype=np.int64), minlength=N), out=p_ptr[1:])
    posts = sorted(set(cols[1]))
    post_slot = np.full(N, -1, dtype=np.int64)
    post_slot[posts] = np.arange(len(posts))
    lif = net.lif_params
    has_floor = lif.v_floor != -math.inf
    skip = lif.v_rest == 0 and lif.threshold >= 0 and (not has_floor or lif.v_floor <= 0)
    always = (torch.nonzero(net.bias != 0).flatten().numpy() if skip
              else np.arange(N)).astype(np.int64)
    active = np.zeros(N, dtype=np.bool_)
    active[always] = True
    in0, noise0 = net.slices[INPUT_POPULATION].start, net.slices[NOISE_POPULATION].start
    pm0 = net.slices[READOUT_POPULATION].start
    p_post = np.asarray(cols[1], dtype=np.int64)
    f_post = post.numpy().astype(np.int64)
    # every synapse, fixed then plastic, by pre-synaptic neuron (only its targets matter here)
    pres = np.concatenate([pre.numpy().astype(np.int64), np.asarray(cols[0], dtype=np.int64)])
    a_ptr = np.zeros(N + 1, dtype=np.int64)
    np.cumsum(np.bincount(pres, minlength=N), out=a_ptr[1:])
    a_post = np.concatenate([f_post, p_post])[np.argsort(pres, kind="stable")]
    ints = np.array([net.ns, na, net.horizon, c.feedback_steps, c.readout == "count",
                     in0, noise0, pm0, has_floor, skip, len(posts),
                     net.noise_window], dtype=np.int64)            # (the I_* indices)
    reach, can = _call(reach_steps, ints, a_ptr, a_post, p_ptr, p_post, active)
    return Graph(
        bias=net.bias.to(torch.float64).numpy().copy(), f_ptr=f_ptr,
        f_post=f_post, f_w=W[pre, post].to(torch.float64).numpy(),
        p_ptr=p_ptr, p_post=p_post,
        p_sign=np.asarray(cols[2], dtype=np.float64),
        p_proj=np.asarray(cols[3], dtype=np.int64), p_k=np.asarray(cols[4], dtype=np.int64),
        p_e=np.asarray(cols[5], dtype=np.int64), post_slot=post_slot, always=always,
        reach=reach, can=can, ints=ints,
        lif=np.array([lif.decay, lif.gain, lif.v_rest, lif.threshold, lif.v_reset,
                      lif.v_floor if has_floor else 0.0], dtype=np.float32))



def _call(kernel: Callable[..., Any], *args: Any) -> Any:
    """``kernel(*args)``; its first call in this process is announced when it compiles."""
    if kernel in _ANNOUNCED:
        return kernel(*args)
    with jit.compiling("the BDM-SNN kernels", [kernel]):
        out = kernel(*args)
    _ANNOUNCED.add(kernel)
    return out


def _view(t: torch.Tensor, dtype: torch.dtype, what: str) -> np.ndarray:
    """A NumPy view of a contiguous CPU tensor of ``dtype`` (else an error naming it)."""
    if t.dtype != dtype or not t.is_contiguous() or t.device.type != "cpu":
        raise ValueError(f"{what} must be a contiguous CPU {dtype} tensor; got {t.dtype} "
                         f"{tuple(t.shape)} on {t.device}")
    return t.numpy()


def _rows(x: Any, dtype: type, n: int, what: str) -> np.ndarray:
    """A per-network input (a tensor or an array-like of n values) as a NumPy array."""
    a = x.numpy() if isinstance(x, torch.Tensor) and x.device.type == "cpu" else np.asarray(x)
    if a.dtype != dtype:
        a = a.astype(dtype)
    if a.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},); got {a.shape}")
    return a


class NumbaBackend:
    """Compiled kernels, CPU float32 (see the module docstring).

    NumPy views of the network's and the rule's tensors are cached by tensor identity and
    storage address (a replaced or moved tensor is viewed anew); the kernels check that every
    per-network array holds one row per network before they index it."""

    name = "numba"

    def __init__(self, net: BDMSNN):
        why = unavailable(net)
        if why is not None:
            raise ValueError(f"backend='numba' cannot run this network: {why}")
        self._key: tuple = ()
        self._graph: Graph | None = None
        self._graph_args: tuple = ()
        """The graph as the decision kernel takes it (the plain tuple of its fields)."""
        self._trace_key: tuple | None = None
        self._trace_arrays: tuple[np.ndarray, np.ndarray] = (np.zeros(5, np.float32),
                                                            np.ones(1, np.float32))
        self._table = noise_table(torch.float32, torch.device("cpu")).numpy()
        self._projs = [(name, p, p.n_synapses) for name, p in net.plastic.items()]
        self._signs = np.array([float(net.dopamine_sign[n]) for n in net.plastic],
                               dtype=np.float32)
        self._rule_ints = np.array([[net.synapse_offsets[n], p.n_synapses]
                                    for n, p in net.plastic.items()], dtype=np.int64)
        self._rule_key: tuple | None = None
        self._rule_consts: tuple[np.ndarray, ...] = ()
        self._views: dict[str, tuple[torch.Tensor, int, np.ndarray]] = {}

    def _np(self, t: torch.Tensor, dtype: torch.dtype, what: str) -> np.ndarray:
        """A NumPy view of tensor ``t`` (checked once per tensor and storage)."""
        c = self._views.get(what)
        if c is not None and c[0] is t and c[1] == t.data_ptr():
            return c[2]
        view = _view(t, dtype, what)
        self._views[what] = (t, t.data_ptr(), view)
        return view

    def prepare(self, net: BDMSNN) -> None:
        self._structure(net)

    def _structure(self, net: BDMSNN) -> None:
        key = net.weight_key()
        if self._graph is None or key != self._key:
            g = _graph(net)
            self._graph, self._key = g, key
            self._graph_args = tuple(g)

    def _weights(self) -> tuple[np.ndarray, ...]:
        return tuple([self._np(buffers(p)["weight"], torch.float32, name)
                      for name, p, _ in self._projs])

    # --- decisions ---------------------------------------------------------------------------
    def decide(self, net: BDMSNN, state: torch.Tensor, explore: bool,
               traces: Traces | None, record: bool) -> Decision:
        c = net.config
        self._structure(net)
        bufs = buffers(net)
        B = state.shape[0]
        T, na = net.horizon, net.na
        learn = traces is not None
        if traces is not None:
            elig = self._np(traces.eligibility, torch.float32, "eligibility")
            tp, powers = self._trace_consts(traces, T)
            carry = traces.params.carry
        else:
            elig, (tp, powers) = _EMPTY_F32_2D, self._trace_arrays
            carry = False
        raster = (np.zeros((B, T, net.n_neurons), dtype=np.bool_) if record
                  else _EMPTY_BOOL_3D)
        action, steps = np.empty((2, B), dtype=np.int64)      # (one allocation)
        silent = np.empty(B, dtype=np.bool_)
        pm = np.empty((B, na), dtype=np.int64)
        rule = traces.settle if traces is not None else None
        inputs = Inputs(state=state.numpy(),
                        visits=self._np(bufs["visits"], torch.float32, "visits"),
                        noise_pos=self._np(bufs["noise_pos"], torch.int64, "noise_pos"),
                        table=self._table, weights=self._weights(),
                        input_current=c.input_current, explore=explore and c.explore_std > 0,
                        explore_std=c.explore_std, half_visits=c.explore_half_visits)
        learning = Learning(learn=learn, elig=elig, trace=tp, carry=carry, powers=powers)
        outputs = Outputs(record=record, raster=raster, action=action, steps=steps,
                          silent=silent, pm_spikes=pm)
        # (the kernels take each named tuple as the plain tuple of its fields: faster dispatch)
        args = (rule is not None, _NO_RULE if rule is None else tuple(self._rule_arrays(rule)),
                self._graph_args, tuple(inputs), tuple(learning), tuple(outputs), LANES)
        threads = torch.get_num_threads() if B >= PARALLEL_MIN_BATCH else 1
        if threads > 1:
            jit.set_threads(threads)
            bad = _call(decide_parallel, threads, *args)
        else:
            bad = _call(decide, *args)
        if bad and rule is not None:
            self._check(bad, rule)
        rast = None
        if record:
            rast = torch.from_numpy(raster).transpose(0, 1)[:int(steps.max())]
        return Decision(action=torch.from_numpy(action), steps=torch.from_numpy(steps),
                        silent=torch.from_numpy(silent), state=state,
                        pm_spikes=torch.from_numpy(pm), raster=rast)

    def _trace_consts(self, traces: Traces, T: int) -> tuple[np.ndarray, np.ndarray]:
        key = (traces.params, T)
        if key != self._trace_key:
            p = traces.params
            self._trace_arrays = (
                np.array([p.pre_decay, p.post_decay, p.a_plus, p.a_minus, p.elig_decay],
                         dtype=np.float32),
                pl.decay_powers(p.elig_decay, T + 1, torch.float32).numpy())
            self._trace_key = key
        return self._trace_arrays

    # --- the rule's reward bookkeeping -------------------------------------------------------
    def _rule(self, rule: RSTDPRule) -> tuple[Rule, np.ndarray, tuple[np.ndarray, ...]]:
        """(rule, elig, ws): :meth:`_rule_arrays`, the rule's eligibility, the plastic
        weights."""
        return (self._rule_arrays(rule),
                self._np(buffers(rule)["elig"], torch.float32, "rule eligibility"),
                self._weights())

    def _rule_arrays(self, rule: RSTDPRule) -> Rule:
        """The rule's buffers (views) and constants as the kernels' :class:`Rule`."""
        k = rule.constants()
        bounds = tuple([(p.w_min, p.w_max) for _, p, _ in self._projs])
        if (k, bounds) != self._rule_key:
            self._rule_consts = (
                np.array(bounds, dtype=np.float32),
                np.array([k.one_minus_gamma, k.gamma, k.critic_rate], dtype=np.float32),
                np.array([k.learning_rate, k.dopamine_decay], dtype=np.float32))
            self._rule_key = (k, bounds)
        b = buffers(rule)
        return Rule(self._np(b["baseline"], torch.float32, "the critic (baseline)"),
                    self._np(b["pending_reward"], torch.float32, "pending_reward"),
                    self._np(b["pending_discount"], torch.float32, "pending_discount"),
                    self._np(b["has_pending"], torch.bool, "has_pending"),
                    self._np(b["last_state"], torch.int64, "last_state"),
                    self._np(b["dopamine"], torch.float32, "dopamine"),
                    self._rule_ints, self._signs, *self._rule_consts)

    @staticmethod
    def _check(bad: int, rule: RSTDPRule) -> None:
        if bad:
            ls = rule.last_state
            raise ValueError(f"last_state holds values outside [0, {rule.baseline.shape[1]}) "
                             f"in {bad} rows (min {int(ls.min())}, max {int(ls.max())}); those "
                             f"rows were not settled")

    def settle(self, rule: RSTDPRule, rows: Any, next_state: torch.Tensor | None) -> None:
        arrays, elig, ws = self._rule(rule)
        B = arrays.baseline.shape[0]
        r = np.array(_rows(rows, np.bool_, B, "rows"))
        nxt = _EMPTY_I64 if next_state is None else _rows(next_state, np.int64, B, "next state")
        bad = _call(_settle_release, r, nxt, next_state is not None, tuple(arrays), elig, ws)
        self._check(bad, rule)

    def stage_reward(self, rule: RSTDPRule, reward: Any, active: Any,
                     terminal: Any | None, discount: Any) -> None:
        # Holding a reward is three masked copies (NumPy on the rule's buffers: cheaper than
        # a kernel call for a few rows); the rows whose episode ended settle at once.
        b = buffers(rule)
        pend = self._np(b["pending_reward"], torch.float32, "pending_reward")
        has_pend = self._np(b["has_pending"], torch.bool, "has_pending")
        B = pend.shape[0]
        act = _rows(active, np.bool_, B, "the rows that learn")
        np.copyto(pend, _rows(reward, np.float32, B, "reward"), where=act)
        np.copyto(self._np(b["pending_discount"], torch.float32, "pending_discount"),
                  _rows(discount, np.float32, B, "discount"), where=act)
        has_pend |= act
        if terminal is not None:
            ended = _rows(terminal, np.bool_, B, "terminal") & has_pend
            if ended.any():
                self.settle(rule, ended, None)

    def release(self, rule: RSTDPRule, release: Any, rows: Any) -> None:
        arrays, elig, ws = self._rule(rule)
        B = arrays.dopamine.shape[0]
        _call(_release, _rows(rows, np.bool_, B, "rows"),
              _rows(release, np.float32, B, "release"), tuple(arrays), elig, ws)
