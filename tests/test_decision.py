"""The paper's per-axis decision problem: discretiser, reward table, decoder."""

import numpy as np
import pytest

from snnctl.envs.decision import (DecisionParams, axis_reward, correct_action, decode_action,
                                  discretise)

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
