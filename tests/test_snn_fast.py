"""The BDM-SNN's NumPy/torch fast kernel against the step-by-step reference path.

The kernel (``snnctl.snn.bdm._Kernel``) simulates only the sub-network that can matter for
the current state; every decision (action, steps, silent flag), every spike of every step a
network ran, the spikes the learning rule reads, the visits and noise positions must equal
the reference path (``fast_path=False``); weights and eligibility equal it up to float
rounding (summation order of the STDP sums)."""

import math

import numpy as np
import pytest
import torch

from snnctl.snn import BDMSNN, BDMSNNConfig, LIFParams, lif_step, make_rule
from snnctl.snn.bdm import (FAST_COMPACT_MIN_BATCH, FAST_TAIL_BATCH, NOISE_TABLE_SIZE,
                            _exact_sums)
from snnctl.snn.lif import LIFState, NumpyLIF, lif_step_, lif_step_split_

from conftest import assert_same_learning_state


def _randomise(net, rule, g, integral_visits=True):
    """Random plastic weights within their bounds, random visit counts, random eligibility."""
    for p in net.plastic.values():
        p.weight.copy_(p.w_min + (p.w_max - p.w_min) * torch.rand(p.weight.shape, generator=g))
    vis = torch.randint(0, 200, net.visits.shape, generator=g).to(net.dtype)
    if not integral_visits:
        vis = vis + 0.5
    net.visits.copy_(vis)
    rule.elig.copy_(0.1 * torch.randn(rule.elig.shape, generator=g))


def _pair(cfg_kw, B, n, seed, integral_visits=True, compiled=False):
    """The same random decisions and rewards through the kernel (NumPy, or ``compiled``) and
    the reference path."""
    runs = []
    for fast in (True, False):
        cfg = BDMSNNConfig(fast_path=fast, compiled=compiled, **cfg_kw)
        net = BDMSNN(cfg, cfg.state_space, 2, batch=B, seeds=range(seed, seed + B))
        rule = make_rule(net)
        g = torch.Generator().manual_seed(seed)
        _randomise(net, rule, g, integral_visits)
        outs = []
        for _ in range(n):
            st = torch.randint(0, net.ns, (B,), generator=g)
            r = torch.randn(B, generator=g, dtype=net.dtype)
            out = net(st)
            outs.append((out, out.raster.clone(),
                         None if out.post is None else out.post.clone()))
            rule.reward(r)
        runs.append((net, rule, outs))
    return runs


def _check(runs, expect_kernel=True):
    (fnet, frule, fouts), (rnet, rrule, routs) = runs
    assert (fnet._kernel() is not None) == expect_kernel
    for (f, fr, fpost), (r, rr, _) in zip(fouts, routs):
        assert torch.equal(f.action, r.action) and torch.equal(f.steps, r.steps)
        assert torch.equal(f.silent, r.silent) and torch.equal(f.state, r.state)
        assert fr.shape == rr.shape
        valid = (torch.arange(fr.shape[0])[:, None] < f.steps[None, :])[..., None]
        assert torch.equal(fr * valid, rr * valid)                 # every step a network ran
        if expect_kernel:
            assert fpost is not None
            # The spikes the rule read: the input state's D1 and D2 neurons of each action.
            sl1, sl2 = fnet.slices["StrD1"], fnet.slices["StrD2"]
            na = fnet.na
            cols = torch.stack([torch.cat([sl1.start + s * na + torch.arange(na),
                                           sl2.start + s * na + torch.arange(na)])
                                for s in f.state.tolist()])            # (B, 2 na)
            want = torch.gather(rr, 2, cols[None].expand(rr.shape[0], -1, -1)) > 0
            got = fpost.to_dense() if fpost.is_sparse else fpost
            compiled = fnet._kernel().cspec is not None
            assert fpost.is_sparse == (not compiled
                                       and f.steps.shape[0] >= FAST_COMPACT_MIN_BATCH)
            assert torch.equal(got & valid, want & valid)
    assert_same_learning_state((fnet, frule), (rnet, rrule), tol=1e-5)


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("B, n, seed", [(1, 60, 1), (2, 150, 2), (3, 100, 3), (7, 60, 4)])
def test_kernel_equals_reference_small_batches(B, n, seed, compiled):
    _check(_pair({}, B, n, seed, compiled=compiled), expect_kernel=B >= 2)


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("B, n, seed", [
    (FAST_COMPACT_MIN_BATCH, 12, 5),               # torch steps, NumPy tail at once
    (3 * FAST_TAIL_BATCH, 8, 6),                    # torch steps with compaction, then NumPy
])
def test_kernel_equals_reference_large_batches(B, n, seed, compiled):
    _check(_pair({}, B, n, seed, compiled=compiled))


@pytest.mark.parametrize("cfg_kw", [
    {"rule": "braincog"},
    {"feedback_steps": 0},
    {"feedback_steps": 3, "max_steps": 12},          # efference copy reaches GPi: lumped
    {"max_steps": 6},                                # many silent networks
    {"leak_rate_per_step": 0.0, "threshold": 0.5, "v_floor": -math.inf},   # reference IF
    {"threshold": 0.1, "w_d1_init": 0.12, "w_min": 0.05, "w_d2_init": 0.05},
    {"v_rest": 0.05, "v_reset": 0.02},
    {"explore_std": 0.0},
    {"state_space": 10},
    {"w_gpe_stn": 0.3, "w_stn_gpi": 0.35, "w_d1_gpi": 1.7},   # other inexact sums
])
@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("B", [2, FAST_COMPACT_MIN_BATCH + 3])
def test_kernel_equals_reference_configs(cfg_kw, B, compiled):
    _check(_pair(cfg_kw, B, 25 if B < 10 else 6, 7, compiled=compiled))


@pytest.mark.parametrize("compiled", [False, True])
def test_non_integral_visits_take_the_direct_std(compiled):
    # (the compiled kernel hands such counts to the NumPy kernel)
    _check(_pair({}, 3, 40, 8, integral_visits=False, compiled=compiled))


def test_paths_without_the_kernel_still_equal_the_reference():
    for cfg_kw in ({"dtype": "float64"}, {"readout": "count"}):
        _check(_pair(cfg_kw, 3, 20, 9), expect_kernel=False)


def test_kernel_structure():
    net = BDMSNN(BDMSNNConfig(), 9, 2, batch=2)
    k = net._kernel()
    assert k is not None and k.reason == ""
    # 4 striatal columns per action, DLPFC, one STN column (its two neurons are alike), GPe,
    # GPi, Th, PM per action, and one pattern column for the STN's order-dependent sum.
    assert k.M == 4 * 2 + 1 + 1 + 4 * 2 and k.Mx == k.M + 1 and len(k.groups) == 1
    # Every neuron maps to a column or to "never fires" (the other DLPFC neurons).
    assert k.expand.shape == (9, net.n_neurons)
    assert (k.expand[3] == k.Mx).sum() == 8
    one = BDMSNN(BDMSNNConfig(), 9, 2, batch=1)
    assert one._kernel() is None


def test_exact_sums():
    assert _exact_sums([-2.0, 0.5, 0.5, -1.0] + [-2.0] * 9, 24)
    f = float(np.float32(0.2))
    assert not _exact_sums([1.5, -f, -f], 24)
    assert _exact_sums([0.25, -0.125, 1.5, 2.0], 24)    # one grid (1/8), small total
    assert not _exact_sums([f, f], 24)   # exact in fact, but the check is only sufficient
    assert _exact_sums([], 24)


@pytest.mark.parametrize("params", [
    LIFParams(threshold=1.0, v_floor=0.0, leak_rate_per_step=0.05),
    LIFParams.integrate_and_fire(),
    LIFParams(threshold=0.1, v_rest=0.03, v_reset=0.01, v_floor=-0.5, leak_rate_per_step=0.2),
])
def test_numpy_and_split_lif_equal_torch(params):
    g = torch.Generator().manual_seed(0)
    for shape in ((2, 20), (3, 7), (4096, 20)):
        v = torch.rand(shape, generator=g) * 1.5 - 0.2
        cur = torch.randn(shape, generator=g)
        ref, spk = lif_step(LIFState(v.clone()), cur, params)
        vn = v.numpy().copy()
        out = np.empty(shape, dtype=bool)
        NumpyLIF(params).step(vn, cur.numpy(), out, np.empty(shape, np.float32),
                              np.empty(shape, np.float64))
        assert np.array_equal(vn, ref.v.numpy()) and np.array_equal(out, spk.numpy())
        vs = v.clone()
        out2 = np.empty(shape, dtype=bool)
        sf = torch.empty(shape)
        lif_step_split_(vs, cur, params, out2, sf, torch.empty(shape))
        assert torch.equal(vs, ref.v) and np.array_equal(out2, spk.numpy())
        assert torch.equal(sf, spk.float())
        vi = v.clone()
        assert torch.equal(lif_step_(vi, cur, params, torch.empty(shape, dtype=torch.bool)), spk)


def test_decision_raster_is_built_on_demand():
    net = BDMSNN(BDMSNNConfig(compiled=False), 9, 2, batch=3)   # (runs the batch's steps)
    ref = BDMSNN(BDMSNNConfig(fast_path=False), 9, 2, batch=3)
    st = torch.tensor([0, 4, 8])
    a, b = net(st), ref(st)
    assert a.spikes.dtype == torch.bool and a.spikes.shape[2] < net.n_neurons
    assert a.raster.dtype == torch.float32 and torch.equal(a.raster, b.raster)
    assert torch.equal(a.raster_of([2, 0]), b.raster[:, [2, 0]])
    assert torch.equal(b.raster_of([1]), b.raster[:, [1]])


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("B", [3, FAST_COMPACT_MIN_BATCH])
def test_noise_window_wrapping_around_the_table(B, compiled):
    """Networks whose noise window wraps past the end of the shared table."""
    runs = []
    for fast in (True, False):
        net = BDMSNN(BDMSNNConfig(fast_path=fast, compiled=compiled), 9, 2, batch=B,
                     seeds=range(B))
        rule = make_rule(net)
        net.noise_pos.copy_(NOISE_TABLE_SIZE - 1 - torch.arange(B) * 7)
        g = torch.Generator().manual_seed(11)
        outs = []
        for _ in range(4):
            out = net(torch.randint(0, 9, (B,), generator=g))
            outs.append((out, out.raster.clone(), out.post))
            rule.reward(torch.randn(B, generator=g))
        runs.append((net, rule, outs))
    _check(runs)
