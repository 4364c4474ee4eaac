"""The decision problem as a family: the sliding encoder, graded and level decoders,
the potential-based reward, the Smith predictor, holds with semi-MDP credit, bad tasks."""

import copy
import math

import numpy as np
import pytest
import torch
from conftest import drive, restored

from snnctl.cli.schemas import preset
from snnctl.controllers.bdm_snn import BDMSNNController
from snnctl.envs import BallOnPlateEnv, BallOnPlateVectorEnv, PlantParams
from snnctl.metrics import time_to_target_s
from snnctl.physics import decision as dp
from snnctl.physics.observer import command_model_init, command_model_step, predict_ahead
from snnctl.physics.plant import StepNoise, initial_state, plant_step
from snnctl.snn import BDMSNNConfig
from snnctl.tasks.plate import PlateTask

ROBUST = preset("task", "robust")
ROBUST_V1 = preset("task", "robust_v1")
"""The graded design (task=robust before docs/results/design.md)."""


@pytest.mark.parametrize("field, value, match", [
    ("sliding_edges_m", (0.002, 0.002, 0.01), "sliding_edges_m"),       # an empty bin
    ("sliding_edges_m", (-0.001, 0.01), "sliding_edges_m"),
    ("sliding_lambda_s", -0.1, "sliding_lambda_s"),
    ("hold_steps", 0, "hold_steps"),
    ("tilt_bins_rad", (0.01, 0.02), "tilt_bins_rad"),                    # not one per bin
    ("tilt_levels_rad", (0.01, -0.01), "tilt_levels_rad"),
    ("encoder", "grid", "encoder"),
    ("potential_scale_m", float("nan"), "potential_scale_m"),
    ("potential_lead_steps", -1, "potential_lead_steps"),
    ("potential_lead_steps", 1.5, "potential_lead_steps"),
    ("tilt_gains_rad_m", (0.0,), "tilt_gains_rad_m"),
    ("reflex_decel_m_s2", 0.0, "reflex_decel_m_s2"),
    ("reflex_edge_m", -0.01, "reflex_edge_m"),
])
def test_a_task_that_makes_no_sense_names_the_field(field, value, match):
    kw = {"decoder": "levels"} if field == "tilt_levels_rad" else {}
    base = ROBUST_V1 if field == "tilt_bins_rad" else ROBUST    # (the graded decoder's field)
    with pytest.raises(ValueError, match=match):
        base.replace(**kw, **{field: value})


def test_tilts_beyond_the_plate_and_mismatched_decoders_are_refused():
    with pytest.raises(ValueError, match="tilt_bins_rad.*max_tilt_rad"):
        PlateTask(PlantParams(max_tilt_rad=0.05), ROBUST_V1)
    with pytest.raises(ValueError, match="tilt_limit_rad.*max_tilt_rad"):
        PlateTask(PlantParams(max_tilt_rad=0.05), ROBUST)
    with pytest.raises(ValueError, match="reflex_tilt_rad.*max_tilt_rad"):
        PlateTask(PlantParams(max_tilt_rad=0.05), ROBUST.replace(tilt_limit_rad=0.05))
    with pytest.raises(ValueError, match="reflex_edge_m.*inside the plate"):
        PlateTask(PlantParams(half_width_m=0.06, init_pos_max_m=0.04), ROBUST)
    with pytest.raises(ValueError, match="decoder='proportional' needs encoder='sliding'"):
        dp.DecisionParams(decoder="proportional")
    with pytest.raises(ValueError, match="decoder='graded' needs encoder='sliding'"):
        dp.DecisionParams(decoder="graded")
    with pytest.raises(ValueError, match="decoder='sign'.*encoder='regions'"):
        ROBUST.replace(decoder="sign")


def test_sliding_states_are_the_sign_and_bin_of_sigma():
    lam = ROBUST.sliding_lambda_s
    edges = np.asarray(ROBUST.sliding_edges_m)
    nb = len(edges) + 1
    assert ROBUST.n_states == 2 * nb and ROBUST.n_actions == 2
    sigma = np.array([-0.5, -0.015, -0.005, -0.0001, 0.0, 0.002, 0.0021, 0.03])
    s = dp.discretise(sigma, np.zeros_like(sigma), ROBUST)      # v = 0: sigma = e exactly
    assert np.array_equal(dp.discretise(sigma - lam * 0.25, np.full_like(sigma, 0.25), ROBUST)
                          [[0, 1, 3, 7]], s[[0, 1, 3, 7]])       # and v moves it by lam * v
    expected_bin = np.searchsorted(edges, np.abs(sigma))      # an edge falls in the lower bin
    assert np.array_equal(s % nb, expected_bin)
    assert np.array_equal(s < nb, sigma < 0)
    assert np.array_equal(dp.correct_action(s, ROBUST), (sigma < 0).astype(int))


def test_graded_and_level_decoders():
    nb = len(ROBUST_V1.sliding_edges_m) + 1
    states = np.arange(ROBUST_V1.n_states)
    for a, sign in ((0, -1.0), (1, 1.0)):
        tilt = dp.decode_action(np.full_like(states, a), states, ROBUST_V1)
        assert np.allclose(tilt, sign * np.asarray(ROBUST_V1.tilt_bins_rad)[states % nb])
    levels = ROBUST_V1.replace(decoder="levels", tilt_levels_rad=(-0.02, 0.0, 0.02))
    assert levels.n_actions == 3
    assert np.allclose(dp.decode_action(np.array([0, 1, 2]), np.array([3, 3, 9]), levels),
                       [-0.02, 0.0, 0.02])
    with pytest.raises(ValueError, match="levels"):
        dp.correct_action(states, levels)


def test_the_proportional_decoder_sizes_the_chosen_direction_by_the_continuous_sigma():
    k, limit = ROBUST.tilt_gains_rad_m[0], ROBUST.tilt_limit_rad
    assert ROBUST.n_actions == 2 and ROBUST.needs_sigma
    sigma = np.array([-0.02, -0.001, 0.0, 0.0004, 0.05])
    states = dp.discretise(sigma, np.zeros_like(sigma), ROBUST)
    for a, sign in ((0, -1.0), (1, 1.0)):
        tilt = dp.decode_action(np.full_like(states, a), states, ROBUST, sigma)
        assert np.allclose(tilt, sign * np.minimum(k * np.abs(sigma), limit))
    assert np.array_equal(dp.correct_action(states, ROBUST), (sigma < 0).astype(int))
    with pytest.raises(ValueError, match="needs sigma_m"):
        dp.decode_action(states, states, ROBUST)
    two = ROBUST.replace(tilt_gains_rad_m=(4.0, 16.0))        # the direction and the gain
    assert two.n_actions == 4
    assert np.allclose(dp.action_gains_rad_m(two), [-16.0, -4.0, 4.0, 16.0])
    assert np.allclose(dp.decode_action(np.arange(4), np.zeros(4, int), two,
                                        np.full(4, 0.001)), [-0.016, -0.004, 0.004, 0.016])
    with pytest.raises(ValueError, match="correct_action has no reference"):
        dp.correct_action(states, two)
    with pytest.raises(ValueError, match="tilt_gains_rad_m"):
        ROBUST.replace(tilt_gains_rad_m=(16.0, 4.0))


def test_the_task_decodes_with_the_sigma_of_the_observation_it_acts_on():
    plant = PlantParams(delay_steps=0)
    task = PlateTask(plant, ROBUST.replace(predict_delay=False, potential_lead_steps=0))
    task.reset(1)
    obs = np.array([[0.004, -0.003, -0.01, 0.02]])
    states, _ = task.encode(obs)
    sigma = obs[:, :2] + ROBUST.sliding_lambda_s * obs[:, 2:]
    cmd = task.act(np.array([[0, 1]]), states, np.ones(1, bool))
    want = np.array([-1.0, 1.0]) * np.minimum(ROBUST.tilt_gains_rad_m[0] * np.abs(sigma[0]),
                                              ROBUST.tilt_limit_rad)
    assert np.allclose(cmd[0] * plant.max_tilt_rad, want)


def test_the_potential_lead_lets_a_decisions_own_command_reach_its_reward():
    """With a lead of n periods the potential is the state's predicted n periods further with
    the newest command held: it depends on the command just sent; without, it does not."""
    plant = PlantParams()
    obs = np.array([[0.01, -0.004, 0.02, -0.01]])
    phis = {}
    for lead in (0, 2):
        for cmd in (-0.05, 0.05):
            task = PlateTask(plant, ROBUST.replace(potential_lead_steps=lead))
            task.reset(1)
            task.encode(obs)
            task.act(np.array([[1, 1]]), np.zeros((1, 2), int), np.ones(1, bool))
            task.commands = task.commands._replace(
                queue_rad=np.full_like(task.commands.queue_rad, cmd))
            phis[lead, cmd] = task.encode(obs)[1]
    assert np.array_equal(phis[0, -0.05], phis[0, 0.05])
    assert np.all(phis[2, -0.05] != phis[2, 0.05])
    p, v = predict_ahead(obs[:, :2], obs[:, 2:], task.commands, plant, lead_steps=2)
    assert np.allclose(phis[2, 0.05], dp.potential(p, v, task.decision))
    with pytest.raises(ValueError, match="potential_lead_steps.*predict_delay"):
        ROBUST.replace(predict_delay=False)


def test_the_reflex_overrides_a_ball_about_to_leave_and_its_decisions_are_not_credited():
    d = ROBUST
    a = d.reflex_decel_m_s2
    pos = np.array([0.0, 0.06, 0.06, 0.08, -0.05, -0.09])
    vel = np.array([0.0, 0.0, 0.2, -0.05, -0.2, 0.3])
    tilt = dp.reflex_tilt(pos, vel, d)
    stop = pos + vel * np.abs(vel) / (2 * a)
    acts = np.abs(stop) > d.reflex_edge_m
    assert acts.tolist() == [False, False, True, True, True, False]
    assert np.array_equal(tilt[acts], -np.sign(stop[acts]) * d.reflex_tilt_rad)
    assert np.isnan(tilt[~acts]).all()
    assert np.isnan(dp.reflex_tilt(pos, vel, d.replace(reflex_edge_m=0.0))).all()
    # Through the controller: the x axis is overridden, its decision is recorded and not
    # credited; y is the network's.
    env = BallOnPlateVectorEnv(num_envs=1, decision=d, init_pos_m=(0.09, 0.0),
                               init_vel_m_s=(0.1, 0.0))
    c = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=1)
    c.reset(1)
    obs, _ = env.reset(seed=0)
    cmd = c.predict(obs)
    rec = c.last_step()
    assert rec["reflex"].tolist() == [[True, False]]
    assert cmd[0, 0] * env.params.max_tilt_rad == pytest.approx(-d.reflex_tilt_rad)
    assert c._credit.tolist() == [False, True]
    no_reflex = BDMSNNController(env.params, d.replace(reflex_edge_m=0.0), BDMSNNConfig())
    no_reflex.reset(1)
    no_reflex.predict(obs)
    assert "reflex" not in no_reflex.last_step()


def test_potential_reward_telescopes_and_ends_at_zero():
    g = 0.9
    cfg = ROBUST.replace(potential_clip=0.0)                  # unclipped: exact telescoping
    e = np.array([0.04, 0.03, 0.02, 0.012])
    v = np.array([-0.5, -0.5, -0.4, -0.3])
    phi = dp.potential(e, v, cfg)
    assert np.allclose(phi, -np.abs(e + cfg.potential_lambda_s * v) / cfg.potential_scale_m)
    f = dp.potential_reward(phi[:-1], phi[1:], np.zeros(3, bool), cfg, g)
    assert sum(g ** i * f[i] for i in range(3)) == pytest.approx(g ** 3 * phi[3] - phi[0])
    # Phi(terminal) = 0, the fail penalty on top; the bound holds.
    out = dp.potential_reward(phi[:1], phi[1:2], np.array([True]), cfg, g)
    assert out[0] == pytest.approx(-phi[0] - cfg.penalty_fail)
    clipped = dp.potential_reward(np.array([-50.0]), np.array([0.0]), np.array([False]),
                                  ROBUST, g)
    assert clipped[0] == ROBUST.potential_clip


def test_the_smith_predictor_forecasts_the_state_when_the_command_acts():
    """On a plate without noise, the prediction over the command delay is a far better
    forecast of the ball when a new command takes effect than the current state."""
    params = PlantParams(delay_steps=3, pos_noise_std_m=0.0, pos_quant_m=0.0,
                         servo_deadband_rad=0.0, rolling_resistance=0.0, viscous_friction=0.0)
    rng = np.random.default_rng(0)
    state = initial_state(params, rng, 1, init_pos_m=np.array([[0.03, -0.02]]),
                          init_vel_m_s=np.array([[-0.1, 0.05]]))
    cmds = command_model_init(params, 1)
    noise = StepNoise(np.zeros((1, 2)), np.zeros((1, 2)))
    history = []
    for k in range(40):
        cmd = np.array([[0.01 * math.sin(k / 5), -0.008]])
        p, v = predict_ahead(state.pos_m, state.vel_m_s, cmds, params)
        history.append((state.pos_m.copy(), p))
        state = plant_step(state, cmd, params, noise)
        cmds = command_model_step(cmds, cmd, params)
    d = params.delay_steps
    pred_err = [np.abs(history[k][1] - history[k + d][0]).max() for k in range(5, 37)]
    naive_err = [np.abs(history[k][0] - history[k + d][0]).max() for k in range(5, 37)]
    assert max(pred_err) < 2e-4 and np.mean(naive_err) > 10 * np.mean(pred_err)


def _hold_controller(hold, **cfg):
    task = dp.DecisionParams(hold_steps=hold)
    c = BDMSNNController(PlantParams(), task, BDMSNNConfig(**cfg), seed=3)
    c.reset(1)
    return c


def test_a_decision_holds_its_action_and_its_rewards_sum_with_the_discount():
    c = _hold_controller(3, baseline="none", tau_dopamine_decisions=0.0)
    g = c.config.td_discount
    obs = np.array([[0.05, -0.06, 0.0, 0.0]])
    info = {"t_s": np.array([0.02])}
    rewards = [np.array([[0.5, -1.0]]), np.array([[1.0, 1.0]]), np.array([[-0.5, 0.5]])]
    acts = []
    for r in rewards:
        acts.append(c.predict(obs))
        c.observe(obs, r, info, np.array([False]))
    assert all(np.array_equal(a, acts[0]) for a in acts)        # held for 3 steps
    assert float(c.network.visits.sum()) == 2                   # one decision per network
    c.predict(obs)                                              # the hold ends: delivered
    assert float(c.network.visits.sum()) == 4
    expected = sum(g ** i * rewards[i][0] for i in range(3))
    assert np.allclose(c.rule.dopamine.numpy(), expected, rtol=1e-6)


def test_semi_mdp_credit_discounts_the_next_value_by_gamma_to_the_hold():
    c = _hold_controller(3, baseline="td")
    g = c.config.td_discount
    obs = np.array([[0.05, -0.06, 0.0, 0.0]])
    s0 = c.states(obs)[0]
    c.rule.baseline.fill_(0.25)
    for _ in range(3):
        c.predict(obs)
        c.observe(obs, np.array([[1.0, 1.0]]), {"t_s": np.array([0.02])}, np.array([False]))
    c.predict(obs)                                   # settles with V(s') = 0.25 at gamma^3
    R = 1 + g + g * g
    td = (1 - g) * R + g ** 3 * 0.25 - 0.25
    v = c.rule.baseline.numpy()
    for axis in range(2):
        assert v[axis, s0[axis]] == pytest.approx(0.25 + c.config.baseline_rate * td, rel=1e-5)


def test_state_dict_in_the_middle_of_a_hold_continues_bit_for_bit(tmp_path):
    env = BallOnPlateVectorEnv(num_envs=2, decision=ROBUST, init_pos_min_m=0.03)
    c = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=4)
    c.reset(2)
    obs, _ = env.reset(seed=5)
    obs, _ = drive(c, env, obs, 40)                 # (hold 1: 40 decisions)
    copy_ = restored(c)
    env2 = copy.deepcopy(env)
    _, a = drive(c, env, obs, 30)
    _, b = drive(copy_, env2, obs, 30)
    assert np.array_equal(a, b)


def test_the_robust_task_online_from_fresh_weights_reaches_the_target_under_turbulence():
    env = BallOnPlateEnv(decision=ROBUST, turbulence_rate_hz=0.5, turbulence_std_m_s=0.05)
    c = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=2)
    c.reset(1)
    obs, _ = env.reset(seed=21)
    inside, t = [], []
    for k in range(5000):
        if k % 100 == 0 and k and time_to_target_s(np.array(inside), np.array(t), 1.0, 50.0):
            break
        obs, _, term, trunc, info = env.step(c.predict(obs[None])[0])
        c.observe(obs[None], info["axis_reward"][None], {"t_s": np.array([info["t_s"]])},
                  np.array([term]))
        inside.append(bool(info["in_target"]))
        t.append(k * env.params.control_period_s)
        if term:
            obs, _ = env.reset()
            c.reset(1)
    assert time_to_target_s(np.array(inside), np.array(t), 1.0, 50.0) is not None


def test_both_rules_run_the_robust_task_without_nan():
    env = BallOnPlateVectorEnv(num_envs=4, decision=ROBUST)
    for rule in ("snnctl", "braincog"):
        c = BDMSNNController(env.params, env.decision, BDMSNNConfig(rule=rule), seed=1)
        c.reset(4)
        obs, _ = env.reset(seed=1)
        drive(c, env, obs, 300)
        for t in list(c.network.state_dict().values()) + list(c.rule.state_dict().values()):
            if t.is_floating_point():
                assert torch.isfinite(t).all()


@pytest.mark.parametrize("task", ["robust", "robust_v1"])
def test_a_ball_at_rest_against_the_rim_is_brought_back(task):
    """A disturbance that leaves the ball at rest near the rim (85 mm out on both axes, on a
    turbulent plate): fresh networks of ``task=robust`` bring it back to the centre and keep
    it on the plate on 8 of 8 seeds (the reflex starts it rolling, the networks take over),
    where ``task=robust_v1``, without the reflex, drops it."""
    d = preset("task", task)
    plant = preset("plant", "turbulent")
    env = BallOnPlateVectorEnv(num_envs=8, decision=d, params=plant.replace(
        init_pos_m=(0.085, -0.085), init_vel_m_s=(0.0, 0.0)), max_episode_steps=None)
    c = BDMSNNController(env.params, env.decision, BDMSNNConfig(), seed=3)
    c.reset(8)
    obs, _ = env.reset(seed=11)
    falls = np.zeros(8)
    near = np.zeros(8, dtype=bool)
    for k in range(250):                                          # 5 s
        obs, _, term, _, info = env.step(c.predict(obs))
        c.observe(obs, info["axis_reward"], info, term)
        falls += term
        if k >= 200:
            near |= np.hypot(*info["pos_m"].T) < 0.02
    if task == "robust":
        assert falls.sum() == 0 and near.all()
    else:
        assert falls.sum() > 0
