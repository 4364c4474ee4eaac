"""Classical baselines: PD from its design rule, discrete LQR on the augmented plant."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from snnctl.baselines.classical import (
    LQRConfig,
    LQRController,
    PDConfig,
    PDController,
    augmented_axis_model,
    discrete_axis_model,
    dlqr_gain,
    lqr_weights,
    pd_gains,
)
from snnctl.controllers.base import Controller
from snnctl.controllers.region_policy import RegionPolicyController
from snnctl.envs import BallOnPlateVectorEnv, DecisionParams, PlantParams

DEFAULT = PlantParams()
DECISION = DecisionParams()
T = DEFAULT.control_period_s
# The linearised plant of the PD design rule: no friction, lag, delay, rate limit or noise.
LINEAR = PlantParams(nonlinear=False, viscous_friction=0.0, rolling_resistance=0.0,
                     servo_tau_s=0.0, servo_rate_rad_s=0.0, servo_deadband_rad=0.0,
                     delay_steps=0, pos_noise_std_m=0.0, pos_quant_m=0.0)


def rollout(controller, plant, steps, init_pos_m, seed=0):
    """Roll ``controller`` out on len(init_pos_m) plates; returns per-step arrays
    ``in_target (B, steps)``, true ``pos_m (B, steps, 2)``, ``tilt_rad (B, steps, 2)``,
    ``actions (B, steps, 2)`` and whether each plate failed."""
    init = np.asarray(init_pos_m, dtype=float)
    env = BallOnPlateVectorEnv(num_envs=len(init), max_episode_steps=None, params=plant,
                               decision=DECISION)
    obs, info = env.reset(seed=seed, options={"init_pos_m": init})
    controller.reset(batch=len(init), seed=seed)
    out = {k: [] for k in ("in_target", "pos_m", "tilt_rad", "actions")}
    failed = np.zeros(len(init), dtype=bool)
    for _ in range(steps):
        action = controller.predict(obs)
        obs, _, term, _, info = env.step(action)
        controller.observe(obs, info["axis_reward"], info, term)
        failed |= term
        out["in_target"].append(info["in_target"] & ~failed)
        out["pos_m"].append(info["pos_m"])
        out["tilt_rad"].append(info["tilt_rad"])
        out["actions"].append(action)
    res = {k: np.stack(v, axis=1) for k, v in out.items()}
    res["failed"] = failed
    return res


def time_to_target_s(in_target_row, hold_steps, dt_s):
    """First time (end of step) the ball is in target and stays there for hold_steps."""
    ok = np.array([in_target_row[k:k + hold_steps].all()
                   for k in range(len(in_target_row) - hold_steps + 1)])
    return (int(np.argmax(ok)) + 1) * dt_s if ok.any() else math.inf


# --------------------------------------------------------------------------- LQR maths
def test_dlqr_scalar_hand_case():
    # x' = x + u, q = r = 1: P^2 - P - 1 = 0 -> P = golden ratio, K = P/(1+P) = 1/phi.
    phi = (1 + math.sqrt(5)) / 2
    K = dlqr_gain(np.array([[1.0]]), np.array([1.0]), np.array([[1.0]]), 1.0)
    assert K.shape == (1,)
    assert K[0] == pytest.approx(1 / phi, rel=1e-10)


def test_dlqr_matches_riccati_iteration_on_double_integrator():
    # Hand-written value iteration of the Riccati recursion on the discretised double
    # integrator (an independent route to the same gain).
    plant = LINEAR
    A, B = augmented_axis_model(plant)
    b = plant.drive_gain_m_s2_rad
    np.testing.assert_allclose(A, [[1, T], [0, 1]], atol=1e-12)
    np.testing.assert_allclose(B, [0.5 * b * T * T, b * T], rtol=1e-12)
    Q, R = np.diag([1e4, 0.0]), 1e3
    P = Q.copy()
    for _ in range(20000):
        K = (B @ P @ A) / (R + B @ P @ B)
        P = Q + A.T @ P @ A - np.outer(A.T @ P @ B, K)
    np.testing.assert_allclose(dlqr_gain(A, B, Q, R), K, rtol=1e-6)


def test_augmented_model_with_servo_and_delay():
    plant = DEFAULT.replace(delay_steps=2, viscous_friction=0.0)
    A, B = augmented_axis_model(plant)
    assert A.shape == (5, 5) and B.shape == (5,)
    Ad, Bd = discrete_axis_model(plant)
    lag = math.exp(-T / plant.servo_tau_s)
    assert Ad[2, 2] == pytest.approx(lag, rel=1e-12)
    assert Bd[2] == pytest.approx(1 - lag, rel=1e-12)
    # A command sent now reaches the servo's input two periods later, the plant after that.
    z = np.zeros(5)
    z = A @ z + B * 1.0
    np.testing.assert_allclose(z, [0, 0, 0, 0, 1])
    z = A @ z
    np.testing.assert_allclose(z, [0, 0, 0, 1, 0])
    z = A @ z
    np.testing.assert_allclose(z[3:], [0, 0])
    assert z[2] == pytest.approx(1 - lag) and z[1] > 0 and z[0] > 0


@pytest.mark.parametrize("changes", [{}, {"delay_steps": 0}, {"delay_steps": 3},
                                     {"servo_tau_s": 0.0}, {"servo_tau_s": 0.08},
                                     {"inertia_factor": 2 / 3}])
@pytest.mark.parametrize("config", [LQRConfig(), LQRConfig(q_vel_per_m2_s2=100.0,
                                                           r_per_rad2=1e5)])
def test_lqr_closed_loop_is_stable(changes, config):
    plant = DEFAULT.replace(**changes)
    c = LQRController(plant, DECISION, config)
    m = 2 + (plant.servo_tau_s > 0) + plant.delay_steps
    assert c.K.shape == (m,)
    assert np.max(np.abs(np.linalg.eigvals(c.closed_loop_matrix))) < 1.0
    # The gain is optimal for its weights: perturbing it raises the infinite-horizon cost
    # z0' P z0 of the closed loop (Lyapunov equation), from a unit position error.
    Q = lqr_weights(plant, config)
    assert Q.shape == (m, m)
    z0 = np.zeros(m)
    z0[0] = 1.0

    def cost(K):
        Acl = c.A - np.outer(c.B, K)
        P = scipy.linalg.solve_discrete_lyapunov(Acl.T, Q + config.r_per_rad2 * np.outer(K, K))
        return z0 @ P @ z0

    best = cost(c.K)
    for k in range(m):
        for step in (-0.02, 0.02):
            K = c.K.copy()
            K[k] *= 1 + step
            assert cost(K) > best


# --------------------------------------------------------------------------- PD rule
def test_pd_gains_follow_the_quanser_rule():
    cfg = PDConfig()
    zeta = -math.log(0.10) / math.sqrt(math.pi ** 2 + math.log(0.10) ** 2)
    assert cfg.damping == pytest.approx(0.59116, abs=1e-5) == zeta
    wn = 4.0 / (zeta * 3.0)
    b = 9.81 / 1.4
    kp, kd = pd_gains(DEFAULT, cfg)
    assert kp == pytest.approx(wn * wn / b, rel=1e-12)
    assert kd == pytest.approx(2 * zeta * wn / b, rel=1e-12)
    assert kp == pytest.approx(0.72600, abs=1e-4) and kd == pytest.approx(0.38056, abs=1e-4)


def test_pd_settles_on_linearised_plant_as_designed():
    x0 = 0.05
    res = rollout(PDController(LINEAR, DECISION), LINEAR, 300, [[x0, -x0]])
    t = np.arange(1, 301) * T
    zeta = PDConfig().damping
    wn = PDConfig().natural_frequency_rad_s
    wd = wn * math.sqrt(1 - zeta ** 2)
    # Continuous response of the designed second-order loop from rest at x0.
    ideal = x0 * np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2)
                                           * np.sin(wd * t))
    for axis, sign in ((0, 1.0), (1, -1.0)):
        x = sign * res["pos_m"][0, :, axis]
        overshoot = -x.min() / x0
        assert overshoot == pytest.approx(0.10, abs=0.01)
        outside = np.flatnonzero(np.abs(x) > 0.02 * x0)
        settle = t[outside[-1] + 1]
        ideal_settle = t[np.flatnonzero(np.abs(ideal) > 0.02 * x0)[-1] + 1]
        assert abs(settle - ideal_settle) <= 0.1
        assert settle <= PDConfig().settling_time_s     # the rule's 2 % envelope bound
        np.testing.assert_allclose(x, ideal, atol=0.03 * x0)


def test_pd_acts_on_observation():
    c = PDController(DEFAULT, DECISION)
    kp, kd = pd_gains(DEFAULT, PDConfig())
    obs = np.array([[0.01, -0.02, 0.03, 0.0], [0.5, -0.5, 0.0, 0.0]])
    a = c.predict(obs)
    np.testing.assert_allclose(a[0], [(-kp * 0.01 - kd * 0.03) / 0.1, kp * 0.02 / 0.1])
    np.testing.assert_allclose(a[1], [-1.0, 1.0])   # saturates at the tilt limit


# --------------------------------------------------------------------------- acceptance
def test_lqr_acceptance_from_80mm_offset():
    init = [[0.08, -0.08], [-0.08, 0.08], [0.08, 0.0], [0.0, -0.08]]
    steps = 5000
    res = rollout(LQRController(DEFAULT, DECISION), DEFAULT, steps, init, seed=7)
    assert not res["failed"].any()
    hold = int(round(1.0 / T))    # in the target region and staying there for 1 s
    for row in res["in_target"]:
        assert time_to_target_s(row, hold, T) <= 1.5
    err = res["pos_m"][:, steps // 2:] - np.asarray(DEFAULT.target_m)
    std_mm = 1000 * err.std(axis=1)
    assert np.all(std_mm <= 0.5), std_mm
    assert res["in_target"][:, steps // 2:].all()


def test_lqr_reconstructs_servo_angle():
    # Without rate limit and dead band the servo is the model's first-order lag exactly.
    plant = DEFAULT.replace(servo_rate_rad_s=0.0, servo_deadband_rad=0.0)
    c = LQRController(plant, DECISION)
    env = BallOnPlateVectorEnv(num_envs=2, max_episode_steps=None, params=plant,
                               decision=DECISION)
    obs, _ = env.reset(seed=3, options={"init_pos_m": np.array([[0.06, 0.02], [-0.03, 0.05]])})
    c.reset(batch=2)
    for _ in range(100):
        obs, _, _, _, info = env.step(c.predict(obs))
        np.testing.assert_allclose(c.tilt_est_rad, info["tilt_rad"], atol=1e-12)


def test_lqr_batch_matches_single_plates():
    init = np.array([[0.07, -0.01], [-0.05, 0.04], [0.0, 0.08]])
    batch = rollout(LQRController(DEFAULT, DECISION), DEFAULT, 200, init, seed=11)
    for i in range(3):
        single = rollout(LQRController(DEFAULT, DECISION), DEFAULT, 200, init[i:i + 1],
                         seed=11 + i)
        np.testing.assert_array_equal(batch["actions"][i], single["actions"][0])


def test_lqr_state_dict_round_trip_reproduces_actions():
    c = LQRController(DEFAULT, DECISION)
    c.reset(batch=2)
    rng = np.random.default_rng(0)
    obs = rng.normal(scale=[0.03, 0.03, 0.1, 0.1], size=(5, 2, 4))
    for o in obs[:2]:
        c.predict(o)
    saved = c.state_dict()
    first = [c.predict(o) for o in obs[2:]]
    d = LQRController(DEFAULT, DECISION)
    d.load_state_dict(saved)
    np.testing.assert_array_equal(np.stack(first), np.stack([d.predict(o) for o in obs[2:]]))
    with pytest.raises(ValueError, match="batch"):
        d.predict(np.zeros((3, 4)))


@pytest.mark.parametrize("make, balances", [
    (lambda: PDController(DEFAULT, DECISION), True),
    (lambda: LQRController(DEFAULT, DECISION), True),
    (lambda: RegionPolicyController(DEFAULT, DECISION), False),
])
def test_controllers_share_rollout_and_protocol(make, balances):
    c = make()
    assert isinstance(c, Controller)
    res = rollout(c, DEFAULT, 300, [[0.08, 0.05], [-0.06, -0.08]], seed=5)
    assert res["actions"].shape == (2, 300, 2)
    assert np.all(np.abs(res["actions"]) <= 1.0)
    assert not res["failed"].any()
    if balances:    # PD and LQR hold the ball in the target region within 5 s
        assert res["in_target"][:, -50:].all()
    fresh = make()
    assert fresh.predict(np.zeros(4)).shape == (1, 2)


@pytest.mark.parametrize("cls, kwargs, field", [
    (PDConfig, {"overshoot": 1.5}, "overshoot"),
    (PDConfig, {"settling_time_s": 0.0}, "settling_time_s"),
    (LQRConfig, {"r_per_rad2": 0.0}, "r_per_rad2"),
    (LQRConfig, {"q_vel_per_m2_s2": -1.0}, "q_vel_per_m2_s2"),
    (LQRConfig, {"q_pos_per_m2": 0.0}, "q_pos_per_m2"),
])
def test_configs_validate(cls, kwargs, field):
    with pytest.raises(ValueError, match=field):
        cls(**kwargs)
