"""The compiled kernel (``snnctl/snn/_kernel.c``): built and cached, the NumPy code's numbers bit
for bit (decisions, weights, eligibility, critic, dopamine, visits, noise positions), the same
on any number of threads, bad input rejected before anything changes, and a missing or broken
compiler falling back to NumPy with the reason."""

import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from snnctl.controllers.snn import BDMSNNController
from snnctl.envs import BallOnPlateVectorEnv
from snnctl.snn import BDMSNN, BDMSNNConfig, ckernel, make_rule

from conftest import drive

needs_cc = pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None,
                              reason="no C compiler on this machine")


@needs_cc
def test_library_builds_loads_and_is_cached():
    lib = ckernel.library()
    assert lib is not None, ckernel.load_error()
    assert ckernel.load_error() is None
    built = list(ckernel.cache_dir().glob("bdm_kernel_*.so"))
    assert any(os.path.samefile(lib._name, p) for p in built)


def _closed_loop(cfg_kw, plates, steps, compiled, seed=5):
    """Actions of every step and the final controller state of a learning run on the vector
    env (60-step episodes: terminations and truncations on the way)."""
    env = BallOnPlateVectorEnv(num_envs=plates, max_episode_steps=60, init_pos_min_m=0.05)
    ctl = BDMSNNController(env.params, env.decision,
                           BDMSNNConfig(compiled=compiled, **cfg_kw), seed=seed)
    ctl.reset(plates)
    obs, _ = env.reset(seed=seed)
    _, actions = drive(ctl, env, obs, steps)
    state = {**{f"net.{k}": v for k, v in ctl.network.state_dict().items()},
             **{f"rule.{k}": v for k, v in ctl.rule.state_dict().items()}}
    return actions, state, ctl


def _assert_same_run(a, b):
    (acts_a, st_a, _), (acts_b, st_b, _) = a, b
    assert np.array_equal(acts_a, acts_b)
    assert st_a.keys() == st_b.keys()
    differ = [k for k in st_a if not torch.equal(st_a[k], st_b[k])]
    assert not differ, f"state differs in {differ}"


@needs_cc
@pytest.mark.parametrize("cfg_kw", [
    {},
    {"baseline": "state"},
    {"baseline": "none"},
    {"rule": "braincog"},
    {"leak_rate_per_step": 0.0, "threshold": 0.5, "v_floor": -math.inf},   # reference IF
    {"v_rest": 0.05, "v_reset": 0.02},
    {"explore_std": 0.0},
    {"state_space": 10},
    {"learn": False},
])
@pytest.mark.parametrize("plates", [1, 37])
def test_compiled_equals_numpy_bit_for_bit(cfg_kw, plates):
    compiled = _closed_loop(cfg_kw, plates, 150, True)
    assert compiled[2].network._kernel().cspec is not None      # the compiled kernel ran
    numpy_run = _closed_loop(cfg_kw, plates, 150, False)
    assert numpy_run[2].network._kernel().cspec is None
    _assert_same_run(compiled, numpy_run)


@needs_cc
def test_compiled_threads_equal_one_thread_and_numpy():
    plates = ckernel.THREAD_MIN_BATCH // 2 + 50          # 2 networks per plate: threaded
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        two = _closed_loop({}, plates, 12, True)
        torch.set_num_threads(1)
        one = _closed_loop({}, plates, 12, True)
    finally:
        torch.set_num_threads(threads)
    _assert_same_run(two, one)
    _assert_same_run(one, _closed_loop({}, plates, 12, False))


@needs_cc
@pytest.mark.parametrize("B", [2, ckernel.THREAD_MIN_BATCH + 4])
def test_compiled_rejects_a_bad_state_before_changing_anything(B):
    net = BDMSNN(BDMSNNConfig(), 9, 2, batch=B)
    make_rule(net)
    net(torch.zeros(B, dtype=torch.int64))
    visits, pos = net.visits.clone(), net.noise_pos.clone()
    bad = torch.zeros(B, dtype=torch.int64)
    bad[-1] = 9
    with pytest.raises(ValueError, match=r"state values must be in \[0, 9\)"):
        net(bad)
    with pytest.raises(ValueError, match=r"state must have shape"):
        net(torch.zeros(B + 1, dtype=torch.int64))
    assert torch.equal(net.visits, visits) and torch.equal(net.noise_pos, pos)


@needs_cc
def test_compiled_rule_rejects_a_wrong_reward_shape():
    net = BDMSNN(BDMSNNConfig(), 9, 2, batch=4)
    rule = make_rule(net)
    net(torch.zeros(4, dtype=torch.int64))
    with pytest.raises(ValueError, match="reward must have shape"):
        rule.reward(np.zeros(3))
    with pytest.raises(ValueError, match="mask must have shape"):
        rule.reward(np.zeros(4), np.ones(5, dtype=bool))


@pytest.mark.parametrize("cc", ["/nonexistent/cc", "false"])
def test_without_a_working_compiler_the_numpy_kernel_runs_and_says_why(tmp_path, cc):
    code = (
        "import numpy as np\n"
        "from snnctl.snn import ckernel, BDMSNNConfig\n"
        "from snnctl.controllers.snn import BDMSNNController\n"
        "from snnctl.envs import BallOnPlateEnv\n"
        "env = BallOnPlateEnv()\n"
        "ctl = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=0)\n"
        "ctl.reset(1)\n"
        "a = ctl.predict(np.array([0.05, -0.06, 0.0, 0.0]))\n"
        "ctl.observe(np.array([[0.5, -0.5]]), {'t_s': np.array([0.02])}, np.array([False]))\n"
        "assert ctl.network._kernel().cspec is None and a.shape == (1, 2)\n"
        "print('LIB', ckernel.library())\n"
        "print('WHY', ckernel.load_error())\n")
    env = dict(os.environ, CC=cc, SNNCTL_KERNEL_DIR=str(tmp_path / "cache"))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "LIB None" in proc.stdout
    why = {"/nonexistent/cc": "no C compiler ('/nonexistent/cc' not found)",
           "false": "failed (1)"}[cc]
    assert why in proc.stdout
    assert "compiled kernel unavailable, using NumPy" in proc.stderr
    assert not list((tmp_path / "cache").glob("*.so"))


def _net_rule(B, compiled=True, **cfg_kw):
    net = BDMSNN(BDMSNNConfig(**dict(dict(compiled=compiled), **cfg_kw)), 9, 2, batch=B,
                 seeds=range(B))
    return net, make_rule(net)


def _steps(net, rule, states, rewards):
    acts = []
    for st, r in zip(states, rewards):
        acts.append(net(st).action.clone())
        rule.reward(r)
    return torch.stack(acts)


@needs_cc
def test_moved_storage_is_followed_not_written_through_stale_addresses():
    """share_memory_() moves every buffer's storage but keeps the tensor objects: the cached
    addresses must be refreshed (a stale one would write freed memory)."""
    g = torch.Generator().manual_seed(3)
    states = [torch.randint(0, 9, (4,), generator=g) for _ in range(30)]
    rewards = [torch.randn(4, generator=g) for _ in range(30)]
    runs = []
    for compiled in (True, False):
        net, rule = _net_rule(4, compiled)
        a = _steps(net, rule, states[:10], rewards[:10])
        net.share_memory()
        rule.share_memory()
        b = _steps(net, rule, states[10:], rewards[10:])
        runs.append((torch.cat([a, b]), net.plastic["DLPFC_StrD1"].weight.clone(),
                     rule.elig.clone(), rule.baseline.clone()))
    for x, y in zip(*runs):
        assert torch.equal(x, y)


@needs_cc
def test_a_network_resized_without_its_rule_is_an_error_not_a_crash():
    net, rule = _net_rule(2)
    net(torch.zeros(2, dtype=torch.int64))
    net.resize(3)
    with pytest.raises(ValueError, match=r"rule.resize\(3\)"):
        net(torch.zeros(3, dtype=torch.int64))


@needs_cc
def test_a_mask_of_the_wrong_shape_is_rejected_by_every_baseline():
    for baseline in ("td", "state", "none"):
        net, rule = _net_rule(2, baseline=baseline)
        net(torch.zeros(2, dtype=torch.int64))
        with pytest.raises((ValueError, RuntimeError), match="shape|size"):
            rule.reward(np.ones(2), np.ones((3, 2), dtype=bool))


@needs_cc
def test_negative_noise_positions_wrap_as_in_the_reference():
    """(Only a corrupted checkpoint or a direct write holds one.)"""
    g = torch.Generator().manual_seed(4)
    states = [torch.randint(0, 9, (3,), generator=g) for _ in range(5)]
    rewards = [torch.randn(3, generator=g) for _ in range(5)]
    runs = []
    for kw in (dict(compiled=True), dict(compiled=False), dict(fast_path=False)):
        net, rule = _net_rule(3, **kw)
        net.noise_pos.copy_(torch.tensor([-3_000_000, -1, -41]))
        runs.append((_steps(net, rule, states, rewards), net.noise_pos.clone(),
                     net.plastic["DLPFC_StrD1"].weight.clone()))
    for x, y in zip(*runs[:2]):
        assert torch.equal(x, y)
    (acts, pos, w), (ref_acts, ref_pos, ref_w) = runs[0], runs[2]
    assert torch.equal(acts, ref_acts) and torch.equal(pos, ref_pos)
    assert torch.allclose(w, ref_w, rtol=0, atol=1e-5)


@needs_cc
def test_a_corrupted_last_state_is_reported():
    net, rule = _net_rule(2)
    net(torch.zeros(2, dtype=torch.int64))
    rule.reward(np.ones(2))                   # pending until the next decision
    rule.last_state.fill_(99)
    with pytest.raises(ValueError, match=r"last_state holds values outside \[0, 9\)"):
        net(torch.zeros(2, dtype=torch.int64))


@pytest.mark.parametrize("compiled", [False, True])
def test_float_states_settle_the_pending_reward_as_integer_states_do(compiled):
    if compiled and ckernel.library() is None:
        pytest.skip("no compiled kernel")
    results = []
    for as_float in (False, True):
        net, rule = _net_rule(2, compiled)
        for st in ([1, 7], [2, 6], [3, 5]):
            t = torch.tensor(st, dtype=torch.float64 if as_float else torch.int64)
            net(t)
            rule.reward(np.array([1.0, -1.0]))
        results.append((rule.baseline.clone(), net.plastic["DLPFC_StrD1"].weight.clone()))
    assert torch.equal(results[0][0], results[1][0]) and results[0][0].abs().sum() > 0
    assert torch.equal(results[0][1], results[1][1])
