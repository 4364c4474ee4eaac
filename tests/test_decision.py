"""The paper's per-axis decision problem: discretiser, reward table, decoder."""

import numpy as np
import pytest

from snnctl.physics.decision import (
    FAR_NEG,
    FAR_POS,
    TARGET,
    DecisionParams,
    axis_reward,
    correct_action,
    decode_action,
    discretise,
    region,
)

P9 = DecisionParams()
P10 = DecisionParams(state_space=10)
V = 0.05  # m/s, well outside the velocity dead band


@pytest.mark.parametrize("e, v, state", [
    (-0.07, +V, 0),   # far-, moving toward the target
    (-0.07, -V, 1),   # far-, moving away
    (-0.07, 0.0, 1),  # at rest counts as away
    (-0.02, +V, 2),   # near-, toward
    (-0.02, -V, 3),   # near-, away
    (0.005, +V, 4),   # target
    (-0.005, -V, 4),  # target
    (0.02, -V, 5),    # near+, toward
    (0.02, +V, 6),    # near+, away
    (0.07, -V, 7),    # far+, toward
    (0.07, +V, 8),    # far+, away
    (0.07, -0.001, 8),  # inside the velocity dead band: away
    (0.04, -V, 5),    # on the near/far boundary: near
    (0.01, -V, 4),    # on the target/near boundary: target
])
def test_nine_states(e, v, state):
    assert discretise(np.array(e), np.array(v), P9) == state


def test_all_nine_and_ten_states_reached():
    e = np.array([-0.07, -0.07, -0.02, -0.02, 0.0, 0.0, 0.02, 0.02, 0.07, 0.07])
    v = np.array([V, -V, V, -V, -V, V, -V, V, -V, V])
    np.testing.assert_array_equal(discretise(e, v, P10), np.arange(10))
    s9 = discretise(e, v, P9)
    np.testing.assert_array_equal(np.unique(s9), np.arange(9))


@pytest.mark.parametrize("prev, e, failed, reward", [
    (0.005, 0.004, False, 1.0),     # in target
    (0.003, 0.008, False, 1.0),     # in target even when drifting
    (0.03, 0.02, False, 0.5),       # near, closer
    (0.02, 0.03, False, -0.5),      # near, farther
    (0.06, 0.05, False, 0.5),       # far, closer
    (0.05, 0.06, False, -1.0),      # far, farther
    (-0.05, -0.06, False, -1.0),    # far on the other side, farther
    (0.05, 0.05, False, -1.0),      # far, not closer
    (0.09, 0.11, True, -5.0),       # left the plate
])
def test_reward_table(prev, e, failed, reward):
    assert axis_reward(np.array(prev), np.array(e), np.array(failed), P9) == reward


P_MARGIN = DecisionParams(progress_margin_m=0.001, reward_still=0.1)


@pytest.mark.parametrize("prev, e, reward", [
    (0.0300, 0.0295, 0.1),      # near, |e| changed by less than the margin: still
    (0.0300, 0.0305, 0.1),      # near, drifting out by less than the margin: still
    (0.0300, 0.0280, 0.5),      # near, closer by more than the margin
    (0.0300, 0.0320, -0.5),     # near, farther by more than the margin
    (0.0600, 0.0620, -1.0),     # far, farther by more than the margin
    (0.0050, 0.0052, 1.0),      # in target: the margin does not apply
])
def test_reward_progress_margin(prev, e, reward):
    assert axis_reward(np.array(prev), np.array(e), np.array(False), P_MARGIN) == reward


# Braking term: a = 0.05 m/s^2, dt = 0.02 s. At |e| = 0.03 m the ball can still stop before
# the target (|e| - d_target = 0.02 m) from v < sqrt(2 * 0.05 * 0.02) = 0.0447 m/s, i.e. a step
# closer by less than 0.894 mm.
P_BRAKE = DecisionParams(brake_decel_m_s2=0.05, brake_step_s=0.02, penalty_overspeed=0.7)


@pytest.mark.parametrize("prev, e, reward", [
    (0.0305, 0.0300, 0.5),      # 25 mm/s approach: can stop, toward reward
    (0.0315, 0.0300, -0.7),     # 75 mm/s approach: too fast to stop, penalised
    (-0.0315, -0.0300, -0.7),   # the same on the negative side
    (0.0300, 0.0315, -0.5),     # moving away: the ordinary away penalty
    (0.0150, 0.0080, 1.0),      # entered the target: target reward whatever the speed
])
def test_reward_brake_term(prev, e, reward):
    assert axis_reward(np.array(prev), np.array(e), np.array(False), P_BRAKE) == reward


def test_reward_terms_off_by_default_keep_the_table():
    base = DecisionParams()
    assert base.progress_margin_m == 0.0 and base.brake_decel_m_s2 == 0.0
    prev = np.array([0.0315, 0.0300, 0.05])
    e = np.array([0.0300, 0.0300, 0.05])
    np.testing.assert_array_equal(axis_reward(prev, e, np.array(False), base), [0.5, -0.5, -1.0])


@pytest.mark.parametrize("bad", [dict(brake_step_s=0.0), dict(progress_margin_m=-0.001),
                                 dict(brake_decel_m_s2=float("inf"))])
def test_reward_term_fields_validated(bad):
    with pytest.raises(ValueError):
        DecisionParams(**bad)


def test_decoder_signs_and_magnitudes():
    states = np.array([0, 2, 4, 5, 7])
    tilt_plus = decode_action(np.ones(5, dtype=int), states, P9)
    np.testing.assert_allclose(tilt_plus, [0.015, 0.006, 0.003, 0.006, 0.015])
    np.testing.assert_allclose(decode_action(np.zeros(5, dtype=int), states, P9), -tilt_plus)


def test_correct_action_pushes_toward_target():
    s = np.arange(9)
    np.testing.assert_array_equal(correct_action(s, P9), [1, 1, 1, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(correct_action(np.arange(10), P10)[4:6], [1, 0])


@pytest.mark.parametrize("bad", [dict(state_space=8), dict(d_target_m=0.05),
                                 dict(reward_target=float("nan")), dict(tilt_far_rad=-1.0)])
def test_bad_decision_params(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        DecisionParams(**bad)


def reward_as_written(prev_error_m: np.ndarray, error_m: np.ndarray, failed: np.ndarray,
                      params: DecisionParams) -> np.ndarray:
    """The reward's definition term by term, every term computed everywhere (the form
    axis_reward had before its table lookups and skipped terms)."""
    e = np.asarray(error_m, dtype=np.float64)
    reg = region(e, params)
    change = np.abs(e) - np.abs(np.asarray(prev_error_m, dtype=np.float64))
    closer = change < 0
    still = (np.abs(change) <= params.progress_margin_m) & (params.progress_margin_m > 0)
    far = (reg == FAR_NEG) | (reg == FAR_POS)
    away_penalty = np.where(far, params.penalty_away_far, params.penalty_away_near)
    speed_m_s = -change / params.brake_step_s
    margin_m = np.maximum(np.abs(e) - params.d_target_m, 0.0)
    overspeed = (closer & (params.brake_decel_m_s2 > 0)
                 & (speed_m_s ** 2 > 2.0 * params.brake_decel_m_s2 * margin_m))
    toward = np.where(overspeed, -params.penalty_overspeed, params.reward_toward)
    moving = np.where(closer, toward, -away_penalty)
    r = np.where(reg == TARGET, params.reward_target,
                 np.where(still, params.reward_still, moving))
    return np.where(np.broadcast_to(failed, e.shape), -params.penalty_fail, r)


@pytest.mark.parametrize("params", [P9, P10, P_MARGIN, P_BRAKE,
                                    DecisionParams(progress_margin_m=0.0005, reward_still=0.2,
                                                   brake_decel_m_s2=0.2, penalty_away_far=2.0)])
def test_reward_equals_its_definition_everywhere(params):
    """The table-lookup reward equals the term-by-term definition, value for value, on errors
    around every threshold, steps of every size and failed plates."""
    rng = np.random.default_rng(0)
    thresholds = np.array([-params.d_near_m, -params.d_target_m, params.d_target_m,
                           params.d_near_m])
    e = np.concatenate([rng.uniform(-0.1, 0.1, 4000), np.repeat(thresholds, 50)])
    e = np.concatenate([e, np.nextafter(thresholds, 1.0), np.nextafter(thresholds, -1.0)])
    prev = e + rng.choice([-1.0, 1.0], e.size) * rng.choice([0.0, 1e-4, 5e-4, 2e-3, 1e-2],
                                                              e.size)
    e, prev = e.reshape(-1, 2), prev.reshape(-1, 2)
    failed = rng.random((e.shape[0], 1)) < 0.1
    got = axis_reward(prev, e, failed, params)
    np.testing.assert_array_equal(got, reward_as_written(prev, e, failed, params))
    assert len(np.unique(got)) >= 4


def test_large_arrays_bin_as_searchsorted():
    """Past SEARCH_MAX_SIZE the bins come from threshold comparisons: the same as
    searchsorted, at every threshold, its neighbours, infinities and NaN."""
    from snnctl.physics import decision as dp

    t = dp._tables(P10)
    rng = np.random.default_rng(1)
    special = np.concatenate([t.e_thr, np.nextafter(t.e_thr, 1), np.nextafter(t.e_thr, -1),
                              t.v_thr, np.nextafter(t.v_thr, 1), np.nextafter(t.v_thr, -1),
                              [0.0, -0.0, np.inf, -np.inf, np.nan]])
    x = np.concatenate([special, rng.uniform(-0.1, 0.1, 1000)]).reshape(-1, 2)
    assert x.size > dp.SEARCH_MAX_SIZE
    for thresholds in (t.e_thr, t.v_thr):
        np.testing.assert_array_equal(dp._count_below(thresholds, x),
                                      thresholds.searchsorted(x))
    assert discretise(x, x, P10).dtype == np.int64
