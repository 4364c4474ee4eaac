"""The Gymnasium environments: API conformance, determinism, vector == single, observers."""

import gymnasium as gym
import numpy as np
import pytest

import snnctl  # noqa: F401  (registers the env)
from snnctl.controllers.region_policy import RegionPolicyController
from snnctl.envs import ENV_ID, BallOnPlateEnv, BallOnPlateVectorEnv

TURBULENT = dict(turbulence_rate_hz=2.0, turbulence_std_m_s=0.05, vibration_amp_rad=0.001)


def test_gymnasium_check_env():
    from gymnasium.utils.env_checker import check_env

    check_env(gym.make(ENV_ID).unwrapped, skip_render_check=False)


def test_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env

    check_env(gym.make(ENV_ID), warn=True)


def test_make_accepts_plant_fields_and_time_limit():
    env = gym.make(ENV_ID, delay_steps=2, observer="lowpass", pos_noise_std_m=0.0,
                   turbulence_rate_hz=0.5, state_space=10)
    assert env.unwrapped.params.delay_steps == 2
    assert env.unwrapped.params.observer == "lowpass"
    assert env.unwrapped.decision.state_space == 10
    assert env.spec.max_episode_steps == 5000


def test_spaces_and_info():
    env = BallOnPlateEnv()
    obs, info = env.reset(seed=1)
    assert env.action_space.shape == (2,) and env.action_space.dtype == np.float32
    assert obs.dtype == np.float32 and obs.shape == (4,)
    obs, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
    for key in ("pos_m", "vel_m_s", "tilt_rad", "cmd_rad", "state", "axis_reward", "in_target"):
        assert key in info
    assert reward == pytest.approx(float(info["axis_reward"].sum()))
    # The observation's position is the noisy measurement, not the true position.
    assert not np.allclose(obs[:2], info["pos_m"], atol=1e-6)
    assert np.allclose(obs[:2], info["pos_m"], atol=5e-3)


def rollout(env, seed, steps, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for k in range(steps):
        obs, r, term, trunc, info = env.step(actions[k])
        out.append(np.concatenate([obs, info["pos_m"], [r]]))
        if term or trunc:
            obs, _ = env.reset()
            out.append(obs)
    return out


def test_same_seed_same_trajectory_bit_for_bit():
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(400, 2)).astype(np.float32)
    a = rollout(BallOnPlateEnv(**TURBULENT), 11, 400, actions)
    b = rollout(BallOnPlateEnv(**TURBULENT), 11, 400, actions)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    c = rollout(BallOnPlateEnv(**TURBULENT), 12, 400, actions)
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_vector_env_equals_n_single_envs():
    """Plate i of a vector env reset with seed s equals a single env reset with seed s+i,
    bit for bit, including failures and next-step autoreset."""
    n, steps, seed = 4, 300, 5
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, size=(steps, n, 2)).astype(np.float32)
    venv = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point",
                        **TURBULENT)
    assert isinstance(venv.unwrapped, BallOnPlateVectorEnv)
    vobs, _ = venv.reset(seed=seed)
    singles = [BallOnPlateEnv(**TURBULENT) for _ in range(n)]
    sobs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)])
    np.testing.assert_array_equal(vobs, sobs)
    done = np.zeros(n, dtype=bool)
    resets = 0
    for k in range(steps):
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(actions[k])
        for i, env in enumerate(singles):
            if done[i]:
                o, _ = env.reset()
                r, term, pos = 0.0, False, env.unwrapped.batch.state.pos_m[0]
                resets += 1
            else:
                o, r, term, _, info = env.step(actions[k, i])
                pos = info["pos_m"]
            np.testing.assert_array_equal(vobs[i], o)
            np.testing.assert_array_equal(vinfo["pos_m"][i], pos)
            assert vrew[i] == r and vterm[i] == term
            done[i] = term
    assert resets > 0, "the test should exercise autoreset"


def test_vector_env_truncates_at_max_episode_steps():
    venv = BallOnPlateVectorEnv(num_envs=3, max_episode_steps=10, pos_noise_std_m=0.0)
    venv.reset(seed=0)
    for _k in range(10):
        _, _, term, trunc, _ = venv.step(np.zeros((3, 2)))
    assert trunc.all() and not term.any()


def test_reset_options_set_the_start():
    env = BallOnPlateEnv(pos_noise_std_m=0.0, pos_quant_m=0.0)
    obs, info = env.reset(seed=0, options={"init_pos_m": [0.05, -0.03]})
    np.testing.assert_array_equal(info["pos_m"], [0.05, -0.03])
    with pytest.raises(ValueError, match="init_pos_m"):
        env.reset(options={"init_pos_m": [np.nan, 0.0]})


def test_random_start_respects_bounds():
    venv = BallOnPlateVectorEnv(num_envs=500, init_pos_min_m=0.05, init_pos_max_m=0.08)
    venv.reset(seed=0)
    err = np.abs(venv.batch.state.pos_m)
    assert err.min() >= 0.05 and err.max() <= 0.08
    assert (venv.batch.state.pos_m < 0).mean() == pytest.approx(0.5, abs=0.05)


def velocity_error_rms(observer: str) -> float:
    venv = BallOnPlateVectorEnv(num_envs=8, observer=observer, init_pos_min_m=0.05)
    ctrl = RegionPolicyController(venv.params, venv.decision)
    obs, info = venv.reset(seed=0)
    errs = []
    for k in range(1500):
        obs, _, _, _, info = venv.step(ctrl.predict(obs))
        if k >= 50:
            errs.append(obs[:, 2:] - info["vel_m_s"])
    return float(np.sqrt(np.mean(np.square(errs))))


def test_kalman_velocity_error_below_finite_difference():
    kalman, lowpass = velocity_error_rms("kalman"), velocity_error_rms("lowpass")
    assert kalman < 0.6 * lowpass
    assert kalman < 0.005  # m/s, at the default 0.5 mm position noise


def test_render_draws_ball_where_it_is():
    env = BallOnPlateEnv(render_mode="rgb_array", pos_noise_std_m=0.0)
    env.reset(seed=0, options={"init_pos_m": [0.05, 0.05]})
    img = env.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    # Ball in the upper-right quadrant (+x right, +y up).
    red = (img[..., 0] == 200) & (img[..., 1] == 40)
    rows, cols = np.nonzero(red)
    assert rows.mean() < 128 and cols.mean() > 128


def test_get_state_set_state_continues_bit_for_bit_across_resets():
    import pickle

    actions = np.random.default_rng(2).uniform(-1, 1, size=(600, 2)).astype(np.float32)
    env = BallOnPlateEnv(**TURBULENT)
    env.reset(seed=9)
    for a in actions[:200]:
        if env.step(a)[2]:
            env.reset()
    saved = pickle.dumps(env.get_state())
    tail = rollout_from(env, actions[200:])
    other = BallOnPlateEnv(**TURBULENT)
    other.reset(seed=123)
    other.set_state(pickle.loads(saved))
    again = rollout_from(other, actions[200:])
    assert any(t[-1] for t in tail), "the test should cross an episode reset"
    for x, y in zip(tail, again):
        np.testing.assert_array_equal(x[0], y[0])


def rollout_from(env, actions):
    out = []
    for a in actions:
        obs, r, term, _, _ = env.step(a)
        out.append((obs, term))
        if term:
            obs, _ = env.reset()
            out.append((obs, False))
    return out
