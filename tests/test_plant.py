"""Physics of the simulated plate against closed-form solutions and invariants."""

import math

import numpy as np
import pytest

from snnctl.envs import BallOnPlateEnv, PlantParams
from snnctl.physics.plant import NoiseStreams, StepNoise, initial_state, plant_step

# A plate with every non-ideal term off: ideal servo, no delay, no noise, no friction.
IDEAL = dict(servo_tau_s=0.0, servo_rate_rad_s=0.0, servo_deadband_rad=0.0, delay_steps=0,
             pos_noise_std_m=0.0, pos_quant_m=0.0, viscous_friction=0.0,
             rolling_resistance=0.0)


def quiet(batch: int) -> StepNoise:
    return StepNoise(kick_m_s=np.zeros((batch, 2)), meas_std_normal=np.zeros((batch, 2)))


def run_constant_tilt(params: PlantParams, tilt_rad, steps: int, pos0=(0.0, 0.0)):
    state = initial_state(params, np.random.default_rng(0), 1,
                          init_pos_m=np.array([pos0]), init_vel_m_s=np.zeros((1, 2)))
    cmd = np.array([tilt_rad], dtype=float)
    traj = [state.pos_m[0].copy()]
    for _ in range(steps):
        state = plant_step(state, cmd, params, quiet(1))
        traj.append(state.pos_m[0].copy())
    return np.array(traj), state


@pytest.mark.parametrize("nonlinear", [True, False])
@pytest.mark.parametrize("kappa", [0.4, 2.0 / 3.0])
def test_constant_tilt_matches_closed_form(nonlinear, kappa):
    """From rest under a constant tilt: x(t) = 1/2 g sin(a)/(1+kappa) t^2 to 1e-4 relative."""
    alpha = (0.05, -0.03)
    params = PlantParams(**IDEAL, physics_dt_s=1e-5, control_period_s=0.02, half_width_m=10.0,
                         init_pos_max_m=0.08, inertia_factor=kappa, nonlinear=nonlinear)
    steps = 50  # 1 s
    traj, state = run_constant_tilt(params, alpha, steps)
    t = steps * params.control_period_s
    shape = np.sin(alpha) if nonlinear else np.asarray(alpha)
    expected = 0.5 * params.gravity_m_s2 * shape / (1 + kappa) * t * t
    np.testing.assert_allclose(state.pos_m[0], expected, rtol=1e-4)
    np.testing.assert_allclose(state.t_s[0], t, rtol=1e-12)


def test_level_plate_at_rest_stays_at_rest():
    params = PlantParams(pos_noise_std_m=0.0)
    traj, state = run_constant_tilt(params, (0.0, 0.0), 200, pos0=(0.03, -0.02))
    assert np.all(traj == np.array([0.03, -0.02]))
    assert np.all(state.vel_m_s == 0.0)


def test_rolling_resistance_dead_zone_holds_the_ball():
    """No motion from rest while |g sin(a)/(1+kappa)| <= mu_r g; motion just above it."""
    params = PlantParams(**{**IDEAL, "rolling_resistance": 0.002})
    threshold = math.asin(params.rolling_resistance * (1 + params.inertia_factor))
    _, held = run_constant_tilt(params, (0.95 * threshold, -0.95 * threshold), 100)
    assert np.all(held.pos_m == 0.0) and np.all(held.vel_m_s == 0.0)
    _, moved = run_constant_tilt(params, (1.05 * threshold, -1.05 * threshold), 100)
    assert moved.pos_m[0, 0] > 0 and moved.pos_m[0, 1] < 0


def test_viscous_friction_reaches_terminal_velocity():
    """With viscous loss c_v only, v -> g sin(a)/((1+kappa) c_v)."""
    params = PlantParams(**{**IDEAL, "viscous_friction": 2.0}, half_width_m=50.0)
    _, state = run_constant_tilt(params, (0.01, 0.0), 500)  # 10 s = 20 time constants
    v_inf = params.gravity_m_s2 * math.sin(0.01) / (1 + params.inertia_factor) / 2.0
    np.testing.assert_allclose(state.vel_m_s[0, 0], v_inf, rtol=2e-3)


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_command_takes_effect_exactly_delay_steps_later(delay):
    params = PlantParams(**{**IDEAL, "delay_steps": delay})
    state = initial_state(params, np.random.default_rng(0), 1, init_pos_m=np.zeros((1, 2)),
                          init_vel_m_s=np.zeros((1, 2)))
    cmd = np.array([[0.02, -0.01]])
    tilts = []
    for k in range(delay + 3):
        state = plant_step(state, cmd if k == 0 else np.zeros((1, 2)), params, quiet(1))
        tilts.append(state.tilt_rad[0].copy())
    tilts = np.array(tilts)
    # The command sent in period 0 drives the servo during period `delay` only.
    assert np.all(tilts[:delay] == 0.0)
    np.testing.assert_array_equal(tilts[delay], cmd[0])
    np.testing.assert_array_equal(tilts[delay + 1], 0.0)


def test_servo_reaches_63_percent_after_tau():
    tau = 0.03
    params = PlantParams(servo_tau_s=tau, servo_rate_rad_s=0.0, delay_steps=0,
                         control_period_s=tau, physics_dt_s=0.001, pos_noise_std_m=0.0)
    state = initial_state(params, np.random.default_rng(0), 1, init_pos_m=np.zeros((1, 2)))
    state = plant_step(state, np.array([[0.05, -0.02]]), params, quiet(1))
    np.testing.assert_allclose(state.tilt_rad[0], np.array([0.05, -0.02]) * (1 - math.exp(-1)),
                               rtol=1e-12)


def test_servo_rate_limit_and_dead_band():
    params = PlantParams(servo_tau_s=0.03, servo_rate_rad_s=2.0, delay_steps=0,
                         pos_noise_std_m=0.0, servo_deadband_rad=0.0005)
    state = initial_state(params, np.random.default_rng(0), 1, init_pos_m=np.zeros((1, 2)))
    # A large step is rate limited: at most rate * T per period.
    after = plant_step(state, np.array([[0.1, -0.1]]), params, quiet(1))
    limit = params.servo_rate_rad_s * params.control_period_s
    np.testing.assert_allclose(np.abs(after.tilt_rad[0]), limit, rtol=1e-9)
    # A command inside the dead band does not move the servo at all.
    small = plant_step(state, np.array([[0.0004, -0.0004]]), params, quiet(1))
    assert np.all(small.tilt_rad == 0.0)


def test_mirror_symmetry_x_to_minus_x():
    params = PlantParams(pos_noise_std_m=0.0)  # friction, lag, delay, nonlinear all on
    rng = np.random.default_rng(3)
    cmds = rng.uniform(-0.05, 0.05, size=(300, 1, 2))
    a = initial_state(params, rng, 1, init_pos_m=np.array([[0.04, -0.02]]),
                      init_vel_m_s=np.array([[0.1, 0.05]]))
    b = a._replace(pos_m=-a.pos_m, vel_m_s=-a.vel_m_s)
    for cmd in cmds:
        a = plant_step(a, cmd, params, quiet(1))
        b = plant_step(b, -cmd, params, quiet(1))
        np.testing.assert_array_equal(a.pos_m, -b.pos_m)
        np.testing.assert_array_equal(a.vel_m_s, -b.vel_m_s)


def test_walls_bounce_with_restitution_and_keep_the_ball():
    params = PlantParams(**IDEAL, walls=True, wall_restitution=0.5)
    state = initial_state(params, np.random.default_rng(0), 1, init_pos_m=np.array([[0.09, 0]]),
                          init_vel_m_s=np.array([[0.5, 0.0]]))
    speeds = []
    for _ in range(20):
        state = plant_step(state, np.zeros((1, 2)), params, quiet(1))
        assert abs(state.pos_m[0, 0]) <= params.half_width_m
        speeds.append(state.vel_m_s[0, 0])
    assert not state.failed[0]
    assert speeds[-1] == pytest.approx(-0.25)


def test_leaving_the_plate_fails_and_freezes():
    params = PlantParams(**IDEAL)
    state = initial_state(params, np.random.default_rng(0), 2,
                          init_pos_m=np.array([[0.095, 0.0], [0.0, 0.0]]),
                          init_vel_m_s=np.array([[0.5, 0.0], [0.0, 0.0]]))
    state = plant_step(state, np.zeros((2, 2)), params, quiet(2))
    assert state.failed.tolist() == [True, False]
    frozen = plant_step(state, np.zeros((2, 2)), params, quiet(2))
    np.testing.assert_array_equal(frozen.pos_m[0], state.pos_m[0])


def test_turbulence_impulse_statistics():
    """Poisson arrivals of rate lambda: mean kicks per period = lambda*T, size sigma each."""
    params = PlantParams(turbulence_rate_hz=5.0, turbulence_std_m_s=0.05)
    streams = NoiseStreams(params, [np.random.default_rng(0)], block=4096)
    kicks = np.array([streams.next().kick_m_s[0] for _ in range(40_000)])
    rate = np.mean(np.any(kicks != 0, axis=1)) / params.control_period_s
    # P(at least one arrival) = 1 - exp(-lambda T)
    expected = (1 - math.exp(-5.0 * params.control_period_s)) / params.control_period_s
    assert rate == pytest.approx(expected, rel=0.05)
    var = np.mean(kicks ** 2) / (5.0 * params.control_period_s)
    assert math.sqrt(var) == pytest.approx(0.05, rel=0.05)


def test_friction_map_is_smooth_seeded_and_bounded():
    from snnctl.physics.plant import friction_map

    p = PlantParams(friction_map_amplitude=0.5, friction_map_seed=7)
    fmap = friction_map(p)
    xy = np.random.default_rng(0).uniform(-0.1, 0.1, size=(1000, 2))
    mu = fmap(xy)[:, 0]
    assert np.all(mu >= 0.5 * p.rolling_resistance - 1e-15)
    assert np.all(mu <= 1.5 * p.rolling_resistance + 1e-15)
    assert mu.std() > 0.05 * p.rolling_resistance
    np.testing.assert_array_equal(friction_map(p.replace(friction_map_seed=7))(xy)[:, 0], mu)
    assert not np.array_equal(friction_map(p.replace(friction_map_seed=8))(xy)[:, 0], mu)
    # Smooth: nearby points have nearby friction.
    near = fmap(xy + 1e-4)[:, 0]
    assert np.max(np.abs(near - mu)) < 0.05 * p.rolling_resistance


def test_vibration_and_level_offset_tilt_the_plate():
    still = PlantParams(**IDEAL, level_offset_rad=(0.01, 0.0))
    _, s = run_constant_tilt(still, (0.0, 0.0), 10)
    assert s.pos_m[0, 0] > 0 and s.pos_m[0, 1] == 0
    vib = PlantParams(**IDEAL, vibration_amp_rad=0.01, vibration_freq_hz=5.0)
    _, v = run_constant_tilt(vib, (0.0, 0.0), 10)
    assert np.all(v.pos_m[0] != 0)


@pytest.mark.parametrize("bad, field", [
    (dict(control_period_s=-0.02), "control_period_s"),
    (dict(physics_dt_s=0.003), "physics_dt_s"),
    (dict(observer="magic"), "observer"),
    (dict(max_tilt_rad=0.0), "max_tilt_rad"),
    (dict(init_pos_m=(float("nan"), 0.0)), "init_pos_m"),
    (dict(init_vel_m_s=(0.0, float("inf"))), "init_vel_m_s"),
    (dict(delay_steps=-1), "delay_steps"),
    (dict(servo_tau_s=float("nan")), "servo_tau_s"),
    (dict(init_pos_m=(0.2, 0.0)), "init_pos_m"),
])
def test_bad_parameters_raise_naming_the_field(bad, field):
    with pytest.raises(ValueError, match=field):
        PlantParams(**bad)


def test_unknown_env_keyword_raises():
    with pytest.raises(ValueError, match="not_a_field"):
        BallOnPlateEnv(not_a_field=1.0)
