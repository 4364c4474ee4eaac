"""Other plants through the task interface: Gymnasium's CartPole-v1 and a one-axis
ball-and-beam, in the runner with its run folders, checkpoints and resume."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import register_snn_wrapper
from test_runner import _Interrupter

from snnctl.cli.schemas import preset
from snnctl.envs import BallOnPlateVectorEnv, DecisionParams, PlantParams
from snnctl.envs.cartpole import CartPoleEnvParams
from snnctl.plants.cartpole import COLUMNS as CARTPOLE_COLUMNS
from snnctl.plants.cartpole import episode_ends
from snnctl.runfiles import read_trajectory_csv
from snnctl.runs import session as runner
from snnctl.snn import BDMSNNConfig
from snnctl.tasks.cartpole import DEG, CartPoleParams, CartPoleTask, boxes, solved_at_episode


def test_boxes_are_barto_suttons_and_andersons_162():
    p = CartPoleParams()
    assert p.n_states == 3 * 3 * 6 * 3 == 162
    obs = np.array([[0.0, 0.0, 0.0, 0.0],             # x mid, v mid, theta (0, 1 deg] ... lower
                    [-1.0, -1.0, -0.2, -2.0],         # every variable in its lowest bin
                    [1.0, 1.0, 0.2, 2.0],             # every one in its highest
                    [0.0, 0.0, 0.5 * DEG, 0.0]])
    b = boxes(obs, p)
    assert b[1] == 0 and b[2] == 161
    assert b[0] == ((1 * 3 + 1) * 6 + 2) * 3 + 1       # theta = 0 falls in (-1 deg, 0]
    assert b[3] == ((1 * 3 + 1) * 6 + 3) * 3 + 1
    span = np.array([1.2, 1.0, 0.15, 1.5])             # beyond every outer edge
    sample = np.random.default_rng(0).uniform(-1, 1, (20000, 4)) * span
    assert set(boxes(sample, p).tolist()) == set(range(162))


def test_a_task_whose_encoder_does_not_match_the_env_names_both():
    with pytest.raises(ValueError, match=r"\(B, 4\).*\(1, 6\).*observation space"):
        CartPoleTask(CartPoleParams()).encode(np.zeros((1, 6)))
    with pytest.raises(ValueError, match="theta_edges_rad"):
        CartPoleParams(theta_edges_rad=(0.1, 0.1))


def test_solved_at_episode_is_the_first_window_at_the_level():
    p = CartPoleParams(solved_window=3, solved_return=10.0)
    assert solved_at_episode(np.array([5, 10, 10, 20, 0]), p) == 4
    assert solved_at_episode(np.array([5, 10]), p) is None
    assert solved_at_episode(np.array([0, 0, 0, 0]), p) is None


def test_episode_returns_of_interleaved_envs_in_the_order_they_ended():
    traj = {"env_reward": np.ones(7), "done": np.array([0, 0, 1, 0, 1, 1, 0], bool),
            "env": np.array([0, 1, 0, 1, 1, 0, 1])}
    returns, rows = episode_ends(traj)
    assert rows.tolist() == [2, 4, 5] and returns.tolist() == [2.0, 3.0, 1.0]


def _cartpole_spec(**changes):
    base = runner.RunSpec(seed=3, steps=20000, episodes=25, plant_kind="cartpole",
                          plant=CartPoleEnvParams(), task=CartPoleParams(),
                          controller="bdm_snn", controller_config=BDMSNNConfig(),
                          checkpoint_every=200, progress="none", plots=True, tb_every=0,
                          tb_scalar_every=0)
    return dataclasses.replace(base, **changes)


def test_cartpole_runs_in_the_runner_with_its_metrics_and_figure(tmp_path):
    m = runner.run(_cartpole_spec(), tmp_path / "run")
    assert m["episodes"] == 25 and len(m["episode_returns"]) == 25
    assert m["env_steps"] == sum(m["episode_returns"])          # +1 per step, every step
    assert m["solved_at_episode"] is None and m["backend"] == "numba"
    traj = read_trajectory_csv(tmp_path / "run" / "trajectory.csv", CARTPOLE_COLUMNS)
    assert traj["done"].sum() == 25 and traj["state"].max() < 162
    assert (tmp_path / "run" / "plots" / "episode_returns.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["episode_returns"] == m["episode_returns"]


def test_the_bdm_snn_learns_to_balance_the_cartpole(tmp_path):
    # Online from fresh weights with the shipped constants, no teacher: pushes at random keep
    # the pole up for about 22 steps; within 150 episodes the network must hold it for
    # several times that (seeds 3/4/5: the last 50 episodes average 211/299/134 steps; with
    # learning_rate 0, 20).
    spec = _cartpole_spec(controller_config=preset("controller", "bdm_snn_cartpole"),
                          episodes=150, steps=75000, checkpoint_every=0, plots=False)
    r = np.asarray(runner.run(spec, tmp_path / "learn")["episode_returns"], dtype=float)
    assert len(r) == 150
    first, last = r[:25].mean(), r[-50:].mean()
    assert first < 40 and last > 100 and last > 4 * first, (first, last)


def _interrupting_snn(controller, spec):
    return _Interrupter(controller, at=333)


def test_a_cartpole_run_interrupted_and_resumed_equals_an_uninterrupted_one(tmp_path):
    register_snn_wrapper("interrupting", _interrupting_snn)
    _Interrupter.fired = False
    with pytest.raises(runner.RunInterrupted):
        runner.run(_cartpole_spec(controller="interrupting", plots=False), tmp_path / "cut")
    resumed = runner.resume(tmp_path / "cut")
    _Interrupter.fired = True                           # the reference run is not cut
    whole = runner.run(_cartpole_spec(controller="interrupting", plots=False), tmp_path / "all")
    assert resumed["episode_returns"] == whole["episode_returns"]
    a = read_trajectory_csv(tmp_path / "cut" / "trajectory.csv", CARTPOLE_COLUMNS)
    b = read_trajectory_csv(tmp_path / "all" / "trajectory.csv", CARTPOLE_COLUMNS)
    for k in ("x_m", "theta_rad", "action", "state"):
        assert np.array_equal(a[k], b[k])


def test_plate_only_controllers_refuse_cartpole(tmp_path):
    with pytest.raises(ValueError, match="lqr.*runs on the plant kinds \\['plate'\\]"):
        runner.run(_cartpole_spec(controller="lqr", controller_config=None), tmp_path / "x")


def test_ppo_on_cartpole_is_scored_by_its_training_episodes(tmp_path):
    from snnctl.baselines.ppo import PPOConfig

    cfg = PPOConfig(total_timesteps=2048, n_envs=4, n_steps=64, batch_size=128, n_epochs=2)
    m = runner.run(_cartpole_spec(controller="ppo", controller_config=None, ppo=cfg,
                                  episodes=500, plots=False), tmp_path / "ppo")
    assert m["env_steps"] >= 2048 and m["episodes"] == len(m["episode_returns"]) > 10
    assert (tmp_path / "ppo" / "ppo_model.zip").exists()
    traj = read_trajectory_csv(tmp_path / "ppo" / "trajectory.csv", CARTPOLE_COLUMNS)
    assert set(np.unique(traj["env"]).tolist()) == {0, 1, 2, 3}


def test_the_ball_and_beam_is_the_plate_on_one_axis():
    env = BallOnPlateVectorEnv(num_envs=3, axes=1, turbulence_rate_hz=2.0)
    obs, _ = env.reset(seed=1)
    for _ in range(50):
        obs, _, _, _, info = env.step(np.tile([0.3, 0.9], (3, 1)))
    assert np.all(obs[:, 1] == 0) and np.all(obs[:, 3] == 0)
    assert np.all(info["pos_m"][:, 1] == 0) and np.all(info["tilt_rad"][:, 1] == 0)
    assert np.all(np.abs(info["pos_m"][:, 0]) > 0)
    with pytest.raises(ValueError, match="axes"):
        PlantParams(axes=3)


def test_one_bdm_snn_learns_the_ball_and_beam(tmp_path):
    spec = runner.RunSpec(seed=2, steps=3000, plant_kind="beam",
                          plant=PlantParams(axes=1, init_pos_min_m=0.05),
                          task=DecisionParams(), controller="bdm_snn",
                          controller_config=BDMSNNConfig(), checkpoint_every=0,
                          progress="none", plots=False, tb_every=0, tb_scalar_every=0)
    m = runner.run(spec, tmp_path / "beam")
    assert m["time_to_target_s"] is not None and m["time_in_target_frac"] > 0.8
    assert "std_error_y_m" not in m                 # one axis: no y metrics
    traj = read_trajectory_csv(tmp_path / "beam" / "trajectory.csv")
    assert not any("_y" in c for c in traj) and "state_x" in traj
