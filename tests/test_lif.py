"""LIF neuron: closed-form trajectory, integrate-and-fire limit, reset."""

import math

import pytest
import torch

from snnctl.snn.lif import LIFParams, LIFState, lif_closed_form, lif_init, lif_step


def _run(params, current, steps, v0=0.0):
    st = LIFState(torch.full((1,), v0, dtype=torch.float64))
    vs, spikes = [], []
    for _ in range(steps):
        st, s = lif_step(st, torch.full((1,), current, dtype=torch.float64), params)
        vs.append(st.v.item())
        spikes.append(bool(s.item()))
    return vs, spikes


@pytest.mark.parametrize("leak", [0.05, 0.2, 1.0])
def test_subthreshold_trajectory_matches_closed_form(leak):
    p = LIFParams(threshold=1e9, leak_rate_per_step=leak, v_rest=-0.2)
    vs, spikes = _run(p, current=0.7, steps=60, v0=0.3)
    exact = lif_closed_form(0.3, 0.7, torch.arange(1, 61), p)
    assert not any(spikes)
    assert torch.allclose(torch.tensor(vs, dtype=torch.float64), exact, rtol=0, atol=1e-12)


def test_spike_times_follow_closed_form_crossing():
    p = LIFParams(threshold=1.0, leak_rate_per_step=0.1, v_reset=0.0)
    vs, spikes = _run(p, current=0.3, steps=40)
    # From rest, v(t) = I/lam * (1 - exp(-lam t)); first crossing of the threshold:
    t_star = math.ceil(-math.log(1 - 1.0 * 0.1 / 0.3) / 0.1)
    first = spikes.index(True) + 1
    assert first == t_star
    # Periodic firing: after a reset the same interval repeats.
    times = [i + 1 for i, s in enumerate(spikes) if s]
    assert all(b - a == t_star for a, b in zip(times, times[1:]))
    assert vs[first - 1] == 0.0


def test_no_leak_reproduces_reference_integrate_and_fire():
    p = LIFParams.integrate_and_fire()
    assert p.gain == 1.0 and p.decay == 1.0
    g = torch.Generator().manual_seed(3)
    cur = torch.rand(200, 5, generator=g, dtype=torch.float64) * 0.6 - 0.1
    st = lif_init((5,), p, torch.float64)
    v_ref = torch.zeros(5, dtype=torch.float64)
    for t in range(200):
        st, s = lif_step(st, cur[t], p)
        v_ref = v_ref + cur[t]                 # the reference: v += dt*I (dt = 1)
        s_ref = v_ref > 0.5
        v_ref = torch.where(s_ref, torch.zeros_like(v_ref), v_ref)
        assert torch.equal(s, s_ref)
        assert torch.equal(st.v, v_ref)


def test_floor_and_batch_shape():
    p = LIFParams(v_floor=0.0)
    st = lif_init((3, 4), p)
    st, s = lif_step(st, torch.full((3, 4), -5.0), p)
    assert st.v.shape == (3, 4) and torch.all(st.v == 0.0) and not s.any()


@pytest.mark.parametrize("bad", [dict(leak_rate_per_step=-1.0), dict(dt_steps=0.0),
                                 dict(threshold=math.nan), dict(v_reset=-1.0, v_floor=0.0)])
def test_invalid_params_raise(bad):
    with pytest.raises(ValueError):
        LIFParams(**bad)
