"""The one physics implementation of the ball-on-plate: pure, batch-first step functions.

State and inputs are numpy arrays whose first dimension is the batch (``B`` plates); the
last dimension of size 2 is the axis (x, y). The single env, the vector env and the plate
emulator all call :func:`plant_step`; none copies it.

Model (``docs/reference/physics.md``), per axis, on each physics sub-step ``dt`` (semi-implicit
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

The step runs compiled (:mod:`snnctl.physics.kernels`, numba): that is the physics. Its NumPy
twin :func:`plant_step_reference` (like :func:`measure_reference`) performs the same
floating-point operations in the same order; it is the reference the kernel is tested
against bit for bit, and the step that runs where numba cannot (with one warning).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from snnctl.physics import kernels as kn
from snnctl.physics.compiled import (
    PARALLEL_MIN_PLATES,
    kernel_array,
    kernels_ready,
    per_params,
    register_group,
    run_kernel,
)
from snnctl.physics.params import PlantParams

FLOAT = np.float64
PLANT_GROUP = "plant"
"""The compiled group of the plant step, the sensor and the noise streams
(:func:`snnctl.physics.compiled.kernels_ready`)."""
THREADED_GROUP = "threaded plant"
"""The compiled group of the threaded plant step (large batches)."""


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


def _start_values(params: PlantParams, batch: int, init_pos_m: npt.ArrayLike | None,
                  init_vel_m_s: npt.ArrayLike | None):
    """The given start (argument, else ``params``) of ``batch`` plates: (pos, vel) (batch, 2)
    float64 arrays, None where it is to be drawn."""
    if init_pos_m is None and params.init_pos_m is not None:
        init_pos_m = params.init_pos_m
    if init_vel_m_s is None and params.init_vel_m_s is not None:
        init_vel_m_s = params.init_vel_m_s
    return tuple(None if x is None else np.array(np.broadcast_to(x, (batch, 2)), dtype=FLOAT)
                 for x in (init_pos_m, init_vel_m_s))


def _start_draws(params: PlantParams, rng: np.random.Generator, batch: int, pos: bool,
                 vel: bool):
    """The draws of a start of ``batch`` plates from ``rng``, in their order: (|error| m,
    sign coin, velocity m/s, vibration phase rad), each (batch, 2), None where not drawn."""
    mag = rng.uniform(params.init_pos_min_m, params.init_pos_max_m, size=(batch, 2)) \
        if pos else None
    coin = rng.random(size=(batch, 2)) if pos else None
    speed = params.init_vel_max_m_s
    v = rng.uniform(-speed, speed, size=(batch, 2)) if vel else None
    return mag, coin, v, rng.uniform(0.0, 2 * math.pi, size=(batch, 2))


def _start_state(params: PlantParams, batch: int, pos, vel, draws) -> PlantState:
    """The initial state of ``batch`` plates from their given (pos, vel) and their draws
    (:func:`_start_draws`); row by row, so rows drawn apart stack."""
    mag, coin, drawn_vel, phase = draws
    if pos is None:
        sign = np.where(coin < 0.5, -1.0, 1.0)
        pos = np.clip(np.asarray(params.target_m, dtype=FLOAT) + sign * mag,
                      -params.half_width_m * (1 - 1e-9), params.half_width_m * (1 - 1e-9))
    vel = drawn_vel if vel is None else vel
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
        raise ValueError(f"initial state must be finite; got pos={pos!r}, vel={vel!r}")
    zeros = np.zeros((batch, 2), dtype=FLOAT)
    return PlantState(
        pos_m=pos.astype(FLOAT), vel_m_s=vel.astype(FLOAT), tilt_rad=zeros.copy(),
        cmd_queue_rad=np.zeros((batch, params.delay_steps, 2), dtype=FLOAT),
        applied_cmd_rad=zeros.copy(), t_s=np.zeros(batch, dtype=FLOAT),
        vib_phase_rad=phase, failed=np.zeros(batch, dtype=bool))


def initial_state(params: PlantParams, rng: np.random.Generator, batch: int,
                  init_pos_m: np.ndarray | None = None,
                  init_vel_m_s: np.ndarray | None = None) -> PlantState:
    """Initial state of ``batch`` plates at rest (level plate, empty delay line).

    Positions/velocities not given explicitly (argument or ``params``) are drawn from ``rng``.
    """
    pos, vel = _start_values(params, batch, init_pos_m, init_vel_m_s)
    draws = _start_draws(params, rng, batch, pos is None, vel is None)
    return _start_state(params, batch, pos, vel, draws)


def initial_state_per_plate(params: PlantParams, generators, init_pos_m=None,
                            init_vel_m_s=None) -> PlantState:
    """Initial state of ``len(generators)`` plates, row i exactly as
    ``initial_state(params, generators[i], 1, init_pos_m[i:i+1], init_vel_m_s[i:i+1])``
    (one generator call per draw and plate, the arithmetic once for all)."""
    batch = len(generators)
    pos, vel = _start_values(params, batch, init_pos_m, init_vel_m_s)
    rows = [_start_draws(params, rng, 1, pos is None, vel is None) for rng in generators]
    draws = [None if rows[0][j] is None else np.concatenate([r[j] for r in rows])
             for j in range(len(rows[0]))]
    return _start_state(params, batch, pos, vel, draws)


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
        rng.standard_normal(out=self._meas[plate])  # the draws of size=(block, 2), in place
        if p.turbulence_rate_hz > 0:
            count = rng.poisson(p.turbulence_rate_hz * p.control_period_s, size=(self.block, 1))
            # The sum of n independent N(0, s^2) impulses is N(0, n*s^2).
            kick = rng.standard_normal(size=(self.block, 2)) * np.sqrt(count)
            self._kick[plate] = kick * p.turbulence_std_m_s
        self._index[plate] = 0

    def refill_due(self, active: np.ndarray | None = None) -> None:
        """Refill the exhausted buffers of the plates that draw next (``active`` (B,) bool,
        or all)."""
        need = self._index >= self.block
        if active is not None:
            need &= active
        for plate in np.flatnonzero(need):
            self._refill(int(plate))

    def next(self, active: np.ndarray | None = None) -> StepNoise:
        """One period's noise for every plate; plates outside ``active`` (B,) bool draw
        nothing and get zeros (compiled: :func:`snnctl.physics.kernels.take_noise`; NumPy twin
        :meth:`next_reference`)."""
        if not kernels_ready(PLANT_GROUP):
            return self.next_reference(active)
        n = len(self.generators)
        act = (np.ones(n, dtype=bool) if active is None
               else kernel_array(active, np.bool_, (n,), "active"))
        self.refill_due(act)
        self._index = kernel_array(self._index, np.int64, (n,), "noise._index")
        kick, meas = np.empty((n, 2)), np.empty((n, 2))
        kn.take_noise_batch(act, self._index,
                            kernel_array(self._kick, FLOAT, (n, self.block, 2), "noise._kick"),
                            kernel_array(self._meas, FLOAT, (n, self.block, 2), "noise._meas"),
                            kick, meas)
        return StepNoise(kick_m_s=kick, meas_std_normal=meas)

    def next_reference(self, active: np.ndarray | None = None) -> StepNoise:
        """The NumPy twin of :meth:`next` (the same draws)."""
        self.refill_due(active)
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
            kick = np.where(active[:, None], kick, 0.0)
            meas = np.where(active[:, None], meas, 0.0)
            self._index = self._index + active
        return StepNoise(kick_m_s=kick, meas_std_normal=meas)


class FrictionMap:
    """Smooth seeded rolling-resistance map mu_r(x, y) = mu_r*(1 + A*f(x, y)), f in [-1, 1].

    f is a normalised sum of a few random plane waves with wavelengths around
    ``friction_map_wavelength_m``.
    """

    N_WAVES = kn.MAP_WAVES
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


def friction_map(params: PlantParams) -> FrictionMap | None:
    """The (cached) friction map of ``params``, or None when friction is uniform."""
    if params.friction_map_amplitude <= 0 or params.rolling_resistance <= 0:
        return None
    if params not in _MAPS:
        _MAPS[params] = FrictionMap(params)
    return _MAPS[params]


@per_params
def plant_constants(params: PlantParams) -> np.ndarray:
    """The kernels' view of ``params`` (cached): the read-only plant vector
    (:data:`kernels.PC_SIZE`,) float64 named by the ``kernels.PC_*`` indices. Every derived
    constant is computed here as :func:`plant_step_reference` computes it, so both round
    alike."""
    dt = params.physics_dt_s
    g = params.gravity_m_s2
    inv_inertia = 1.0 / (1.0 + params.inertia_factor)
    viscous = math.exp(-params.viscous_friction * dt)
    accel_gain = inv_inertia * dt * viscous
    offset = np.asarray(params.level_offset_rad, dtype=FLOAT)
    fmap = friction_map(params)
    c = np.zeros(kn.PC_SIZE, dtype=FLOAT)
    c[kn.PC_MAX_TILT] = params.max_tilt_rad
    c[kn.PC_LAG] = 1.0 - math.exp(-dt / params.servo_tau_s) if params.servo_tau_s > 0 else 1.0
    c[kn.PC_MAX_STEP] = params.servo_rate_rad_s * dt if params.servo_rate_rad_s > 0 else math.inf
    c[kn.PC_DEADBAND] = params.servo_deadband_rad
    c[kn.PC_HAS_OFFSET] = float(np.any(offset != 0))
    c[kn.PC_OFFSET_X:kn.PC_OFFSET_X + 2] = offset
    c[kn.PC_VIB_AMP] = params.vibration_amp_rad
    c[kn.PC_VIB_W] = 2 * math.pi * params.vibration_freq_hz
    c[kn.PC_VISCOUS] = viscous
    c[kn.PC_DRIVE_GAIN] = accel_gain * g
    c[kn.PC_CENTRIPETAL_GAIN] = accel_gain / (dt * dt)
    c[kn.PC_NONLINEAR] = float(params.nonlinear)
    c[kn.PC_HAS_MAP] = float(fmap is not None)
    if fmap is not None:
        c[kn.PC_MAP_BASE] = fmap.base
        c[kn.PC_MAP_AMP] = fmap.amplitude
        c[kn.PC_MAP_KX:kn.PC_MAP_KX + kn.MAP_WAVES] = fmap.kx
        c[kn.PC_MAP_KY:kn.PC_MAP_KY + kn.MAP_WAVES] = fmap.ky
        c[kn.PC_MAP_PHASE:kn.PC_MAP_PHASE + kn.MAP_WAVES] = fmap.phase
    c[kn.PC_MAP_SCALE] = g * dt
    c[kn.PC_ROLLING] = params.rolling_resistance * g * dt
    c[kn.PC_HALF_WIDTH] = params.half_width_m
    c[kn.PC_TWO_HALF_WIDTH] = 2 * params.half_width_m
    c[kn.PC_NEG_RESTITUTION] = -params.wall_restitution
    c[kn.PC_WALLS] = float(params.walls)
    c[kn.PC_DT] = dt
    c[kn.PC_PERIOD] = params.control_period_s
    c[kn.PC_SUBSTEPS] = params.substeps
    c[kn.PC_NOISE_STD] = params.pos_noise_std_m
    c[kn.PC_QUANT] = params.pos_quant_m
    c.setflags(write=False)
    return c


def check_state(state: PlantState, params: PlantParams) -> PlantState:
    """``state`` with every array C-contiguous, writeable, float64 (``failed`` bool) and of the
    shapes of one batch of ``params`` plates; a ``ValueError`` names a wrong shape."""
    b = np.shape(state.pos_m)[0] if np.ndim(state.pos_m) == 2 else -1
    pair = (b, 2)
    return PlantState(
        pos_m=kernel_array(state.pos_m, FLOAT, pair, "state.pos_m"),
        vel_m_s=kernel_array(state.vel_m_s, FLOAT, pair, "state.vel_m_s"),
        tilt_rad=kernel_array(state.tilt_rad, FLOAT, pair, "state.tilt_rad"),
        cmd_queue_rad=kernel_array(state.cmd_queue_rad, FLOAT, (b, params.delay_steps, 2),
                                   "state.cmd_queue_rad"),
        applied_cmd_rad=state.applied_cmd_rad,
        t_s=kernel_array(state.t_s, FLOAT, (b,), "state.t_s"),
        vib_phase_rad=kernel_array(state.vib_phase_rad, FLOAT, pair, "state.vib_phase_rad"),
        failed=kernel_array(state.failed, np.bool_, (b,), "state.failed"))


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
        The state one control period later (new arrays; ``vib_phase_rad`` is shared).
        Plates that already failed are frozen. ``failed`` is set for plates whose ball left
        the movement space (``walls=False``).

    Runs the compiled kernel (:func:`snnctl.physics.kernels.plate_period` per plate; from
    :data:`PARALLEL_MIN_PLATES` plates serial or threaded, whichever is faster:
    :func:`~snnctl.physics.compiled.run_kernel`); where numba cannot run, its NumPy twin
    :func:`plant_step_reference` (the same numbers, with one warning).
    """
    pos = np.asarray(state.pos_m)
    batch = pos.shape[0] if pos.ndim == 2 else -1
    if not kernels_ready(THREADED_GROUP if batch >= PARALLEL_MIN_PLATES else PLANT_GROUP):
        return plant_step_reference(state, cmd_rad, params, noise)
    s = check_state(state, params)
    pair = s.pos_m.shape
    cmd = kernel_array(cmd_rad, FLOAT, pair, "cmd_rad")
    kick = kernel_array(noise.kick_m_s, FLOAT, pair, "noise.kick_m_s")
    out = PlantState(pos_m=np.empty(pair), vel_m_s=np.empty(pair), tilt_rad=np.empty(pair),
                     cmd_queue_rad=np.empty(s.cmd_queue_rad.shape),
                     applied_cmd_rad=np.empty(pair), t_s=np.empty(batch),
                     vib_phase_rad=s.vib_phase_rad, failed=np.empty(batch, dtype=bool))
    # (the kernel never reads the state's applied command: out's array stands in for it)
    run_kernel(kn.plant_serial, kn.plant_parallel, batch, (*s[:4], out.applied_cmd_rad, *s[5:]),
               cmd, kick, plant_constants(params), tuple(out))
    return out


def plant_step_reference(state: PlantState, cmd_rad: np.ndarray, params: PlantParams,
                         noise: StepNoise) -> PlantState:
    """The NumPy twin of :func:`plant_step` (the reference the kernel is tested against, and
    the step that runs where numba cannot): the same arguments, the same numbers.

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
    """Touch-screen reading (B, 2): true position + Gaussian noise, quantised (compiled:
    :func:`snnctl.physics.kernels.measure_plate`; NumPy twin :func:`measure_reference`)."""
    pos = np.asarray(state.pos_m)
    if not kernels_ready(PLANT_GROUP):
        return measure_reference(state, params, noise)
    pos = kernel_array(pos, FLOAT, pos.shape, "state.pos_m")
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"state.pos_m has shape {pos.shape}; expected (B, 2)")
    normal = kernel_array(noise.meas_std_normal, FLOAT, pos.shape, "noise.meas_std_normal")
    out = np.empty(pos.shape)
    kn.measure_batch(pos, normal, plant_constants(params), out)
    return out


def measure_reference(state: PlantState, params: PlantParams, noise: StepNoise) -> np.ndarray:
    """The NumPy twin of :func:`measure` (the same numbers)."""
    pos = state.pos_m
    if params.pos_noise_std_m > 0:
        pos = pos + params.pos_noise_std_m * noise.meas_std_normal
    if params.pos_quant_m > 0:
        pos = np.round(pos / params.pos_quant_m) * params.pos_quant_m
    return pos


def _warm_plant(batch: int) -> None:
    """Run the plant step (and for one plate the sensor and the noise streams) once."""
    params = PlantParams()
    rng = np.random.default_rng(0)
    noise = NoiseStreams(params, [np.random.default_rng(k) for k in range(batch)])
    state = initial_state(params, rng, batch)
    plant_step(state, np.zeros((batch, 2)), params, noise.next())
    if batch == 1:
        measure(state, params, noise.next())


register_group(PLANT_GROUP, "the plate's kernels (physics, sensor, noise)",
               (kn.plant_serial, kn.measure_batch, kn.take_noise_batch),
               lambda: _warm_plant(1))
register_group(THREADED_GROUP, "the threaded plant step", (kn.plant_parallel,),
               lambda: _warm_plant(PARALLEL_MIN_PLATES))
