"""PPO baseline: SB3 PPO on the project's plant, saved, reloaded, deterministic."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from snnctl.baselines.ppo import (
    MODEL_FILE,
    TB_DIRNAME,
    PlateVecEnv,
    PPOConfig,
    PPOController,
    train_ppo,
)
from snnctl.controllers.base import Controller
from snnctl.envs import BallOnPlateEnv, DecisionParams, PlantParams

PLANT = PlantParams()
DECISION = DecisionParams()
# A smoke run: 3 rollouts of 4 plates x 256 steps, 2 epochs each (a few seconds).
SMOKE = PPOConfig(total_timesteps=3072, n_envs=4, n_steps=256, batch_size=256, n_epochs=2,
                  train_episode_steps=300)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("ppo_a")
    return run_dir, train_ppo(PLANT, DECISION, SMOKE, run_dir, progress_bar=False)


def test_smoke_run_trains_saves_and_reloads(trained):
    run_dir, controller = trained
    assert isinstance(controller, Controller) and controller.name == "ppo"
    assert (run_dir / MODEL_FILE).is_file()
    events = list((run_dir / TB_DIRNAME).rglob("events.out.tfevents.*"))
    assert events, "no TensorBoard event file"
    data = b"".join(p.read_bytes() for p in events)
    assert b"train_env/pos_error_mm" in data and b"train_env/time_in_target" in data
    # The callback's curve: one row per rollout, finite, within physical bounds.
    curve = np.array(controller.training_curve)
    assert curve.shape == (3, 3)
    np.testing.assert_array_equal(curve[:, 0], [1024, 2048, 3072])
    assert np.all(np.isfinite(curve)) and np.all((curve[:, 2] >= 0) & (curve[:, 2] <= 1))
    reloaded = PPOController.load(run_dir / MODEL_FILE)
    obs = np.random.default_rng(0).normal(scale=[0.04, 0.04, 0.2, 0.2], size=(64, 4))
    a = controller.predict(obs)
    assert a.shape == (64, 2) and np.all(np.abs(a) <= 1.0)
    np.testing.assert_array_equal(a, reloaded.predict(obs))
    np.testing.assert_array_equal(a, controller.predict(obs))    # deterministic
    sb3_action, _ = reloaded.model.predict(obs.astype(np.float32), deterministic=True)
    np.testing.assert_array_equal(a, sb3_action.astype(np.float64))
    # One observation gives the batch's row (float32 matmul may round differently).
    np.testing.assert_allclose(controller.predict(obs[0]), a[:1], rtol=1e-5, atol=1e-7)


def test_same_seed_gives_same_training_curve(trained, tmp_path):
    _, first = trained
    again = train_ppo(PLANT, DECISION, SMOKE, tmp_path, progress_bar=False)
    assert again.training_curve == first.training_curve
    for (k, v), (k2, v2) in zip(first.state_dict()["policy"].items(),
                                again.state_dict()["policy"].items()):
        assert k == k2 and torch.equal(v, v2)
    other = train_ppo(PLANT, DECISION, SMOKE.replace(seed=7), tmp_path / "other", False)
    assert other.training_curve != first.training_curve


def test_state_dict_round_trip(trained, tmp_path):
    run_dir, controller = trained
    fresh = train_ppo(PLANT, DECISION, SMOKE.replace(total_timesteps=1024, seed=3), tmp_path,
                      False)
    obs = np.random.default_rng(1).normal(scale=[0.04, 0.04, 0.2, 0.2], size=(16, 4))
    assert not np.array_equal(fresh.predict(obs), controller.predict(obs))
    fresh.load_state_dict(controller.state_dict())
    np.testing.assert_array_equal(fresh.predict(obs), controller.predict(obs))


def test_plate_vec_env_reproduces_single_envs():
    n, limit, seed = 3, 20, 5
    venv = PlateVecEnv(PLANT, DECISION, n, max_episode_steps=limit)
    venv.seed(seed)
    obs = venv.reset()
    singles = [BallOnPlateEnv(params=PLANT, decision=DECISION) for _ in range(n)]
    single_obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(singles)])
    np.testing.assert_array_equal(obs, single_obs)
    rng = np.random.default_rng(0)
    for k in range(1, 2 * limit + 5):
        action = rng.uniform(-0.3, 0.3, size=(n, 2)).astype(np.float32)
        obs, reward, dones, infos = venv.step(action)
        for i, env in enumerate(singles):
            o, r, term, trunc, info = env.step(action[i])
            assert reward[i] == pytest.approx(r)
            assert infos[i]["in_target"] == info["in_target"]
            if k % limit == 0:
                assert dones[i] and infos[i]["TimeLimit.truncated"]
                np.testing.assert_array_equal(infos[i]["terminal_observation"], o)
                o, _ = env.reset()    # same-step reset, continuing the plate's stream
            else:
                assert not dones[i]
            np.testing.assert_array_equal(obs[i], o)


def test_error_reward_subtracts_radial_error():
    base = PlateVecEnv(PLANT, DECISION, 2, max_episode_steps=None)
    shaped = PlateVecEnv(PLANT, DECISION, 2, max_episode_steps=None, reward="error",
                         error_penalty_per_m=10.0)
    for env in (base, shaped):
        env.seed(0)
        env.reset()
    a = np.full((2, 2), 0.1, dtype=np.float32)
    _, r0, _, i0 = base.step(a)
    _, r1, _, _ = shaped.step(a)
    np.testing.assert_allclose(r1, r0 - 10.0 * np.array([i["pos_error_m"] for i in i0]),
                               rtol=1e-6)


@pytest.mark.parametrize("kwargs, field", [
    ({"total_timesteps": 0}, "total_timesteps"),
    ({"batch_size": 300}, "batch_size"),
    ({"gamma": 1.5}, "gamma"),
    ({"activation": "gelu"}, "activation"),
    ({"reward": "sparse"}, "reward"),
    ({"net_arch_pi": (64, 0)}, "net_arch_pi"),
])
def test_config_validates(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PPOConfig(**kwargs)


def test_default_config():
    c = PPOConfig()
    assert c.seed == 42
    assert c.total_timesteps >= 100_000
    assert (c.n_steps * c.n_envs) % c.batch_size == 0


def test_plate_vec_env_streams_without_seed_are_independent():
    venv = PlateVecEnv(PLANT, DECISION, 4, max_episode_steps=None)
    obs = venv.reset()
    assert len({tuple(o) for o in obs}) == 4    # no two plates share a stream
    # A second reset without a seed continues each plate's stream: new starting states.
    assert not np.array_equal(venv.reset(), obs)


def test_ppo_controller_runs_closed_loop_like_the_others(trained):
    # The same loop the classical controllers go through (tests/test_classical.py::rollout).
    from snnctl.envs import BallOnPlateVectorEnv

    _, controller = trained
    env = BallOnPlateVectorEnv(num_envs=3, max_episode_steps=None, params=PLANT,
                               decision=DECISION)
    actions = []
    for _ in range(2):
        obs, _ = env.reset(seed=9)
        controller.reset(batch=3, seed=9)
        run = []
        for _ in range(100):
            a = controller.predict(obs)
            obs, _, term, _, info = env.step(a)
            controller.observe(obs, info["axis_reward"], info, term)
            run.append(a)
        actions.append(np.stack(run))
    assert actions[0].shape == (100, 3, 2) and np.all(np.abs(actions[0]) <= 1.0)
    np.testing.assert_array_equal(actions[0], actions[1])    # deterministic evaluation


def test_a_decision_costs_the_policy_networks_multiply_accumulates(trained):
    """PPO's work per decision (one plate, both axes) is its policy network's layers,
    in x out each, from the observation to the action (the value network is not run)."""
    from snnctl.baselines.ppo_config import ACTION_DIM, OBS_DIM
    from snnctl.baselines.ppo_kind import KIND

    _, controller = trained
    widths = [OBS_DIM, *SMOKE.net_arch_pi, ACTION_DIM]
    expected = sum(a * b for a, b in zip(widths[:-1], widths[1:]))
    assert controller.macs_per_decision() == expected == 4 * 64 + 64 * 64 + 64 * 2
    assert KIND.meta(controller)["macs_per_decision"] == expected
