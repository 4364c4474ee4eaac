"""The trajectory records what the controller saw and did: on ``task=robust`` (a Smith-predicted
state, potential-based rewards, 3-step holds) the recorded ``state_x/y`` are the states the
networks were given at each decision and ``reward_x/y`` the rewards their rule received."""

from __future__ import annotations

import numpy as np
from hydra import compose, initialize_config_dir

from snnctl.cli.schemas import CONF_DIR, build_spec, register_schemas
from snnctl.loop.core import ClosedLoop, LoopOptions, Recorder
from snnctl.physics import decision as dp
from snnctl.plants import plant_of
from snnctl.runs.session import build_controller, kind_of

STEPS = 1100


def robust_spec():
    register_schemas()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["task=robust", "plant=turbulent",
                                           f"steps={STEPS}", "plots=false"])
    return build_spec(cfg)


def test_the_recorded_state_and_reward_are_the_networks_and_the_rules():
    spec = robust_spec()
    plant, kind = plant_of(spec), kind_of(spec)
    ctrl = build_controller(spec)
    given, delivered = [], []
    ctrl.network.register_forward_pre_hook(
        lambda module, args: given.append(args[0].numpy().copy()))
    inner = ctrl.rule.reward

    def reward(r, mask=None, terminal=None, discount=None):
        delivered.append((np.array(r, dtype=np.float64), np.array(mask, dtype=bool),
                          terminal is not None))
        return inner(r, mask, terminal=terminal, discount=discount)

    ctrl.rule.reward = reward
    rows = Recorder()
    env = plant.make_env(None)
    loop = ClosedLoop.start(env, ctrl, kind, plant, LoopOptions(steps=STEPS), spec.seed, [rows])
    loop.run()
    t = rows.arrays()
    decided = np.flatnonzero(t["decided"])
    assert len(decided) == len(given) > STEPS // spec.task.hold_steps // 2
    recorded = np.stack([t["state_x"][decided], t["state_y"][decided]], axis=1)
    np.testing.assert_array_equal(recorded, np.stack(given))
    # The state is the predicted one, not what the raw observation of the row gives.
    raw = dp.discretise(np.stack([t["obs_x_m"], t["obs_y_m"]], 1) - np.asarray(
        spec.plant.target_m), np.stack([t["obs_vx_m_s"], t["obs_vy_m_s"]], 1), spec.task)
    assert np.count_nonzero(raw[decided] != recorded) > len(decided) // 10
    # Each hold's rewards, summed with gamma^i, are what the rule received at the next
    # decision (or at the episode's end).
    gamma = spec.controller_config.td_discount
    reward = np.stack([t["reward_x"], t["reward_y"]], axis=1)
    new_episode = np.concatenate([[True], t["episode"][1:] != t["episode"][:-1]])
    ends = [(d, False) for d in decided if not new_episode[d]]
    ends += [(i + 1, True) for i in np.flatnonzero(t["failed"])]
    starts = list(decided)
    checked = 0
    for (end, terminal), (r, mask, is_terminal) in zip(sorted(ends), delivered):
        start = max(s for s in starts if s < end)
        expect = sum(gamma ** i * reward[start + i] for i in range(end - start))
        assert is_terminal == terminal
        np.testing.assert_allclose(r[mask], expect[mask], rtol=1e-12, atol=0)
        checked += int(mask.sum())
    assert checked > STEPS // 4
    # A step the protective reflex overrode is not credited (NaN); every other one is.
    reflex = np.stack([t["reflex_x"], t["reflex_y"]], axis=1).astype(bool)
    assert np.isfinite(reward[~reflex]).all() and np.isnan(reward[reflex]).all()
    assert np.any(reward[~reflex] != np.stack([t["env_reward_x"], t["env_reward_y"]], 1)[~reflex])
