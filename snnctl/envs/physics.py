"""The one physics implementation of the ball-on-plate: pure, batch-first step functions.

State and inputs are numpy arrays whose first dimension is the batch (``B`` plates); the
last dimension of size 2 is the axis (x, y). The single env, the vector env and the plate
emulator all call :func:`plant_step`; none copies it.

Model (``shared/spec/plant.md``), per axis, on each physics sub-step ``dt`` (semi-implicit
Euler: velocity first, then position)::

    alpha      = servo angle + levelling offset + vibration
    a_drive    = (g*sin(alpha) + x*alpha_dot^2) / (1 + kappa)     (nonlinear)
               = g*alpha / (1 + kappa)                             (linearised)
    v         <- (v + a_drive*dt) * exp(-c_v*dt)                   (viscous loss)
    v         <- sign(v) * max(|v| - mu_r(x, y)*g*dt, 0)           (rolling resistance)
    x         <- x + v*dt

The rolling-resistance step removes at most ``mu_r*g*dt`` of speed and never reverses the
ball, so a ball at rest stays at rest while ``|a_drive| <= mu_r*g`` (the dead zone).
The servo follows the delayed command with a first-order lag (exact discretisation per
sub-step), a rate limit and a dead band.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import numpy as np

from .params import PlantParams

FLOAT = np.float64


class PlantState(NamedTuple):
    """Explicit plant state of ``B`` plates. Shapes are given with the batch first."""

    pos_m: np.ndarray
    """(B, 2) true ball position from the plate centre."""
    vel_m_s: np.ndarray
    """(B, 2) true ball velocity."""
    tilt_rad: np.ndarray
    """(B, 2) servo (plate) angle, without levelling offset or vibration."""
    cmd_queue_rad: np.ndarray
    """(B, delay_steps, 2) commands waiting to take effect, oldest first."""
    applied_cmd_rad: np.ndarray
    """(B, 2) the command the servo is tracking during the current period."""
    t_s: np.ndarray
    """(B,) simulated time since the episode start."""
    vib_phase_rad: np.ndarray
    """(B, 2) phase of the tilt vibration."""
    failed: np.ndarray
    """(B,) bool: the ball has left the movement space (simulation mode)."""


class StepNoise(NamedTuple):
    """Random inputs of one control period, drawn outside the pure step function."""

    kick_m_s: np.ndarray
    """(B, 2) velocity impulse applied at the start of the period (turbulence)."""
    meas_std_normal: np.ndarray
    """(B, 2) standard-normal draws scaled by ``pos_noise_std_m`` into the sensor noise."""


def initial_state(params: PlantParams, rng: np.random.Generator, batch: int,
                  init_pos_m: Optional[np.ndarray] = None,
                  init_vel_m_s: Optional[np.ndarray] = None) -> PlantState:
    """Initial state of ``batch`` plates at rest (level plate, empty delay line).

    Positions/velocities not given explicitly (argument or ``params``) are drawn from ``rng``.
    """
    target = np.asarray(params.target_m, dtype=FLOAT)
    if init_pos_m is None and params.init_pos_m is not None:
        init_pos_m = np.broadcast_to(np.asarray(params.init_pos_m, dtype=FLOAT), (batch, 2))
    if init_pos_m is None:
        mag = rng.uniform(params.init_pos_min_m, params.init_pos_max_m, size=(batch, 2))
        sign = np.where(rng.random(size=(batch, 2)) < 0.5, -1.0, 1.0)
        pos = np.clip(target + sign * mag, -params.half_width_m * (1 - 1e-9),
                      params.half_width_m * (1 - 1e-9))
    else:
        pos = np.array(np.broadcast_to(init_pos_m, (batch, 2)), dtype=FLOAT)
    if init_vel_m_s is None and params.init_vel_m_s is not None:
        init_vel_m_s = np.broadcast_to(np.asarray(params.init_vel_m_s, dtype=FLOAT), (batch, 2))
    if init_vel_m_s is None:
        vel = rng.uniform(-params.init_vel_max_m_s, params.init_vel_max_m_s, size=(batch, 2))
    else:
        vel = np.array(np.broadcast_to(init_vel_m_s, (batch, 2)), dtype=FLOAT)
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
        raise ValueError(f"initial state must be finite; got pos={pos!r}, vel={vel!r}")
    phase = rng.uniform(0.0, 2 * math.pi, size=(batch, 2))
    zeros = np.zeros((batch, 2), dtype=FLOAT)
    return PlantState(
        pos_m=pos.astype(FLOAT), vel_m_s=vel.astype(FLOAT), tilt_rad=zeros.copy(),
        cmd_queue_rad=np.zeros((batch, params.delay_steps, 2), dtype=FLOAT),
        applied_cmd_rad=zeros.copy(), t_s=np.zeros(batch, dtype=FLOAT),
        vib_phase_rad=phase, failed=np.zeros(batch, dtype=bool))


class NoiseStreams:
    """Per-plate random streams, drawn in blocks so that B plates cost few generator calls.

    Plate b draws everything random (its initial state and each period's noise) from its own
    generator, in the same order whatever the batch size, so that a vector env of N plates
    reproduces N single envs bit for bit. Each refill draws ``block`` periods at once.
    """

    def __init__(self, params: PlantParams, generators, block: int = 128):
        if block < 1:
            raise ValueError(f"block={block!r} must be >= 1")
        self.params = params
        self.block = int(block)
        self.generators = list(generators)
        n = len(self.generators)
        self._meas = np.zeros((n, self.block, 2), dtype=FLOAT)
        self._kick = np.zeros((n, self.block, 2), dtype=FLOAT)
        self._index = np.full(n, self.block, dtype=np.int64)
        self._rows = np.arange(n)

    def set_generator(self, plate: int, generator: np.random.Generator) -> None:
        """Replace plate ``plate``'s generator (after a reseed) and drop its buffered draws."""
        self.generators[plate] = generator
        self._index[plate] = self.block

    def discard(self, plates: np.ndarray) -> None:
        """Drop the buffered draws of ``plates`` (e.g. at reset) so the next draw is fresh."""
        self._index[plates] = self.block

    def _refill(self, plate: int) -> None:
        p = self.params
        rng = self.generators[plate]
        self._meas[plate] = rng.standard_normal(size=(self.block, 2))
        if p.turbulence_rate_hz > 0:
            count = rng.poisson(p.turbulence_rate_hz * p.control_period_s, size=(self.block, 1))
            # The sum of n independent N(0, s^2) impulses is N(0, n*s^2).
            kick = rng.standard_normal(size=(self.block, 2)) * np.sqrt(count)
            self._kick[plate] = kick * p.turbulence_std_m_s
        self._index[plate] = 0

    def next(self, active: Optional[np.ndarray] = None) -> StepNoise:
        """One period's noise for every plate; plates outside ``active`` (B,) bool draw
        nothing and get zeros."""
        need = self._index >= self.block
        if active is not None:
            need &= active
        for plate in np.flatnonzero(need):
            self._refill(int(plate))
        idx = np.minimum(self._index, self.block - 1)
        if idx.size and np.all(idx == idx[0]):  # plates in step: a cheap strided copy
            kick = self._kick[:, int(idx[0])].copy()
            meas = self._meas[:, int(idx[0])].copy()
        else:
            kick = self._kick[self._rows, idx]
            meas = self._meas[self._rows, idx]
        if active is None:
            self._index = self._index + 1
        else:
            kick = kick * active[:, None]
            meas = meas * active[:, None]
            self._index = self._index + active
        return StepNoise(kick_m_s=kick, meas_std_normal=meas)


class FrictionMap:
    """Smooth seeded rolling-resistance map mu_r(x, y) = mu_r*(1 + A*f(x, y)), f in [-1, 1].

    f is a normalised sum of a few random plane waves with wavelengths around
    ``friction_map_wavelength_m``.
    """

    N_WAVES = 4
    """Number of plane waves summed into the map."""

    def __init__(self, params: PlantParams):
        rng = np.random.default_rng(params.friction_map_seed)
        angle = rng.uniform(0, 2 * math.pi, self.N_WAVES)
        k = 2 * math.pi / (params.friction_map_wavelength_m * rng.uniform(0.7, 1.3, self.N_WAVES))
        self.kx = k * np.cos(angle)
        self.ky = k * np.sin(angle)
        self.phase = rng.uniform(0, 2 * math.pi, self.N_WAVES)
        self.base = params.rolling_resistance
        self.amplitude = params.friction_map_amplitude

    def __call__(self, pos_m: np.ndarray) -> np.ndarray:
        """(B, 2) positions -> (B, 1) rolling-resistance coefficient."""
        arg = (pos_m[:, 0:1] * self.kx + pos_m[:, 1:2] * self.ky + self.phase)
        f = np.sin(arg).sum(axis=1, keepdims=True) / self.N_WAVES
        return self.base * (1.0 + self.amplitude * f)


_MAPS: dict = {}


def friction_map(params: PlantParams) -> Optional[FrictionMap]:
    """The (cached) friction map of ``params``, or None when friction is uniform."""
    if params.friction_map_amplitude <= 0 or params.rolling_resistance <= 0:
        return None
    if params not in _MAPS:
        _MAPS[params] = FrictionMap(params)
    return _MAPS[params]


def plant_step(state: PlantState, cmd_rad: np.ndarray, params: PlantParams,
               noise: StepNoise) -> PlantState:
    """Advance ``B`` plates by one control period under the tilt command ``cmd_rad``.

    Args:
        state: current state (not modified).
        cmd_rad: (B, 2) commanded plate tilt in radians; clipped to +-``max_tilt_rad``.
            A positive tilt accelerates the ball toward + on that axis.
        params: plant parameters.
        noise: the period's random inputs (:class:`NoiseStreams`).

    Returns:
        The state one control period later. Plates that already failed are frozen.
        ``failed`` is set for plates whose ball left the movement space (``walls=False``).
    """
    cmd = np.clip(np.asarray(cmd_rad, dtype=FLOAT), -params.max_tilt_rad, params.max_tilt_rad)
    if cmd.shape != state.pos_m.shape:
        raise ValueError(f"cmd_rad has shape {cmd.shape}; expected {state.pos_m.shape}")
    # Delay line: the command sent now takes effect delay_steps periods later.
    if params.delay_steps > 0:
        applied = state.cmd_queue_rad[:, 0, :]
        queue = np.concatenate([state.cmd_queue_rad[:, 1:, :], cmd[:, None, :]], axis=1)
    else:
        applied, queue = cmd, state.cmd_queue_rad

    alive = ~state.failed
    pos = state.pos_m
    vel = state.vel_m_s + noise.kick_m_s * alive[:, None]
    tilt = state.tilt_rad
    t = state.t_s

    dt = params.physics_dt_s
    g = params.gravity_m_s2
    inv_inertia = 1.0 / (1.0 + params.inertia_factor)
    # Servo: per sub-step the error shrinks by lag = 1 - exp(-dt/tau) (exact first-order
    # lag), each move clipped to the rate limit; a command within the dead band of the
    # current angle does not move the servo.
    lag = 1.0 - math.exp(-dt / params.servo_tau_s) if params.servo_tau_s > 0 else 1.0
    max_step = params.servo_rate_rad_s * dt if params.servo_rate_rad_s > 0 else math.inf
    goal = np.where(np.abs(applied - tilt) > params.servo_deadband_rad, applied, tilt)
    servo_moving = bool(np.any(goal != tilt))
    step = np.zeros_like(tilt)
    offset = np.asarray(params.level_offset_rad, dtype=FLOAT)
    has_offset = bool(np.any(offset != 0))
    vib_w = 2 * math.pi * params.vibration_freq_hz
    # Semi-implicit Euler: v <- (v + a*dt)*exp(-c_v*dt); folded into two constants.
    viscous = math.exp(-params.viscous_friction * dt)
    accel_gain = inv_inertia * dt * viscous
    fmap = friction_map(params)
    rolling = params.rolling_resistance * g * dt
    hw = params.half_width_m
    t0 = state.t_s
    # Drive term per sub-step: accel_gain * g * (sin(alpha) or alpha). While the plate angle
    # is constant over the period (servo settled, no vibration) it is computed once.
    drive_gain = accel_gain * g
    shape = np.sin if params.nonlinear else (lambda a: a)
    alpha_const = not servo_moving and params.vibration_amp_rad <= 0
    if alpha_const:
        drive = shape(tilt + offset if has_offset else tilt) * drive_gain
    centripetal = params.nonlinear and servo_moving
    for k in range(params.substeps):
        if servo_moving:
            step = np.minimum(np.maximum((goal - tilt) * lag, -max_step), max_step)
            tilt = tilt + step
        if not alpha_const:
            alpha = tilt + offset if has_offset else tilt
            if params.vibration_amp_rad > 0:
                t = t0 + (k + 1) * dt
                alpha = alpha + params.vibration_amp_rad * np.sin(vib_w * t[:, None]
                                                                  + state.vib_phase_rad)
            drive = shape(alpha) * drive_gain
        vel = vel * viscous + drive
        if centripetal:  # (1+kappa) a += x * alpha_dot^2
            vel = vel + pos * (step * step) * (accel_gain / (dt * dt))
        # Rolling resistance removes up to mu_r*g*dt of speed and never reverses the ball:
        # v - clip(v, -r, r) = sign(v) * max(|v| - r, 0).
        if fmap is not None:
            fr = fmap(pos) * (g * dt)
            vel = vel - np.minimum(np.maximum(vel, -fr), fr)
        elif rolling > 0:
            vel = vel - np.minimum(np.maximum(vel, -rolling), rolling)
        pos = pos + vel * dt
        if params.walls:
            over = np.abs(pos) > hw
            if over.any():
                pos = np.where(over, np.copysign(2 * hw - np.abs(pos), pos), pos)
                vel = np.where(over, -params.wall_restitution * vel, vel)
    t = t0 + params.control_period_s
    failed = state.failed.copy()
    if not params.walls:
        failed |= np.any(np.abs(pos) > hw, axis=1)
    # Failed plates keep their last state (the episode is over for them).
    if state.failed.any():
        frozen = state.failed[:, None]
        pos = np.where(frozen, state.pos_m, pos)
        vel = np.where(frozen, state.vel_m_s, vel)
        tilt = np.where(frozen, state.tilt_rad, tilt)
        t = np.where(state.failed, state.t_s, t)
    return PlantState(pos_m=pos, vel_m_s=vel, tilt_rad=tilt, cmd_queue_rad=queue,
                      applied_cmd_rad=applied, t_s=t, vib_phase_rad=state.vib_phase_rad,
                      failed=failed)


def measure(state: PlantState, params: PlantParams, noise: StepNoise) -> np.ndarray:
    """Touch-screen reading (B, 2): true position + Gaussian noise, quantised."""
    pos = state.pos_m
    if params.pos_noise_std_m > 0:
        pos = pos + params.pos_noise_std_m * noise.meas_std_normal
    if params.pos_quant_m > 0:
        pos = np.round(pos / params.pos_quant_m) * params.pos_quant_m
    return pos
