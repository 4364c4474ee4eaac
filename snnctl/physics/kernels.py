"""The compiled kernels of the simulated plate: the physics step, the sensor and the observer.

These are the one implementation of the plate's physics (``docs/reference/physics.md``; the model is
written out in :mod:`snnctl.physics.plant`): :func:`~snnctl.physics.plant.plant_step`,
:func:`~snnctl.physics.plant.measure`, :func:`~snnctl.physics.observer.observer_update` and
:meth:`~snnctl.physics.plant.NoiseStreams.next` call them, and
:class:`~snnctl.envs.ball_on_plate.PlateBatch` calls :func:`batch_serial` /
:func:`batch_parallel`, which run the same phases back to back. The NumPy twins kept as
references (``plant_step_reference``, ``measure_reference``, ``observer_update_reference``,
``NoiseStreams.next_reference``) perform the same floating-point operations in the same
order, so the two agree bit for bit (``tests/test_plant_kernel.py``). When the kernels run is
:mod:`snnctl.physics.compiled`'s business.

Plates are independent: every kernel loops over chunks of :data:`CHUNK_PLATES` plates, one
after the other or split over threads, with the same numbers. Within a chunk each phase (the
``*_rows`` functions) loops over the plates on C-contiguous arrays, batch first, axis (x, y)
last, and calls pure functions of floats for the physics, sensor and observer
(:func:`plate_period`, :func:`measure_axis`, :func:`observe_axis`, on the named tuples of
floats :class:`Axis`, :class:`Servo`, :class:`Estimate`): no array is handed to a function
per plate, so numba keeps the state in registers and counts no references per plate (atomic
counts that two threads would fight over). The batch's arrays travel in named tuples
(:class:`PlantArrays`, :class:`ObserverArrays`, :class:`NoiseArrays`, :class:`Inputs`,
:class:`Readings`; grouped as a :class:`Period` read and an :class:`Outcome` written).
Parameters arrive as one read-only float64 vector, named by the ``PC_*`` (plant) and ``OC_*``
(observer) indices below (flags stored as 0.0 / 1.0), and become a tuple of floats once per
call.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from snnctl.common.jit import UNAVAILABLE, njit

if UNAVAILABLE is None and not TYPE_CHECKING:
    from numba import prange
    from numba.np.unsafe.ndarray import to_fixed_tuple
else:  # without numba the kernels are plain Python (the callers use the NumPy twins); the
    # type checker reads these too (numba's types describe its intrinsic's definition)
    prange = range

    def to_fixed_tuple(array: np.ndarray, length: int) -> tuple[float, ...]:
        return tuple(array[:length])

Floats = tuple[float, ...]
"""A constants vector as a tuple of floats (``to_fixed_tuple``): the plant tuple ``k``
(``PC_*``), the observer tuple ``o`` (``OC_*``)."""

MAP_WAVES = 4
"""Plane waves of the friction map (see :class:`snnctl.physics.plant.FrictionMap`)."""

# --- plant constants (index of each entry of the plant vector; see physics.plant_constants)
PC_MAX_TILT = 0
"""Command limit (rad)."""
PC_LAG = 1
"""Servo: fraction of the remaining error removed per sub-step, 1 - exp(-dt/tau)."""
PC_MAX_STEP = 2
"""Servo: largest move per sub-step (rad; inf without a rate limit)."""
PC_DEADBAND = 3
"""Servo dead band (rad)."""
PC_HAS_OFFSET = 4
"""1.0 when a levelling offset is added to the servo angle."""
PC_OFFSET_X = 5
"""Levelling offset of the x axis (rad); the y axis's follows."""
PC_VIB_AMP = 7
"""Vibration amplitude (rad; 0: off)."""
PC_VIB_W = 8
"""Vibration angular frequency (rad/s)."""
PC_VISCOUS = 9
"""Velocity factor of the viscous loss per sub-step, exp(-c_v*dt)."""
PC_DRIVE_GAIN = 10
"""Velocity change per sub-step per unit of sin(alpha) (or alpha): g*dt*exp(-c_v*dt)/(1+kappa)."""
PC_CENTRIPETAL_GAIN = 11
"""Factor of x*(servo move)^2 in the velocity change: dt*exp(-c_v*dt)/((1+kappa)*dt^2)."""
PC_NONLINEAR = 12
"""1.0: sin(alpha) and the centripetal term; 0.0: the linearised model."""
PC_HAS_MAP = 13
"""1.0 when the rolling resistance follows the friction map."""
PC_MAP_BASE = 14
"""Friction map: the mean coefficient mu_r."""
PC_MAP_AMP = 15
"""Friction map: relative amplitude A."""
PC_MAP_SCALE = 16
"""Friction map: coefficient to speed removed per sub-step, g*dt."""
PC_ROLLING = 17
"""Uniform friction: speed removed per sub-step, mu_r*g*dt."""
PC_HALF_WIDTH = 18
"""Half width of the movement space (m)."""
PC_TWO_HALF_WIDTH = 19
"""2*half_width (m): a wall reflects |x| to 2*half_width - |x|."""
PC_NEG_RESTITUTION = 20
"""-e_wall: the velocity factor of a bounce."""
PC_WALLS = 21
"""1.0: walls (real-rig mode); 0.0: leaving the movement space fails the plate."""
PC_DT = 22
"""Physics sub-step (s)."""
PC_PERIOD = 23
"""Control period (s)."""
PC_SUBSTEPS = 24
"""Physics sub-steps per control period."""
PC_NOISE_STD = 25
"""Sensor noise std (m; 0: none)."""
PC_QUANT = 26
"""Sensor quantisation step (m; 0: none)."""
PC_MAP_KX = 27
"""Friction map: x wave numbers of the MAP_WAVES waves (1/m); then PC_MAP_KY, PC_MAP_PHASE."""
PC_MAP_KY = PC_MAP_KX + MAP_WAVES
"""Friction map: y wave numbers (1/m)."""
PC_MAP_PHASE = PC_MAP_KY + MAP_WAVES
"""Friction map: phases (rad)."""
PC_SIZE = PC_MAP_PHASE + MAP_WAVES
"""Length of the plant vector."""

# --- observer constants (index of each entry of the observer vector; observer.py fills it)
OC_MAX_TILT = 0
"""Command limit (rad)."""
OC_KALMAN = 1
"""1.0: Kalman filter; 0.0: low-passed finite difference."""
OC_A01 = 2
"""Kalman model: position change per unit velocity (T)."""
OC_A02 = 3
"""Kalman model: position change per unit tilt."""
OC_A12 = 4
"""Kalman model: velocity change per unit tilt."""
OC_A22 = 5
"""Kalman model: tilt kept per period (1 - lag)."""
OC_B2 = 6
"""Kalman model: tilt gained per unit command (lag)."""
OC_K0 = 7
"""Kalman gain of the position; velocity's and tilt's follow."""
OC_LOWPASS_ALPHA = 10
"""Low-pass: filter factor per period, 1 - exp(-T/tau)."""
OC_PERIOD = 11
"""Control period T (s)."""
OC_SIZE = 12
"""Length of the observer vector."""


# --- pure per-plate functions of floats ------------------------------------------------------
@njit
def _clip(x: float, lo: float, hi: float) -> float:
    """``np.clip`` of one float (NaN passes through, as in NumPy)."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@njit
def _map_friction(x: float, y: float, k: Floats) -> float:
    """Speed removed by rolling resistance this sub-step at (x, y) under the friction map:
    mu_r*(1 + A*f(x, y))*g*dt, f the mean of the map's plane waves."""
    total = 0.0
    for j in range(MAP_WAVES):
        total += math.sin(x * k[PC_MAP_KX + j] + y * k[PC_MAP_KY + j] + k[PC_MAP_PHASE + j])
    f = total / MAP_WAVES
    return k[PC_MAP_BASE] * (1.0 + k[PC_MAP_AMP] * f) * k[PC_MAP_SCALE]


@njit
def _drive(alpha: float, k: Floats) -> float:
    """Velocity change per sub-step of the plate angle ``alpha`` (rad)."""
    if k[PC_NONLINEAR] != 0.0:
        return math.sin(alpha) * k[PC_DRIVE_GAIN]
    return alpha * k[PC_DRIVE_GAIN]


class Axis(NamedTuple):
    """One axis of one plate within a control period (floats: numba keeps them in registers)."""

    x: float
    """Ball position (m)."""
    v: float
    """Ball velocity (m/s)."""
    tilt: float
    """Servo angle (rad)."""
    drive: float
    """Velocity change per sub-step of the plate angle (m/s; :func:`_drive`)."""


class Servo(NamedTuple):
    """What one axis's servo does over a control period (constant within it)."""

    goal: float
    """The angle it moves to (rad): the applied command, or its angle inside the dead band."""
    moving: bool
    """The goal differs from the angle (else the angle, and so the drive, stay as they are)."""
    offset: float
    """Levelling offset of the axis (rad)."""
    phase: float
    """Vibration phase of the axis (rad)."""


@njit
def _axis_substep(i: int, t0: float, friction: float, axis: Axis, servo: Servo,
                  k: Floats) -> Axis:
    """Physics sub-step ``i`` of one axis of a period that started at ``t0`` s, with the speed
    ``friction`` removed by rolling resistance (m/s): servo move, drive, viscous loss,
    centripetal term, rolling resistance, position, wall."""
    x, v, tilt, drive = axis
    step = 0.0
    if servo.moving:
        step = _clip((servo.goal - tilt) * k[PC_LAG], -k[PC_MAX_STEP], k[PC_MAX_STEP])
        tilt = tilt + step
    vib = k[PC_VIB_AMP] > 0.0
    if servo.moving or vib:
        alpha = tilt + servo.offset if k[PC_HAS_OFFSET] != 0.0 else tilt
        if vib:
            t = t0 + (i + 1) * k[PC_DT]
            alpha = alpha + k[PC_VIB_AMP] * math.sin(k[PC_VIB_W] * t + servo.phase)
        drive = _drive(alpha, k)
    v = v * k[PC_VISCOUS] + drive
    if servo.moving and k[PC_NONLINEAR] != 0.0:  # (1+kappa) a += x * alpha_dot^2
        v = v + x * (step * step) * k[PC_CENTRIPETAL_GAIN]
    if friction > 0.0:  # removes up to `friction` of speed, never reverses the ball
        v = v - _clip(v, -friction, friction)
    x = x + v * k[PC_DT]
    if k[PC_WALLS] != 0.0 and abs(x) > k[PC_HALF_WIDTH]:
        x = math.copysign(k[PC_TWO_HALF_WIDTH] - abs(x), x)
        v = k[PC_NEG_RESTITUTION] * v
    return Axis(x, v, tilt, drive)


@njit
def _axis_start(k: Floats, a: int, x: float, v: float, tilt: float, cmd: float,
                phase: float) -> tuple[Axis, Servo]:
    """Axis ``a`` (0: x, 1: y) at the start of a period: position ``x`` m, velocity ``v`` m/s
    (the period's kick included), servo angle ``tilt`` rad, applied command ``cmd`` rad,
    vibration phase ``phase`` rad. While the angle is constant its drive is computed once."""
    # Servo goal: the applied command, unless within the dead band of the current angle.
    goal = cmd if abs(cmd - tilt) > k[PC_DEADBAND] else tilt
    offset = k[PC_OFFSET_X + a]
    drive = _drive(tilt + offset if k[PC_HAS_OFFSET] != 0.0 else tilt, k)
    return Axis(x, v, tilt, drive), Servo(goal, goal != tilt, offset, phase)


@njit
def plate_period(k: Floats, ax: Axis, sx: Servo, ay: Axis, sy: Servo,
                 t0: float) -> tuple[Axis, Axis]:
    """One control period of one plate that has not failed, from its axes ``ax``, ``ay`` and
    their servos ``sx``, ``sy`` (:func:`_axis_start`) at time ``t0`` s; ``k`` the plant tuple.
    Returns the two axes at the end of the period."""
    friction = k[PC_ROLLING]
    for i in range(int(k[PC_SUBSTEPS])):
        if k[PC_HAS_MAP] != 0.0:
            friction = _map_friction(ax.x, ay.x, k)
        ax = _axis_substep(i, t0, friction, ax, sx, k)
        ay = _axis_substep(i, t0, friction, ay, sy, k)
    return ax, ay


@njit
def measure_axis(k: Floats, x: float, normal: float) -> float:
    """Touch-screen reading of one axis: ``x`` + std * ``normal``, rounded to the
    quantisation step (half to even, as ``np.round``)."""
    if k[PC_NOISE_STD] > 0.0:
        x = x + k[PC_NOISE_STD] * normal
    if k[PC_QUANT] > 0.0:
        x = np.rint(x / k[PC_QUANT]) * k[PC_QUANT]
    return x


class Estimate(NamedTuple):
    """One axis's observer estimate (floats)."""

    p: float
    """Position (m)."""
    v: float
    """Velocity (m/s)."""
    tilt: float
    """Tilt (rad)."""


@njit
def observe_axis(o: Floats, started: bool, e: Estimate, z: float,
                 applied: float) -> Estimate:
    """Observer update of one axis's estimate ``e`` with the measured position ``z`` (m) and
    the command ``applied`` (rad) leaving the observer's delay line; ``o`` the observer
    tuple. Returns the new estimate."""
    if not started:  # the first measurement initialises the position
        return Estimate(z, 0.0, 0.0)
    p, v, tilt = e
    if o[OC_KALMAN] != 0.0:  # predict with the model, correct with the measurement
        p_pred = p + o[OC_A01] * v + o[OC_A02] * tilt
        v_pred = v + o[OC_A12] * tilt
        a_pred = o[OC_A22] * tilt + o[OC_B2] * applied
        innov = z - p_pred
        return Estimate(p_pred + o[OC_K0] * innov, v_pred + o[OC_K0 + 1] * innov,
                        a_pred + o[OC_K0 + 2] * innov)
    v_fd = (z - p) / o[OC_PERIOD]
    return Estimate(z, v + o[OC_LOWPASS_ALPHA] * (v_fd - v), applied)


# --- the batch arrays, in named tuples -------------------------------------------------------
class PlantArrays(NamedTuple):
    """The plant state of B plates as the kernels read (and, as ``*_out``, write) it: the
    arrays of a :class:`~snnctl.physics.plant.PlantState`, in its order (so ``tuple(state)``
    is one), C-contiguous."""

    pos_m: np.ndarray
    """(B, 2) float64 ball position (m), axis (x, y) last."""
    vel_m_s: np.ndarray
    """(B, 2) float64 ball velocity (m/s)."""
    tilt_rad: np.ndarray
    """(B, 2) float64 servo angle (rad)."""
    cmd_queue_rad: np.ndarray
    """(B, delay, 2) float64 commands waiting in the servo's delay line (rad), oldest first."""
    applied_cmd_rad: np.ndarray
    """(B, 2) float64 the command the servo tracks this period (rad; written, never read)."""
    t_s: np.ndarray
    """(B,) float64 time since the episode start (s)."""
    vib_phase_rad: np.ndarray
    """(B, 2) float64 vibration phase (rad; read only: the next state shares it)."""
    failed: np.ndarray
    """(B,) bool: the ball has left the movement space."""


class ObserverArrays(NamedTuple):
    """The observer state of B plates: the arrays of an
    :class:`~snnctl.physics.observer.ObserverState`, in its order."""

    est: np.ndarray
    """(B, 2, 3) float64 estimate per axis: position (m), velocity (m/s), tilt (rad)."""
    cmd_queue_rad: np.ndarray
    """(B, delay, 2) float64 commands sent but not yet applied (rad), oldest first."""
    started: np.ndarray
    """(B,) bool: a first measurement has been seen."""


class NoiseArrays(NamedTuple):
    """The noise buffers of B plates (:class:`~snnctl.physics.plant.NoiseStreams`)."""

    entry: np.ndarray
    """(B,) int64 the next entry of each plate's buffers (advanced by a draw)."""
    kick: np.ndarray
    """(B, block, 2) float64 velocity kicks (m/s)."""
    meas: np.ndarray
    """(B, block, 2) float64 standard normals of the sensor noise."""


class Inputs(NamedTuple):
    """A plate batch's inputs of one control period besides its state."""

    cmd: np.ndarray
    """(B, 2) float64 commanded tilt (rad), clipped to +-max_tilt here."""
    active: np.ndarray
    """(B,) bool the plates that draw noise (the others get zeros)."""
    plant: np.ndarray
    """(PC_SIZE,) float64 the plant vector (``PC_*``)."""
    observer: np.ndarray
    """(OC_SIZE,) float64 the observer vector (``OC_*``)."""


class Readings(NamedTuple):
    """What a plate batch's control period measured and sent."""

    meas: np.ndarray
    """(B, 2) float64 measured position (m)."""
    cmd: np.ndarray
    """(B, 2) float64 the command clipped to +-max_tilt (rad)."""


class Scratch(NamedTuple):
    """Per-call work rows of a batch period (written before they are read)."""

    kick: np.ndarray
    """(B, 2) float64 the period's velocity kick (m/s)."""
    normal: np.ndarray
    """(B, 2) float64 the period's sensor noise (standard normals)."""
    observed: np.ndarray
    """(B, 2) float64 the command leaving the observer's delay line (rad)."""


class Period(NamedTuple):
    """What a plate batch's control period reads."""

    plant: PlantArrays
    """The plant state."""
    observer: ObserverArrays
    """The observer state."""
    noise: NoiseArrays
    """The noise buffers (``entry`` advances)."""
    inputs: Inputs
    """The command, the active plates and the constants."""


class Outcome(NamedTuple):
    """What a plate batch's control period writes (arrays shaped like their inputs)."""

    plant: PlantArrays
    """The next plant state (its ``vib_phase_rad`` is not written)."""
    observer: ObserverArrays
    """The next observer state."""
    readings: Readings
    """The measured position and the clipped command."""


# --- rows lo..hi of the batch arrays (a chunk of plates; arrays cross no call per plate) -----
CHUNK_PLATES = 64
"""Plates per chunk: the kernels loop over chunks (split over threads in the parallel ones)
and each phase runs over a chunk's plates, so no array is handed to a function per plate."""


@njit
def clip_rows(lo: int, hi: int, limit: float, cmd: np.ndarray, cmd_out: np.ndarray) -> None:
    """Rows lo..hi of ``cmd`` (B, 2) clipped to +-``limit`` into ``cmd_out``."""
    for b in range(lo, hi):
        cmd_out[b, 0] = _clip(cmd[b, 0], -limit, limit)
        cmd_out[b, 1] = _clip(cmd[b, 1], -limit, limit)


@njit
def shift_rows(lo: int, hi: int, queue: np.ndarray, cmd: np.ndarray, queue_out: np.ndarray,
               applied_out: np.ndarray) -> None:
    """Delay lines of rows lo..hi: the oldest command of ``queue`` (B, delay, 2) leaves to
    ``applied_out`` (B, 2) (it applies now) and ``cmd`` (B, 2) enters at the back of
    ``queue_out``; without delay ``cmd`` applies at once."""
    delay = queue.shape[1]
    for b in range(lo, hi):
        for a in range(2):
            if delay == 0:
                applied_out[b, a] = cmd[b, a]
                continue
            applied_out[b, a] = queue[b, 0, a]
            for j in range(delay - 1):
                queue_out[b, j, a] = queue[b, j + 1, a]
            queue_out[b, delay - 1, a] = cmd[b, a]


@njit
def advance_rows(lo: int, hi: int, k: Floats, s: PlantArrays, kick: np.ndarray,
                 out: PlantArrays) -> None:
    """The plant step of rows lo..hi (:func:`plate_period`): reads the state ``s``, the
    command applied this period (``out.applied_cmd_rad``, written before) and the kick
    (B, 2), writes the rows of ``out``. A failed plate keeps its last state."""
    hw = k[PC_HALF_WIDTH]
    pos, vel, tilt, t_s, phase, applied = (s.pos_m, s.vel_m_s, s.tilt_rad, s.t_s,
                                           s.vib_phase_rad, out.applied_cmd_rad)
    for b in range(lo, hi):
        if s.failed[b]:
            for a in range(2):
                out.pos_m[b, a], out.vel_m_s[b, a], out.tilt_rad[b, a] = (pos[b, a], vel[b, a],
                                                                          tilt[b, a])
            out.t_s[b] = t_s[b]
            out.failed[b] = True
            continue
        ax, sx = _axis_start(k, 0, pos[b, 0], vel[b, 0] + kick[b, 0], tilt[b, 0],
                             applied[b, 0], phase[b, 0])
        ay, sy = _axis_start(k, 1, pos[b, 1], vel[b, 1] + kick[b, 1], tilt[b, 1],
                             applied[b, 1], phase[b, 1])
        ax, ay = plate_period(k, ax, sx, ay, sy, t_s[b])
        out.pos_m[b, 0], out.pos_m[b, 1] = ax.x, ay.x
        out.vel_m_s[b, 0], out.vel_m_s[b, 1] = ax.v, ay.v
        out.tilt_rad[b, 0], out.tilt_rad[b, 1] = ax.tilt, ay.tilt
        out.t_s[b] = t_s[b] + k[PC_PERIOD]
        out.failed[b] = k[PC_WALLS] == 0.0 and (abs(ax.x) > hw or abs(ay.x) > hw)


@njit
def measure_rows(lo: int, hi: int, k: Floats, pos: np.ndarray, normal: np.ndarray,
                 out: np.ndarray) -> None:
    """:func:`measure_axis` of rows lo..hi: ``pos``, ``normal``, ``out`` (B, 2)."""
    for b in range(lo, hi):
        out[b, 0] = measure_axis(k, pos[b, 0], normal[b, 0])
        out[b, 1] = measure_axis(k, pos[b, 1], normal[b, 1])


@njit
def observe_rows(lo: int, hi: int, o: Floats, s: ObserverArrays, z: np.ndarray,
                 applied: np.ndarray, out: ObserverArrays) -> None:
    """:func:`observe_axis` of rows lo..hi: the estimates and ``started`` of ``s`` into
    ``out`` (its queue is not written here), with the measured position ``z`` and the
    command leaving the observer's delay line ``applied`` (B, 2)."""
    est, est_out = s.est, out.est
    for b in range(lo, hi):
        for a in range(2):
            e = observe_axis(o, s.started[b], Estimate(est[b, a, 0], est[b, a, 1], est[b, a, 2]),
                             z[b, a], applied[b, a])
            est_out[b, a, 0], est_out[b, a, 1], est_out[b, a, 2] = e.p, e.v, e.tilt
        out.started[b] = True


@njit
def take_rows(lo: int, hi: int, active: np.ndarray, noise: NoiseArrays, kick: np.ndarray,
              normal: np.ndarray) -> None:
    """Rows lo..hi's draws of this period from their buffers (``noise``, whose entry
    advances) into ``kick``, ``normal`` (B, 2); a plate outside ``active`` (B,) draws nothing
    and gets zeros. The caller refills exhausted buffers first (an exhausted index reads the
    last entry, never past it)."""
    index, kick_buf, meas_buf = noise
    last = kick_buf.shape[1] - 1
    for b in range(lo, hi):
        if not active[b]:
            kick[b, 0] = kick[b, 1] = normal[b, 0] = normal[b, 1] = 0.0
            continue
        i = min(index[b], last)
        index[b] += 1
        kick[b, 0], kick[b, 1] = kick_buf[b, i, 0], kick_buf[b, i, 1]
        normal[b, 0], normal[b, 1] = meas_buf[b, i, 0], meas_buf[b, i, 1]


FIRST_ROW = np.int64(0)
"""Row 0 as an int64 (a literal 0 would compile the row functions a second time)."""


@njit
def _chunks(n: int) -> int:
    """Number of chunks of :data:`CHUNK_PLATES` plates covering ``n`` plates."""
    return (n + CHUNK_PLATES - 1) // CHUNK_PLATES


@njit
def _rows_of(chunk: int, n: int) -> tuple[int, int]:
    """(lo, hi): the rows of chunk ``chunk`` of a batch of ``n`` plates."""
    return chunk * CHUNK_PLATES, min(n, (chunk + 1) * CHUNK_PLATES)


# --- the batch kernels -----------------------------------------------------------------------
# The drivers called from Python take each named tuple above as the plain tuple of its fields
# (``tuple(state)``; a named tuple itself works too) and name it first thing: numba's
# dispatcher types a plain tuple of arrays in C, a named tuple at about a microsecond more per
# argument (its class and field names go into the type's fingerprint), which is several
# percent of a one-plate step.
#
# Each batch kernel has a serial and a threaded driver, identical but for ``range`` /
# ``prange``: two functions, because numba's cache keys a compiled function by its code and
# argument types, not by its ``parallel`` option (one body compiled twice would share a slot).
# The threaded one hands its (unsigned) prange index on as int64, so that both call the same
# compiled chunk functions.
@njit
def _plant_chunk(chunk: int, k: Floats, s: PlantArrays, cmd: np.ndarray, kick: np.ndarray,
                 clipped: np.ndarray, out: PlantArrays) -> None:
    """The plant step of one chunk of plates: the command ``cmd`` (B, 2) clipped to
    +-max_tilt (into ``clipped``), the servo's delay line, then :func:`advance_rows`."""
    lo, hi = _rows_of(chunk, s.pos_m.shape[0])
    clip_rows(lo, hi, k[PC_MAX_TILT], cmd, clipped)
    shift_rows(lo, hi, s.cmd_queue_rad, clipped, out.cmd_queue_rad, out.applied_cmd_rad)
    advance_rows(lo, hi, k, s, kick, out)


@njit
def plant_serial(state: PlantArrays, cmd: np.ndarray, kick: np.ndarray, c: np.ndarray,
                 out: PlantArrays) -> None:
    """The plant step of a batch (:func:`_plant_chunk`), one chunk after the other: the state
    ``state``, the command and the kick (B, 2), the plant vector ``c``; writes ``out`` (its
    ``vib_phase_rad`` excepted)."""
    s, o = PlantArrays(*state), PlantArrays(*out)
    k = to_fixed_tuple(c, PC_SIZE)
    clipped = np.empty((s.pos_m.shape[0], 2))
    for chunk in range(_chunks(s.pos_m.shape[0])):
        _plant_chunk(chunk, k, s, cmd, kick, clipped, o)


@njit(parallel=True)
def plant_parallel(state: PlantArrays, cmd: np.ndarray, kick: np.ndarray, c: np.ndarray,
                   out: PlantArrays) -> None:
    """:func:`plant_serial` with its chunks split over numba's threads (the same numbers;
    the threaded loop names its arguments inside, see :func:`batch_parallel`)."""
    k = to_fixed_tuple(c, PC_SIZE)
    n = PlantArrays(*state).pos_m.shape[0]
    clipped = np.empty((n, 2))
    for chunk in prange(_chunks(n)):
        _plant_chunk(np.int64(chunk), k, PlantArrays(*state), cmd, kick, clipped,
                     PlantArrays(*out))


@njit
def measure_batch(pos: np.ndarray, normal: np.ndarray, c: np.ndarray, out: np.ndarray) -> None:
    """The sensor of every plate: ``pos``, ``normal``, ``out`` (B, 2)."""
    measure_rows(FIRST_ROW, pos.shape[0], to_fixed_tuple(c, PC_SIZE), pos, normal, out)


@njit
def observe_batch(state: ObserverArrays, z: np.ndarray, cmd: np.ndarray, oc: np.ndarray,
                  out: ObserverArrays) -> None:
    """The observer update of every plate: the state ``state``, the measured position ``z``
    and the command ``cmd`` (B, 2) (clipped to +-max_tilt), the observer vector ``oc``;
    writes ``out``."""
    s, so = ObserverArrays(*state), ObserverArrays(*out)
    o = to_fixed_tuple(oc, OC_SIZE)
    n = s.est.shape[0]
    clipped, applied = np.empty((n, 2)), np.empty((n, 2))
    clip_rows(FIRST_ROW, n, o[OC_MAX_TILT], cmd, clipped)
    shift_rows(FIRST_ROW, n, s.cmd_queue_rad, clipped, so.cmd_queue_rad, applied)
    observe_rows(FIRST_ROW, n, o, s, z, applied, so)


@njit
def take_noise_batch(active: np.ndarray, index: np.ndarray, kick_buf: np.ndarray,
                     meas_buf: np.ndarray, kick: np.ndarray, normal: np.ndarray) -> None:
    """The period's draws of every plate (:func:`take_rows`)."""
    take_rows(FIRST_ROW, index.shape[0], active, NoiseArrays(index, kick_buf, meas_buf), kick,
              normal)


BATCH_ARRAYS = ("state.pos_m", "state.vel_m_s", "state.tilt_rad", "state.cmd_queue_rad",
                "state.t_s", "state.vib_phase_rad", "state.failed", "cmd_rad", "active",
                "noise._index", "noise._kick", "noise._meas", "obs_state.est",
                "obs_state.cmd_queue_rad", "obs_state.started")
"""Names of the batch kernels' input arrays, in order: a return value k >= 1 means that
array k - 1 has the wrong shape."""
NEEDS_REFILL = -1
"""The batch kernels' return value when an active plate's noise buffer is exhausted
(nothing was computed: refill, then call again)."""


@njit
def _bad_shape(p: Period) -> int:
    """0 when the arrays of ``p`` have the shapes of one batch of ``B`` plates, else 1 + the
    position in :data:`BATCH_ARRAYS` of the first that does not (the kernels do not check
    bounds)."""
    s, obs, noise = p.plant, p.observer, p.noise
    n = s.pos_m.shape[0]
    pairs = (s.pos_m.shape, s.vel_m_s.shape, s.tilt_rad.shape, s.vib_phase_rad.shape,
             p.inputs.cmd.shape)
    for j, at in enumerate((0, 1, 2, 5, 7)):
        if pairs[j][0] != n or pairs[j][1] != 2:
            return at + 1
    if s.cmd_queue_rad.shape[0] != n or s.cmd_queue_rad.shape[2] != 2:
        return 4
    rows = (s.t_s.shape[0], s.failed.shape[0], p.inputs.active.shape[0], noise.entry.shape[0])
    for j, at in enumerate((4, 6, 8, 9)):
        if rows[j] != n:
            return at + 1
    kick = noise.kick.shape
    if kick[0] != n or kick[1] < 1 or kick[2] != 2:
        return 11
    if noise.meas.shape != kick:
        return 12
    if obs.est.shape[0] != n or obs.est.shape[1] != 2 or obs.est.shape[2] != 3:
        return 13
    queue = obs.cmd_queue_rad.shape
    if queue[0] != n or queue[1] != s.cmd_queue_rad.shape[1] or queue[2] != 2:
        return 14
    if obs.started.shape[0] != n:
        return 15
    return 0


@njit
def _batch_ready(p: Period) -> int:
    """0 when the period ``p`` can run; else 1 + the position in :data:`BATCH_ARRAYS` of an
    array whose shape is wrong, or :data:`NEEDS_REFILL`."""
    bad = _bad_shape(p)
    if bad:
        return bad
    active, index, block = p.inputs.active, p.noise.entry, p.noise.kick.shape[1]
    for b in range(index.shape[0]):
        if active[b] and index[b] >= block:
            return NEEDS_REFILL
    return 0


@njit
def _batch_chunk(chunk: int, k: Floats, o: Floats, p: Period, work: Scratch,
                 out: Outcome) -> None:
    """One control period of one chunk of plates (``k``, ``o``: the plant and observer
    tuples): the period's noise (:func:`take_rows`), the command clipped to +-max_tilt (into
    ``out.readings.cmd``), the plant (:func:`shift_rows`, :func:`advance_rows`), the sensor
    (:func:`measure_rows`) and the observer (:func:`shift_rows`, :func:`observe_rows`)."""
    lo, hi = _rows_of(chunk, p.plant.pos_m.shape[0])
    s, new, meas, cmd = p.plant, out.plant, out.readings.meas, out.readings.cmd
    take_rows(lo, hi, p.inputs.active, p.noise, work.kick, work.normal)
    clip_rows(lo, hi, k[PC_MAX_TILT], p.inputs.cmd, cmd)
    shift_rows(lo, hi, s.cmd_queue_rad, cmd, new.cmd_queue_rad, new.applied_cmd_rad)
    advance_rows(lo, hi, k, s, work.kick, new)
    measure_rows(lo, hi, k, new.pos_m, work.normal, meas)
    shift_rows(lo, hi, p.observer.cmd_queue_rad, cmd, out.observer.cmd_queue_rad,
               work.observed)
    observe_rows(lo, hi, o, p.observer, meas, work.observed, out.observer)


@njit
def _period(state: PlantArrays, obs: ObserverArrays, noise: NoiseArrays,
            inputs: Inputs) -> Period:
    """The drivers' arguments that a period reads, named."""
    return Period(PlantArrays(*state), ObserverArrays(*obs), NoiseArrays(*noise), Inputs(*inputs))


@njit
def _outcome(new: PlantArrays, new_obs: ObserverArrays, readings: Readings) -> Outcome:
    """The drivers' arguments that a period writes, named."""
    return Outcome(PlantArrays(*new), ObserverArrays(*new_obs), Readings(*readings))


@njit
def batch_serial(state: PlantArrays, obs: ObserverArrays, noise: NoiseArrays, inputs: Inputs,
                 new: PlantArrays, new_obs: ObserverArrays, readings: Readings) -> int:
    """One control period of a :class:`~snnctl.physics.batch.PlateBatch`
    (:func:`_batch_chunk`), one chunk after the other: reads the plant and observer state,
    the noise buffers (advancing their index) and the inputs, writes ``new``, ``new_obs`` (its
    ``vib_phase_rad`` excepted) and ``readings`` (arrays shaped like their inputs). Returns 0;
    or, computing nothing, :data:`NEEDS_REFILL`, or 1 + the position in :data:`BATCH_ARRAYS`
    of an array whose shape is wrong."""
    p = _period(state, obs, noise, inputs)
    code = _batch_ready(p)
    if code:
        return code
    k, o = to_fixed_tuple(p.inputs.plant, PC_SIZE), to_fixed_tuple(p.inputs.observer, OC_SIZE)
    n = p.plant.pos_m.shape[0]
    work = Scratch(np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2)))
    out = _outcome(new, new_obs, readings)
    for chunk in range(_chunks(n)):
        _batch_chunk(chunk, k, o, p, work, out)
    return 0


@njit(parallel=True)
def batch_parallel(state: PlantArrays, obs: ObserverArrays, noise: NoiseArrays,
                   inputs: Inputs, new: PlantArrays, new_obs: ObserverArrays,
                   readings: Readings) -> int:
    """:func:`batch_serial` with its chunks split over numba's threads (the same numbers).
    The threaded loop names its arguments inside: numba hands it no nested named tuple, and a
    flat one only when made by its class right there (like ``work``)."""
    p = _period(state, obs, noise, inputs)
    code = _batch_ready(p)
    if code:
        return code
    k, o = to_fixed_tuple(p.inputs.plant, PC_SIZE), to_fixed_tuple(p.inputs.observer, OC_SIZE)
    n = p.plant.pos_m.shape[0]
    work = Scratch(np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2)))
    for chunk in prange(_chunks(n)):
        _batch_chunk(np.int64(chunk), k, o, _period(state, obs, noise, inputs), work,
                     _outcome(new, new_obs, readings))
    return 0
