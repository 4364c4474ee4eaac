"""The compiled plate (physics, sensor, observer, noise draws) against its NumPy twins: equal bit
for bit.

The kernels perform the twins' floating-point operations in the same order, and numba's
``math.sin`` and ``np.sin`` agree bit for bit on float64 (no difference in 8 million samples
on the development machine; a platform where they differ fails here instead of drifting
silently), so the comparison is of the raw bytes, the sign of a zero included.
"""

import subprocess
import sys

import numpy as np
import pytest

from snnctl.common.jit import UNAVAILABLE
from snnctl.envs import BallOnPlateVectorEnv, PlantParams
from snnctl.physics.compiled import PARALLEL_MIN_PLATES, numpy_twins
from snnctl.physics.observer import (
    observer_init,
    observer_reset,
    observer_update,
    observer_update_reference,
)
from snnctl.physics.plant import (
    NoiseStreams,
    StepNoise,
    initial_state,
    measure,
    measure_reference,
    plant_step,
    plant_step_reference,
)

pytestmark = pytest.mark.skipif(UNAVAILABLE is not None, reason=f"no numba: {UNAVAILABLE}")

CONFIGS = {
    "default": {},
    "ideal": dict(servo_tau_s=0.0, servo_rate_rad_s=0.0, servo_deadband_rad=0.0,
                  delay_steps=0, viscous_friction=0.0, rolling_resistance=0.0),
    "linear": dict(nonlinear=False, delay_steps=3),
    "walls": dict(walls=True, wall_restitution=0.7),
    "friction map": dict(friction_map_amplitude=0.6, friction_map_seed=3),
    "vibration, offset": dict(vibration_amp_rad=0.002, vibration_freq_hz=7.0,
                              level_offset_rad=(0.004, 0.0), observer="lowpass"),
    "frictionless shell": dict(inertia_factor=2.0 / 3.0, viscous_friction=0.0,
                               rolling_resistance=0.0, servo_deadband_rad=0.0),
    "coarse sensor": dict(pos_noise_std_m=0.002, pos_quant_m=0.001, physics_dt_s=0.004),
}


def assert_bits_equal(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype, what
    assert a.tobytes() == b.tobytes(), f"{what}: {np.count_nonzero(a != b)} values differ"


def assert_states_equal(a, b, step):
    for name, x, y in zip(a._fields, a, b):
        assert_bits_equal(x, y, f"step {step}: {name}")


def run_both(params: PlantParams, batch: int, steps: int, seed: int = 0):
    """Kernel and twin side by side from the same start under the same commands and noise:
    a mix of held and jumping commands (servo at rest and moving), kicks, and plates that
    leave the plate (frozen afterwards) or bounce off its walls."""
    rng = np.random.default_rng(seed)
    start = initial_state(params, rng, batch, init_vel_m_s=rng.uniform(-0.3, 0.3, (batch, 2)))
    fast, ref = start, start
    obs_fast = obs_ref = observer_init(params, batch)
    cmd = rng.uniform(-0.12, 0.12, (batch, 2))  # beyond max_tilt_rad: exercises the clip
    failed_seen = 0
    for k in range(steps):
        jump = rng.random((batch, 1)) < 0.3
        cmd = np.where(jump, rng.uniform(-0.12, 0.12, (batch, 2)), cmd)
        kick = rng.standard_normal((batch, 2)) * 0.05 * (rng.random((batch, 1)) < 0.1)
        noise = StepNoise(kick_m_s=kick, meas_std_normal=rng.standard_normal((batch, 2)))
        fast = plant_step(fast, cmd, params, noise)
        ref = plant_step_reference(ref, cmd, params, noise)
        assert_states_equal(fast, ref, k)
        z = measure(fast, params, noise)
        assert_bits_equal(z, measure_reference(ref, params, noise), f"step {k}: measure")
        obs_fast = observer_update(obs_fast, z, cmd, params)
        obs_ref = observer_update_reference(obs_ref, z, cmd, params)
        assert_states_equal(obs_fast, obs_ref, k)
        failed_seen = max(failed_seen, int(fast.failed.sum()))
        if k == steps // 2:  # restart some observers mid-run
            mask = rng.random(batch) < 0.5
            obs_fast = observer_reset(obs_fast, params, mask)
            obs_ref = observer_reset(obs_ref, params, mask)
    return fast, failed_seen


@pytest.mark.parametrize("name", list(CONFIGS))
def test_kernel_equals_numpy_twin_bit_for_bit(name):
    params = PlantParams(**CONFIGS[name])
    final, failed = run_both(params, batch=6, steps=150)
    if params.walls:
        assert failed == 0 and np.all(np.abs(final.pos_m) <= params.half_width_m)
    else:
        assert failed > 0, "the run should make some plates fail (and freeze)"


def test_threaded_kernel_equals_numpy_twin_bit_for_bit():
    """A batch past PARALLEL_MIN_PLATES runs split over threads: the same numbers."""
    params = PlantParams(turbulence_rate_hz=1.0, friction_map_amplitude=0.3)
    run_both(params, batch=PARALLEL_MIN_PLATES + 3, steps=30, seed=4)


def test_plant_step_is_pure_and_checks_shapes():
    params = PlantParams()
    state = initial_state(params, np.random.default_rng(0), 3)
    before = [x.copy() for x in state]
    noise = StepNoise(np.zeros((3, 2)), np.zeros((3, 2)))
    plant_step(state, np.full((3, 2), 0.05), params, noise)
    for x, y in zip(before, state):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="cmd_rad"):
        plant_step(state, np.zeros((2, 2)), params, noise)
    with pytest.raises(ValueError, match="cmd_queue_rad"):
        plant_step(state, np.zeros((3, 2)), params.replace(delay_steps=2), noise)
    with pytest.raises(ValueError, match="kick_m_s"):
        plant_step(state, np.zeros((3, 2)), params, StepNoise(np.zeros(2), np.zeros(2)))


def test_plant_step_accepts_views_and_other_dtypes():
    """Strided, read-only and float32 inputs are copied into the kernel's layout."""
    params = PlantParams()
    state = initial_state(params, np.random.default_rng(0), 4)
    view = state._replace(pos_m=np.asfortranarray(state.pos_m),
                          vel_m_s=np.broadcast_to(np.float32(0.01), (4, 2)))
    noise = StepNoise(np.zeros((4, 2)), np.zeros((4, 2)))
    cmd = np.full((4, 2), 0.03, dtype=np.float32)[:, ::1]
    assert_states_equal(plant_step(view, cmd, params, noise),
                        plant_step_reference(view, cmd, params, noise), 0)


def vector_rollout(n: int, steps: int, **kwargs):
    """Everything a vector env returns over ``steps`` random steps (failures, truncations
    and next-step autoresets included), as one byte string per step."""
    venv = BallOnPlateVectorEnv(num_envs=n, max_episode_steps=30, **kwargs)
    obs, info = venv.reset(seed=7)
    rng = np.random.default_rng(5)
    rows, ends = [obs.tobytes()], np.zeros(2, dtype=int)
    for _ in range(steps):
        obs, reward, term, trunc, info = venv.step(rng.uniform(-1, 1, (n, 2)))
        rows.append(b"".join(np.ascontiguousarray(x).tobytes() for x in
                             (obs, reward, term, trunc, *info.values())))
        ends += term.sum(), trunc.sum()
    return rows, ends


@pytest.mark.parametrize("n", [5, PARALLEL_MIN_PLATES])
def test_env_on_kernels_equals_env_on_twins(n):
    """The fused batch period (noise, plant, sensor, observer in one kernel; threaded for the
    larger batch) gives what the public functions' NumPy twins give, step for step."""
    kwargs = dict(turbulence_rate_hz=3.0, vibration_amp_rad=0.001, observer="kalman")
    fast, ends = vector_rollout(n, 80, **kwargs)
    with numpy_twins():
        ref, _ = vector_rollout(n, 80, **kwargs)
    assert len(fast) == len(ref)
    for k, (x, y) in enumerate(zip(fast, ref)):
        assert x == y, f"step {k} differs"
    assert ends.min() > 0, "the run should cross failures and truncations"


def test_noise_streams_kernel_equals_twin():
    params = PlantParams(turbulence_rate_hz=4.0)
    fast = NoiseStreams(params, [np.random.default_rng(i) for i in range(3)], block=8)
    ref = NoiseStreams(params, [np.random.default_rng(i) for i in range(3)], block=8)
    active = np.random.default_rng(9).random((40, 3)) < 0.7
    for k, act in enumerate(active):
        a, b = fast.next(act), ref.next_reference(act)
        assert_states_equal(a, b, k)
        np.testing.assert_array_equal(fast._index, ref._index)


def test_batch_step_names_a_misshapen_array():
    venv = BallOnPlateVectorEnv(num_envs=3)
    venv.reset(seed=0)
    venv.batch.obs_state = venv.batch.obs_state._replace(started=np.ones(2, dtype=bool))
    with pytest.raises(ValueError, match="obs_state.started"):
        venv.step(np.zeros((3, 2)))


NO_NUMBA = r"""
import sys, warnings
sys.modules["numba"] = None  # the import fails as on a platform without numba
import numpy as np
import gymnasium as gym
import snnctl
from snnctl.common import jit
from snnctl.envs import ENV_ID
assert jit.UNAVAILABLE is not None
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    env = gym.make(ENV_ID, turbulence_rate_hz=2.0)
    obs, _ = env.reset(seed=3)
    rows = [obs]
    for a in np.random.default_rng(0).uniform(-1, 1, (60, 2)).astype(np.float32):
        obs, r, term, trunc, info = env.step(a)
        rows.append(np.concatenate([obs, info["pos_m"], [r]]))
mine = [str(w.message) for w in caught if "NumPy twins" in str(w.message)]
print(len(mine), mine[0] if mine else "")
print(np.concatenate(rows).tobytes().hex())
"""


def test_without_numba_the_numpy_twins_run_with_one_warning():
    import gymnasium as gym

    from snnctl.envs import ENV_ID

    out = subprocess.run([sys.executable, "-c", NO_NUMBA], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    count, message = out[0].split(" ", 1)
    assert count == "1" and "numba cannot be imported" in message
    env = gym.make(ENV_ID, turbulence_rate_hz=2.0)
    obs, _ = env.reset(seed=3)
    rows = [obs]
    for a in np.random.default_rng(0).uniform(-1, 1, (60, 2)).astype(np.float32):
        obs, r, term, trunc, info = env.step(a)
        rows.append(np.concatenate([obs, info["pos_m"], [r]]))
    assert out[1] == np.concatenate(rows).tobytes().hex()


def test_variants_prefer_the_faster_and_probe_the_other():
    """On a busy machine (threaded slower) the serial variant runs, the threaded one once every
    PROBE_EVERY calls; when the threaded one turns faster it takes over at its next probe."""
    from snnctl.physics.compiled import PROBE_EVERY, Variants

    v = Variants(serial="serial", threaded="threaded")
    cost = {"threaded": 1.0, "serial": 0.1}
    ran = []
    for _call in range(1, 3 * PROBE_EVERY + 1):
        name = v.kernels[v.pick()]
        ran.append(name)
        v.record(v.kernels.index(name), cost[name])
    assert ran[:2] == ["threaded", "serial"]  # each once first
    probes = [call for call, name in enumerate(ran, 1) if name == "threaded"][1:]
    assert probes == list(range(PROBE_EVERY, 3 * PROBE_EVERY + 1, PROBE_EVERY))
    cost["threaded"] = 0.01  # the other core is free again
    for _ in range(2 * PROBE_EVERY):
        which = v.pick()
        v.record(which, cost[v.kernels[which]])
    assert v.kernels[v.pick()] == "threaded"
