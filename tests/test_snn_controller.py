"""BDMSNNController: protocol, encoding/decoding, checkpoints, diagnostics, closed loop."""

import copy

import numpy as np
import pytest
from conftest import drive, restored

from snnctl.controllers.base import Controller
from snnctl.controllers.bdm_snn import BDMSNNController
from snnctl.envs import BallOnPlateEnv, BallOnPlateVectorEnv, DecisionParams, PlantParams
from snnctl.metrics import time_to_target_s
from snnctl.physics import decision as dp
from snnctl.snn import BDMSNNConfig


def _ctl(batch=1, seed=0, **cfg):
    c = BDMSNNController(PlantParams(), DecisionParams(), BDMSNNConfig(**cfg), seed=seed)
    c.reset(batch)
    return c


def test_implements_the_protocol_and_decodes_per_region():
    c = _ctl(batch=3)
    assert isinstance(c, Controller) and c.name == "bdm_snn"
    obs = np.array([[0.07, -0.02, 0.0, 0.0], [0.0, 0.0, 0.1, -0.1], [-0.09, 0.03, 0.2, 0.0]],
                   dtype=np.float32)
    a = c.predict(obs)
    assert a.shape == (3, 2) and np.all(np.abs(a) <= 1)
    state = c.states(obs)
    mags = np.abs(dp.decode_action(np.zeros_like(state), state, c.decision))
    assert np.allclose(np.abs(a), mags / c.plant.max_tilt_rad)
    c.observe(obs, np.ones((3, 2)), {"t_s": np.full(3, 0.02)}, np.zeros(3, bool))
    assert c.last_decision_steps().shape == (3, 2)
    assert np.all(c.last_decision_steps() >= 1)


def test_ten_state_variant_has_ten_dlpfc_neurons():
    c = _ctl(state_space=10)
    assert c.decision.state_space == 10 and c.network.ns == 10
    assert c.weights()["StrD1"].shape == (1, 2, 10, 2)


def test_diagnostics_shapes():
    c = _ctl(batch=2)
    c.predict(np.zeros((2, 4)))
    w = c.weights()
    assert set(w) == {"StrD1", "StrD2"} and w["StrD1"].shape == (2, 2, 9, 2)
    assert c.last_raster() == {}                        # not recorded by default
    c.record_raster = True
    c.observe(np.zeros((2, 4)), np.zeros((2, 2)), {"t_s": np.full(2, 0.02)}, np.zeros(2, bool))
    c.predict(np.zeros((2, 4)))
    r = c.last_raster()
    assert set(r) == {"DLPFC", "StrD1", "StrD2", "STN", "GPe", "GPi", "Th", "PM"}
    T = int(c.last_decision_steps()[0, 0])
    assert r["PM"].shape == (T, 2) and r["PM"].dtype == bool and r["StrD1"].shape == (T, 18)
    assert r["DLPFC"][:, 4].all()                        # the target state's neuron fires
    assert np.allclose(c.pm_rates()[0], r["PM"].sum(0) / T)


def test_learning_comes_from_the_reward_and_reset_steps_teach_nothing():
    c = _ctl()
    obs = np.array([[0.07, 0.07, 0.0, 0.0]])
    w0 = c.weights()["StrD1"].copy()
    c.predict(obs)
    c.observe(obs, np.array([[-1.0, -1.0]]), {"t_s": np.array([0.0])}, np.array([False]))
    c.predict(obs)                      # the TD error of a reward is settled at the next decision
    assert np.array_equal(c.weights()["StrD1"], w0)     # t_s = 0: an autoreset observation
    c.observe(obs, np.array([[-1.0, -1.0]]), {"t_s": np.array([0.02])}, np.array([False]))
    c.predict(obs)
    assert not np.array_equal(c.weights()["StrD1"], w0)


def test_save_load_mid_run_continues_bit_for_bit(tmp_path):
    env = BallOnPlateVectorEnv(num_envs=3, init_pos_min_m=0.05)
    c = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=7)
    c.reset(3)
    obs, _ = env.reset(seed=3)
    obs, _ = drive(c, env, obs, 40)
    copy_ = restored(c)
    env_copy = copy.deepcopy(env)
    _, acts_a = drive(c, env, obs, 40)
    _, acts_b = drive(copy_, env_copy, obs, 40)
    assert np.array_equal(acts_a, acts_b)
    for k in ("StrD1", "StrD2"):
        assert np.array_equal(c.weights()[k], copy_.weights()[k])
    assert copy_.config == c.config


def test_same_seed_same_run():
    runs = []
    for _ in range(2):
        env = BallOnPlateVectorEnv(num_envs=2, init_pos_min_m=0.05)
        c = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=1)
        c.reset(2)
        obs, _ = env.reset(seed=1)
        runs.append(drive(c, env, obs, 30)[1])
    assert np.array_equal(runs[0], runs[1])


def test_batch_change_makes_fresh_networks_and_wrong_batch_raises():
    c = _ctl(batch=2)
    with pytest.raises(ValueError, match="plates"):
        c.predict(np.zeros((3, 4)))
    c.reset(3)
    assert c.predict(np.zeros((3, 4))).shape == (3, 2)


def test_closed_loop_reaches_the_target():
    env = BallOnPlateEnv(init_pos_min_m=0.05)
    c = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=0)
    c.reset(1)
    obs, info = env.reset(seed=0)
    inside, t = [], []
    reached = None
    for k in range(5000):                # the run length; stops once the target is held
        if k % 50 == 0 and k and time_to_target_s(np.array(inside), np.array(t), 1.0, 50.0):
            reached = k
            break
        a = c.predict(obs[None])[0]
        obs, _, term, trunc, info = env.step(a)
        c.observe(obs[None], info["axis_reward"][None], {"t_s": np.array([info["t_s"]])},
                  np.array([term]))
        inside.append(bool(info["in_target"]))
        t.append(float(info["t_s"]))
        if term:
            obs, info = env.reset()
    assert reached is not None or time_to_target_s(np.array(inside), np.array(t), 1.0,
                                                   50.0) is not None
    print("seed 0 held the target by step", reached)


@pytest.mark.parametrize("task", ["paper", "robust"])
def test_tensorboard_raster_is_the_latest_decision_though_few_are_recorded(task, tmp_path):
    """The run logger has the controller record spikes only on the steps just before a raster
    is logged (the controller's decision period), and the raster it logs is the one that
    recording every decision would give."""
    from snnctl.cli.schemas import preset
    from snnctl.runs.tensorboard import RunLogger
    from snnctl.spec import RunSpec

    decision = preset("task", task)
    env = BallOnPlateVectorEnv(num_envs=1, decision=decision)
    every = BDMSNNController(env.params, decision, BDMSNNConfig(), seed=3)
    lazy = BDMSNNController(env.params, decision, BDMSNNConfig(), seed=3)
    for c in (every, lazy):
        c.reset(1, seed=3)
    every.record_raster = True
    spec = RunSpec(steps=1100, tb_every=100, tb_scalar_every=0, progress="none")
    log = RunLogger(tmp_path / "tb", spec, controller=lazy)
    obs, info = env.reset(seed=3)
    recorded = 0
    for step in range(1, spec.steps + 1):
        recorded += lazy.record_raster
        a = every.predict(obs)
        np.testing.assert_array_equal(a, lazy.predict(obs))
        obs, r, term, _, info = env.step(a)
        for c in (every, lazy):
            c.observe(obs, info["axis_reward"], info, term)
        log.log_step(step, {"decision_us": 0.0}, {}, lazy)
        if step % spec.tb_every == 0:
            want, got = every.last_raster(), lazy.last_raster()
            assert want.keys() == got.keys()
            for name in want:
                np.testing.assert_array_equal(got[name], want[name], err_msg=name)
                np.testing.assert_array_equal(log.rasters[step][name], want[name])
    log.close()
    assert sorted(log.rasters) == list(range(spec.tb_every, spec.steps + 1, spec.tb_every))
    assert recorded == (spec.steps // spec.tb_every) * lazy.decision_period_steps


def test_synaptic_operations_are_spikes_times_fan_out_of_every_sampled_decision():
    """A recorded decision's synaptic operations are its spikes (over the decision's own
    steps) times each neuron's fan-out, summed over the plate's networks; every
    SYNOPS_SAMPLE_EVERY-th decision is sampled; the counts survive a checkpoint."""
    from snnctl.controllers.bdm_snn import SYNOPS_SAMPLE_EVERY

    env = BallOnPlateEnv()
    c = _ctl()
    obs, _ = env.reset(seed=1)
    assert c.synops_per_decision() is None
    fan = c.network.fan_out().numpy()
    pops = c.network.slices
    assert fan[pops["PM"]].min() >= 1 and fan.sum() > 0
    manual = []
    for k in range(2 * SYNOPS_SAMPLE_EVERY + 1):
        a = c.predict(obs[None])                     # (the paper's task decides every step)
        if k % SYNOPS_SAMPLE_EVERY == 0:             # a sampled decision: it was recorded
            T = c.last_decision_steps()[0]
            raster = c._last.raster.numpy()
            manual.append(sum(float(raster[:T[n], n].sum(axis=0) @ fan)
                              for n in range(c.n_networks)))
        obs, _, term, _, info = env.step(a[0])
        c.observe(obs[None], info["axis_reward"][None], info, np.array([term]))
    assert c.synops_per_decision() == pytest.approx(np.mean(manual), rel=1e-12)
    assert restored(c).synops_per_decision() == c.synops_per_decision()
