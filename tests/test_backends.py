"""Every BDM-SNN backend against the reference: the same decisions, spikes, visits, noise
positions, traces, weights and critic; closed-loop runs with learning give the same
trajectories; the choice of backend and its errors."""

import logging
import warnings

import numpy as np
import pytest
import torch
from conftest import drive

from snnctl.controllers.bdm_snn import BDMSNNController
from snnctl.envs import BallOnPlateVectorEnv
from snnctl.snn import BDMSNN, BDMSNNConfig, make_rule
from snnctl.snn.backends import numba as numba_backend
from snnctl.snn.backends import registered
from snnctl.snn.noise import NOISE_TABLE_SIZE

FAST = [b for b in registered() if b not in ("auto", "reference")]
"""Every registered backend but the reference (the one they are all tested against)."""
SIZES = [(9, 2), (10, 2), (20, 3), (63, 7)]
RULES = [{}, {"rule": "braincog"}, {"readout": "count"}, {"baseline": "state"},
         {"baseline": "none", "explore_std": 0.0}, {"v_rest": 0.2, "v_floor": -0.5},
         {"feedback_steps": 3}]
FLOAT_TOL = 1e-6
"""Traces, weights and critic: allclose (the backends are bit-identical today)."""


def _cfg_id(cfg):
    """A test id for a config override dict."""
    return ",".join(f"{k}={v}" for k, v in cfg.items()) or "default"


def _nets(backend, ns, na, B, **cfg):
    out = []
    for name in ("reference", backend):
        net = BDMSNN(BDMSNNConfig(backend=name, **cfg), ns, na, batch=B,
                     seeds=range(100, 100 + B))
        out.append((net, make_rule(net)))
    return out


def _assert_same(ref, fast):
    (rn, rr), (fn, fr) = ref, fast
    assert torch.equal(rn.visits, fn.visits) and torch.equal(rn.noise_pos, fn.noise_pos)
    for name in rn.plastic:
        assert torch.allclose(rn.plastic[name].weight, fn.plastic[name].weight, rtol=0,
                              atol=FLOAT_TOL)
    for buf in ("elig", "dopamine", "baseline", "pending_reward"):
        assert torch.allclose(getattr(rr, buf), getattr(fr, buf), rtol=0, atol=FLOAT_TOL), buf
    for buf in ("has_pending", "last_state", "last_action", "has_decision"):
        assert torch.equal(getattr(rr, buf), getattr(fr, buf)), buf


def _decide_and_learn(pairs, ns, B, n, seed):
    g = np.random.default_rng(seed)
    for i in range(n):
        st = torch.as_tensor(g.integers(0, ns, B))
        # Every other decision unrecorded: a backend may then leave out the neurons that can
        # no longer change what the decision reports (and must report the same).
        record = i % 2 == 0
        outs = [net(st, record=record) for net, _ in pairs]
        a, b = outs
        for f in ("action", "steps", "silent", "pm_spikes") + (("raster",) if record else ()):
            assert torch.equal(getattr(a, f), getattr(b, f)), f
        r = g.normal(size=B)
        mask, term = g.random(B) < 0.9, g.random(B) < 0.05
        for _, rule in pairs:
            rule.reward(r, mask, term)
        _assert_same(*pairs)


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("ns,na", SIZES)
@pytest.mark.parametrize("cfg", RULES, ids=_cfg_id)
def test_decisions_and_learning_equal_the_reference(backend, ns, na, cfg):
    pairs = _nets(backend, ns, na, 3, **cfg)
    _decide_and_learn(pairs, ns, 3, 60, seed=ns * 10 + na)


@pytest.mark.parametrize("ns,na", [(9, 2), (20, 3)])
@pytest.mark.parametrize("cfg", RULES, ids=_cfg_id)
def test_many_networks_in_one_state_side_by_side_equal_the_reference(ns, na, cfg, monkeypatch):
    """The numba kernel runs the networks of one state side by side on lanes, each at its
    own step, a finished lane taking the state's next network: with 8 lanes and ~40 networks
    per state (states drawn from three), every lane is refilled several times, next to lanes
    at other steps."""
    monkeypatch.setattr(numba_backend, "LANES", 8)
    B = 120
    pairs = _nets("numba", ns, na, B, **cfg)
    _decide_and_learn(pairs, 3, B, 10, seed=ns + na)


@pytest.mark.parametrize("backend", FAST)
def test_parallel_kernel_equals_one_thread(backend):
    B = numba_backend.PARALLEL_MIN_BATCH + 88
    threads = torch.get_num_threads()
    results = []
    for n_threads in (1, 2):
        torch.set_num_threads(n_threads)
        try:
            net = BDMSNN(BDMSNNConfig(backend=backend), 9, 2, batch=B, seeds=range(B))
            rule = make_rule(net)
            g = np.random.default_rng(3)
            acts = []
            for _ in range(5):
                acts.append(net(torch.as_tensor(g.integers(0, 9, B))).action)
                rule.reward(g.normal(size=B))
            results.append((torch.stack(acts), rule.elig.clone(),
                            net.plastic["DLPFC_StrD1"].weight.clone()))
        finally:
            torch.set_num_threads(threads)
    for x, y in zip(*results):
        assert torch.equal(x, y)


def _closed_loop(backend, plates, steps, **cfg):
    env = BallOnPlateVectorEnv(num_envs=plates, init_pos_min_m=0.05)
    ctl = BDMSNNController(env.params, env.decision, BDMSNNConfig(backend=backend, **cfg),
                           seed=5)
    ctl.reset(plates)
    obs, _ = env.reset(seed=11)
    _, acts = drive(ctl, env, obs, steps)
    return acts, env.batch.state.pos_m.copy(), ctl


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("cfg", [{}, {"state_space": 10}, {"rule": "braincog"},
                                 {"readout": "count"},
                                 {"baseline": "state", "tau_elig_steps": 10.0}],
                         ids=["default", "10-states", "braincog", "count", "state-baseline"])
def test_closed_loop_runs_with_learning_give_identical_trajectories(backend, cfg):
    """2000 steps of two plates, learning on: the same actions, plate states and weights."""
    ref_acts, ref_pos, ref = _closed_loop("reference", 2, 2000, **cfg)
    acts, pos, fast = _closed_loop(backend, 2, 2000, **cfg)
    assert np.array_equal(ref_acts, acts) and np.array_equal(ref_pos, pos)
    _assert_same((ref.network, ref.rule), (fast.network, fast.rule))


@pytest.mark.parametrize("backend", ["reference"] + FAST)
def test_one_decision_contract_whatever_the_backend(backend):
    net = BDMSNN(BDMSNNConfig(backend=backend), 9, 2, batch=4)
    out = net(torch.tensor([0, 3, 4, 8]))
    assert out.raster is None
    for f, dtype in (("action", torch.int64), ("steps", torch.int64), ("silent", torch.bool),
                     ("state", torch.int64), ("pm_spikes", torch.int64)):
        assert getattr(out, f).dtype == dtype and getattr(out, f).shape[0] == 4
    rec = net(torch.tensor([0, 3, 4, 8]), record=True)
    T = int(rec.steps.max())
    assert rec.raster.dtype == torch.bool and rec.raster.shape == (T, 4, net.n_neurons)
    for b in range(4):                        # nothing after a network's own decision
        assert not rec.raster[int(rec.steps[b]):, b].any()
    pm = net.population(rec.raster, "PM").sum(0)
    assert torch.equal(pm, rec.pm_spikes)
    assert net.backend.name == backend


@pytest.mark.parametrize("backend", FAST)
def test_noise_positions_wrap_around_the_table(backend):
    pairs = _nets(backend, 9, 2, 4)
    for net, _ in pairs:
        net.noise_pos.copy_(torch.tensor([NOISE_TABLE_SIZE - 3, NOISE_TABLE_SIZE - 50, -7,
                                          -NOISE_TABLE_SIZE - 2]))
    _decide_and_learn(pairs, 9, 4, 5, seed=1)
    assert torch.all((pairs[1][0].noise_pos >= 0) & (pairs[1][0].noise_pos < NOISE_TABLE_SIZE))


def test_an_unknown_backend_names_the_registered_ones():
    with pytest.raises(ValueError, match="registered.*numba.*reference"):
        BDMSNNConfig(backend="cuda-graphs")


def test_numba_for_a_network_it_cannot_run_says_why_and_never_falls_back():
    with pytest.raises(ValueError, match="float32"):
        BDMSNN(BDMSNNConfig(backend="numba", dtype="float64"), 9, 2)
    net = BDMSNN(BDMSNNConfig(backend="numba"), 9, 2)
    with pytest.raises(ValueError, match="float32"):
        net.double()


def test_auto_picks_numba_and_says_so_and_logs_a_fallback(caplog):
    with caplog.at_level(logging.INFO, logger="snnctl"):
        assert BDMSNN(BDMSNNConfig(), 9, 2).backend.name == "numba"
        caplog.clear()
        net = BDMSNN(BDMSNNConfig(dtype="float64"), 9, 2)
    assert net.backend.name == "reference"
    assert any("reference" in r.message and "float32" in r.message for r in caplog.records)


def test_deprecated_fast_path_and_compiled_map_to_a_backend_with_a_warning():
    with pytest.warns(DeprecationWarning, match="deprecated"):
        cfg = BDMSNNConfig(fast_path=False)
    assert cfg.backend == "reference" and cfg.fast_path is None
    with pytest.warns(DeprecationWarning):
        cfg = BDMSNNConfig(fast_path=True, compiled=True)
    assert cfg.backend == "auto"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        BDMSNNConfig(backend="numba")                  # no warning without the old fields


@pytest.mark.parametrize("backend", FAST)
def test_a_rule_of_another_batch_is_an_error_not_a_crash(backend):
    net = BDMSNN(BDMSNNConfig(backend=backend), 9, 2, batch=2)
    rule = make_rule(net)
    net.resize(3)
    with pytest.raises(ValueError, match="eligibility|rule"):
        net(torch.tensor([1, 2, 3]))
    rule.resize(3)
    net(torch.tensor([1, 2, 3]))
    rule.reward(np.ones(3))
    with pytest.raises(ValueError, match="shape"):
        rule.reward(np.ones(2))


@pytest.mark.parametrize("backend", ["reference"] + FAST)
def test_a_corrupted_last_state_is_reported(backend):
    net = BDMSNN(BDMSNNConfig(backend=backend), 9, 2, batch=2)
    rule = make_rule(net)
    net(torch.tensor([1, 2]))
    rule.reward(np.ones(2))
    rule.last_state.fill_(42)
    with pytest.raises(ValueError, match="last_state"):
        net(torch.tensor([1, 2]))


@pytest.mark.parametrize("backend", FAST)
def test_moved_storage_is_followed(backend):
    """A tensor whose storage moved (share_memory_) is viewed anew: the decision writes
    into the tensor the network holds."""
    pairs = _nets(backend, 9, 2, 2)
    _decide_and_learn(pairs, 9, 2, 3, seed=2)
    for net, rule in pairs:
        net.visits.share_memory_()
        rule.elig.share_memory_()
        net.plastic["DLPFC_StrD1"].weight.share_memory_()
    _decide_and_learn(pairs, 9, 2, 3, seed=3)
