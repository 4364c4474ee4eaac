"""Helpers shared by the test modules."""

import numpy as np
import torch


def drive(ctl, env, obs, n):
    """``n`` closed-loop steps of controller ``ctl`` on vector env ``env`` from ``obs``, learning
    from each step's per-axis reward; returns (last observation, (n, B, 2) actions)."""
    acts = []
    for _ in range(n):
        a = ctl.predict(obs)
        acts.append(a)
        obs, _, term, _, info = env.step(a)
        ctl.observe(info["axis_reward"], info, term)
    return obs, np.array(acts)


def assert_same_learning_state(fast, reference, tol):
    """Two (network, rule) pairs after the same decisions and rewards: weights and eligibility
    equal within ``tol`` (summation order only), visits and noise positions exactly."""
    (fnet, frule), (rnet, rrule) = fast, reference
    for name in fnet.plastic:
        assert torch.allclose(fnet.plastic[name].weight, rnet.plastic[name].weight,
                              rtol=0, atol=tol)
    assert torch.allclose(frule.elig, rrule.elig, rtol=0, atol=tol)
    assert torch.equal(fnet.visits, rnet.visits) and torch.equal(fnet.noise_pos, rnet.noise_pos)
