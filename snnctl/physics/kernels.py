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
(:func:`plate_period`, :func:`measure_axis`, :func:`observe_axis`): no array is handed to a
function per plate, so numba keeps the state in registers and counts no references per
plate (atomic counts that two threads would fight over). Parameters arrive as one read-only
float64 vector, named by the ``PC_*`` (plant) and ``OC_*`` (observer) indices below (flags
stored as 0.0 / 1.0), and become a tuple of floats once per call.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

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
def _map_friction(x: float, y: float, k) -> float:
    """Speed removed by rolling resistance this sub-step at (x, y) under the friction map:
    mu_r*(1 + A*f(x, y))*g*dt, f the mean of the map's plane waves."""
    total = 0.0
    for j in range(MAP_WAVES):
        total += math.sin(x * k[PC_MAP_KX + j] + y * k[PC_MAP_KY + j] + k[PC_MAP_PHASE + j])
    f = total / MAP_WAVES
    return k[PC_MAP_BASE] * (1.0 + k[PC_MAP_AMP] * f) * k[PC_MAP_SCALE]


@njit
def _drive(alpha: float, k) -> float:
    """Velocity change per sub-step of the plate angle ``alpha`` (rad)."""
    if k[PC_NONLINEAR] != 0.0:
        return math.sin(alpha) * k[PC_DRIVE_GAIN]
    return alpha * k[PC_DRIVE_GAIN]


@njit
def _axis_substep(i: int, x: float, v: float, tilt: float, goal: float, moving: bool,
                  drive: float, offset: float, t0: float, phase: float, friction: float, k):
    """Physics sub-step ``i`` of one axis: servo move, drive, viscous loss, centripetal term,
    rolling resistance, position, wall. Returns (x, v, tilt, drive)."""
    step = 0.0
    if moving:
        step = _clip((goal - tilt) * k[PC_LAG], -k[PC_MAX_STEP], k[PC_MAX_STEP])
        tilt = tilt + step
    vib = k[PC_VIB_AMP] > 0.0
    if moving or vib:
        alpha = tilt + offset if k[PC_HAS_OFFSET] != 0.0 else tilt
        if vib:
            t = t0 + (i + 1) * k[PC_DT]
            alpha = alpha + k[PC_VIB_AMP] * math.sin(k[PC_VIB_W] * t + phase)
        drive = _drive(alpha, k)
    v = v * k[PC_VISCOUS] + drive
    if moving and k[PC_NONLINEAR] != 0.0:  # (1+kappa) a += x * alpha_dot^2
        v = v + x * (step * step) * k[PC_CENTRIPETAL_GAIN]
    if friction > 0.0:  # removes up to `friction` of speed, never reverses the ball
        v = v - _clip(v, -friction, friction)
    x = x + v * k[PC_DT]
    if k[PC_WALLS] != 0.0 and abs(x) > k[PC_HALF_WIDTH]:
        x = math.copysign(k[PC_TWO_HALF_WIDTH] - abs(x), x)
        v = k[PC_NEG_RESTITUTION] * v
    return x, v, tilt, drive


@njit
def plate_period(k, x: float, y: float, vx: float, vy: float, tx: float, ty: float,
                 ux: float, uy: float, t0: float, px: float, py: float):
    """One control period of one plate that has not failed: position (x, y) m, velocity
    (vx, vy) m/s (the period's kick included), servo angle (tx, ty) rad, applied command
    (ux, uy) rad, time t0 s, vibration phase (px, py) rad; ``k`` the plant tuple.
    Returns (x, y, vx, vy, tx, ty) at the end of the period."""
    # Servo goal: the applied command, unless within the dead band of the current angle.
    gx = ux if abs(ux - tx) > k[PC_DEADBAND] else tx
    gy = uy if abs(uy - ty) > k[PC_DEADBAND] else ty
    mx, my = gx != tx, gy != ty
    ox, oy = k[PC_OFFSET_X], k[PC_OFFSET_X + 1]
    # While an axis's angle is constant over the period its drive is computed once.
    dx = _drive(tx + ox if k[PC_HAS_OFFSET] != 0.0 else tx, k)
    dy = _drive(ty + oy if k[PC_HAS_OFFSET] != 0.0 else ty, k)
    friction = k[PC_ROLLING]
    for i in range(int(k[PC_SUBSTEPS])):
        if k[PC_HAS_MAP] != 0.0:
            friction = _map_friction(x, y, k)
        x, vx, tx, dx = _axis_substep(i, x, vx, tx, gx, mx, dx, ox, t0, px, friction, k)
        y, vy, ty, dy = _axis_substep(i, y, vy, ty, gy, my, dy, oy, t0, py, friction, k)
    return x, y, vx, vy, tx, ty


@njit
def measure_axis(k, x: float, normal: float) -> float:
    """Touch-screen reading of one axis: ``x`` + std * ``normal``, rounded to the
    quantisation step (half to even, as ``np.round``)."""
    if k[PC_NOISE_STD] > 0.0:
        x = x + k[PC_NOISE_STD] * normal
    if k[PC_QUANT] > 0.0:
        x = np.rint(x / k[PC_QUANT]) * k[PC_QUANT]
    return x


@njit
def observe_axis(o, started: bool, p: float, v: float, tilt: float, z: float,
                 applied: float):
    """Observer update of one axis's estimate (position m, velocity m/s, tilt rad) with the
    measured position ``z`` and the command ``applied`` leaving the observer's delay line;
    ``o`` the observer tuple. Returns the new (p, v, tilt)."""
    if not started:  # the first measurement initialises the position
        return z, 0.0, 0.0
    if o[OC_KALMAN] != 0.0:  # predict with the model, correct with the measurement
        p_pred = p + o[OC_A01] * v + o[OC_A02] * tilt
        v_pred = v + o[OC_A12] * tilt
        a_pred = o[OC_A22] * tilt + o[OC_B2] * applied
        innov = z - p_pred
        return (p_pred + o[OC_K0] * innov, v_pred + o[OC_K0 + 1] * innov,
                a_pred + o[OC_K0 + 2] * innov)
    v_fd = (z - p) / o[OC_PERIOD]
    return z, v + o[OC_LOWPASS_ALPHA] * (v_fd - v), applied


# --- rows lo..hi of the batch arrays (a chunk of plates; arrays cross no call per plate) -----
CHUNK_PLATES = 64
"""Plates per chunk: the kernels loop over chunks (split over threads in the parallel ones)
and each phase runs over a chunk's plates, so no array is handed to a function per plate."""


@njit
def clip_rows(lo, hi, limit: float, cmd, cmd_out) -> None:
    """Rows lo..hi of ``cmd`` (B, 2) clipped to +-``limit`` into ``cmd_out``."""
    for b in range(lo, hi):
        cmd_out[b, 0] = _clip(cmd[b, 0], -limit, limit)
        cmd_out[b, 1] = _clip(cmd[b, 1], -limit, limit)


@njit
def shift_rows(lo, hi, queue, cmd, queue_out, applied_out) -> None:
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
def advance_rows(lo, hi, k, pos, vel, tilt, t_s, phase, failed, applied, kick, pos_out,
                 vel_out, tilt_out, t_out, failed_out) -> None:
    """The plant step of rows lo..hi (:func:`plate_period`): reads the state (``pos``,
    ``vel``, ``tilt``, ``phase`` (B, 2); ``t_s``, ``failed`` (B,)), the applied command and
    the kick (B, 2), writes the ``*_out`` rows. A failed plate keeps its last state."""
    hw = k[PC_HALF_WIDTH]
    for b in range(lo, hi):
        if failed[b]:
            for a in range(2):
                pos_out[b, a], vel_out[b, a], tilt_out[b, a] = pos[b, a], vel[b, a], tilt[b, a]
            t_out[b] = t_s[b]
            failed_out[b] = True
            continue
        x, y, vx, vy, tx, ty = plate_period(
            k, pos[b, 0], pos[b, 1], vel[b, 0] + kick[b, 0], vel[b, 1] + kick[b, 1],
            tilt[b, 0], tilt[b, 1], applied[b, 0], applied[b, 1], t_s[b], phase[b, 0],
            phase[b, 1])
        pos_out[b, 0], pos_out[b, 1] = x, y
        vel_out[b, 0], vel_out[b, 1] = vx, vy
        tilt_out[b, 0], tilt_out[b, 1] = tx, ty
        t_out[b] = t_s[b] + k[PC_PERIOD]
        failed_out[b] = k[PC_WALLS] == 0.0 and (abs(x) > hw or abs(y) > hw)


@njit
def measure_rows(lo, hi, k, pos, normal, out) -> None:
    """:func:`measure_axis` of rows lo..hi: ``pos``, ``normal``, ``out`` (B, 2)."""
    for b in range(lo, hi):
        out[b, 0] = measure_axis(k, pos[b, 0], normal[b, 0])
        out[b, 1] = measure_axis(k, pos[b, 1], normal[b, 1])


@njit
def observe_rows(lo, hi, o, est, started, z, applied, est_out, started_out) -> None:
    """:func:`observe_axis` of rows lo..hi: ``est`` (B, 2, 3) (position, velocity, tilt per
    axis), ``started`` (B,), the measured position ``z`` and the command leaving the
    observer's delay line ``applied`` (B, 2)."""
    for b in range(lo, hi):
        for a in range(2):
            est_out[b, a, 0], est_out[b, a, 1], est_out[b, a, 2] = observe_axis(
                o, started[b], est[b, a, 0], est[b, a, 1], est[b, a, 2], z[b, a],
                applied[b, a])
        started_out[b] = True


@njit
def take_rows(lo, hi, active, index, kick_buf, meas_buf, kick, normal) -> None:
    """Rows lo..hi's draws of this period from their buffers (``kick_buf``, ``meas_buf``
    (B, block, 2) at ``index`` (B,), which advances) into ``kick``, ``normal`` (B, 2); a plate
    outside ``active`` (B,) draws nothing and gets zeros. The caller refills exhausted
    buffers first (an exhausted index reads the last entry, never past it)."""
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


# --- the batch kernels -----------------------------------------------------------------------
# Each batch kernel has a serial and a threaded driver, identical but for ``range`` /
# ``prange``: two functions, because numba's cache keys a compiled function by its code and
# argument types, not by its ``parallel`` option (one body compiled twice would share a slot).
# The threaded one hands its (unsigned) prange index on as int64, so that both call the same
# compiled chunk functions.
@njit
def _plant_chunk(chunk, k, pos, vel, tilt, queue, t_s, phase, failed, cmd, kick, clipped,
                 pos_out, vel_out, tilt_out, queue_out, applied_out, t_out, failed_out) -> None:
    """The plant step of one chunk of plates (the command clipped to +-max_tilt)."""
    n = pos.shape[0]
    lo, hi = chunk * CHUNK_PLATES, min(n, (chunk + 1) * CHUNK_PLATES)
    clip_rows(lo, hi, k[PC_MAX_TILT], cmd, clipped)
    shift_rows(lo, hi, queue, clipped, queue_out, applied_out)
    advance_rows(lo, hi, k, pos, vel, tilt, t_s, phase, failed, applied_out, kick, pos_out,
                 vel_out, tilt_out, t_out, failed_out)


@njit
def plant_serial(pos, vel, tilt, queue, t_s, phase, failed, cmd, kick, c, pos_out, vel_out,
                 tilt_out, queue_out, applied_out, t_out, failed_out) -> None:
    """The plant step of a batch (:func:`_plant_chunk`), one chunk after the other."""
    k = to_fixed_tuple(c, PC_SIZE)
    clipped = np.empty((pos.shape[0], 2))
    for chunk in range(_chunks(pos.shape[0])):
        _plant_chunk(chunk, k, pos, vel, tilt, queue, t_s, phase, failed, cmd, kick, clipped,
                     pos_out, vel_out, tilt_out, queue_out, applied_out, t_out, failed_out)


@njit(parallel=True)
def plant_parallel(pos, vel, tilt, queue, t_s, phase, failed, cmd, kick, c, pos_out, vel_out,
                   tilt_out, queue_out, applied_out, t_out, failed_out) -> None:
    """:func:`plant_serial` with its chunks split over numba's threads (the same numbers)."""
    k = to_fixed_tuple(c, PC_SIZE)
    clipped = np.empty((pos.shape[0], 2))
    for chunk in prange(_chunks(pos.shape[0])):
        _plant_chunk(np.int64(chunk), k, pos, vel, tilt, queue, t_s, phase, failed, cmd, kick,
                     clipped, pos_out, vel_out, tilt_out, queue_out, applied_out, t_out,
                     failed_out)


@njit
def measure_batch(pos, normal, c, out) -> None:
    """The sensor of every plate: ``pos``, ``normal``, ``out`` (B, 2)."""
    measure_rows(FIRST_ROW, pos.shape[0], to_fixed_tuple(c, PC_SIZE), pos, normal, out)


@njit
def observe_batch(est, queue, started, z, cmd, oc, est_out, queue_out, started_out) -> None:
    """The observer update of every plate (the command clipped to +-max_tilt)."""
    o = to_fixed_tuple(oc, OC_SIZE)
    n = est.shape[0]
    clipped, applied = np.empty((n, 2)), np.empty((n, 2))
    clip_rows(FIRST_ROW, n, o[OC_MAX_TILT], cmd, clipped)
    shift_rows(FIRST_ROW, n, queue, clipped, queue_out, applied)
    observe_rows(FIRST_ROW, n, o, est, started, z, applied, est_out, started_out)


@njit
def take_noise_batch(active, index, kick_buf, meas_buf, kick, normal) -> None:
    """The period's draws of every plate (:func:`take_rows`)."""
    take_rows(FIRST_ROW, index.shape[0], active, index, kick_buf, meas_buf, kick, normal)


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
def _bad_shape(pos, vel, tilt, queue, t_s, phase, failed, cmd, active, index, kick_buf,
               meas_buf, est, oqueue, started) -> int:
    """0 when the arrays have the shapes of one batch of ``pos.shape[0]`` plates, else
    1 + the position of the first that does not (the kernels do not check bounds)."""
    n = pos.shape[0]
    pairs = (pos.shape, vel.shape, tilt.shape, phase.shape, cmd.shape)
    for j, at in enumerate((0, 1, 2, 5, 7)):
        if pairs[j][0] != n or pairs[j][1] != 2:
            return at + 1
    if queue.shape[0] != n or queue.shape[2] != 2:
        return 4
    rows = (t_s.shape[0], failed.shape[0], active.shape[0], index.shape[0])
    for j, at in enumerate((4, 6, 8, 9)):
        if rows[j] != n:
            return at + 1
    if kick_buf.shape[0] != n or kick_buf.shape[1] < 1 or kick_buf.shape[2] != 2:
        return 11
    if meas_buf.shape != kick_buf.shape:
        return 12
    if est.shape[0] != n or est.shape[1] != 2 or est.shape[2] != 3:
        return 13
    if oqueue.shape[0] != n or oqueue.shape[1] != queue.shape[1] or oqueue.shape[2] != 2:
        return 14
    if started.shape[0] != n:
        return 15
    return 0


@njit
def _batch_ready(pos, vel, tilt, queue, t_s, phase, failed, cmd, active, index, kick_buf,
                 meas_buf, est, oqueue, started) -> int:
    """0 when a batch period can run; else 1 + the position in :data:`BATCH_ARRAYS` of an
    array whose shape is wrong, or :data:`NEEDS_REFILL`."""
    bad = _bad_shape(pos, vel, tilt, queue, t_s, phase, failed, cmd, active, index, kick_buf,
                     meas_buf, est, oqueue, started)
    if bad:
        return bad
    for b in range(pos.shape[0]):
        if active[b] and index[b] >= kick_buf.shape[1]:
            return NEEDS_REFILL
    return 0


@njit
def _batch_chunk(chunk, k, o, pos, vel, tilt, queue, t_s, phase, failed, cmd, active, index,
                 kick_buf, meas_buf, est, oqueue, started, kick, normal, observed, pos_out,
                 vel_out, tilt_out, queue_out, applied_out, t_out, failed_out, meas_out,
                 est_out, oqueue_out, started_out, cmd_out) -> None:
    """One control period of one chunk of plates: the period's noise (:func:`take_rows`),
    the command clipped to +-max_tilt (into ``cmd_out``), the plant (:func:`shift_rows`,
    :func:`advance_rows`), the sensor (:func:`measure_rows`) and the observer
    (:func:`shift_rows`, :func:`observe_rows`); ``kick``, ``normal``, ``observed`` (B, 2)
    are scratch."""
    n = pos.shape[0]
    lo, hi = chunk * CHUNK_PLATES, min(n, (chunk + 1) * CHUNK_PLATES)
    take_rows(lo, hi, active, index, kick_buf, meas_buf, kick, normal)
    clip_rows(lo, hi, k[PC_MAX_TILT], cmd, cmd_out)
    shift_rows(lo, hi, queue, cmd_out, queue_out, applied_out)
    advance_rows(lo, hi, k, pos, vel, tilt, t_s, phase, failed, applied_out, kick, pos_out,
                 vel_out, tilt_out, t_out, failed_out)
    measure_rows(lo, hi, k, pos_out, normal, meas_out)
    shift_rows(lo, hi, oqueue, cmd_out, oqueue_out, observed)
    observe_rows(lo, hi, o, est, started, meas_out, observed, est_out, started_out)


@njit
def batch_serial(pos, vel, tilt, queue, t_s, phase, failed, cmd, active, index, kick_buf,
                 meas_buf, est, oqueue, started, c, oc, pos_out, vel_out, tilt_out, queue_out,
                 applied_out, t_out, failed_out, meas_out, est_out, oqueue_out, started_out,
                 cmd_out) -> int:
    """One control period of a :class:`~snnctl.envs.ball_on_plate.PlateBatch`
    (:func:`_batch_chunk`), one chunk after the other. Reads the plant and observer state,
    writes the ``*_out`` arrays (shaped like their inputs) and advances ``index``. Returns 0;
    or, computing nothing, :data:`NEEDS_REFILL`, or 1 + the position in :data:`BATCH_ARRAYS`
    of an array whose shape is wrong."""
    code = _batch_ready(pos, vel, tilt, queue, t_s, phase, failed, cmd, active, index,
                        kick_buf, meas_buf, est, oqueue, started)
    if code:
        return code
    k, o = to_fixed_tuple(c, PC_SIZE), to_fixed_tuple(oc, OC_SIZE)
    n = pos.shape[0]
    kick, normal, observed = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    for chunk in range(_chunks(n)):
        _batch_chunk(chunk, k, o, pos, vel, tilt, queue, t_s, phase, failed, cmd, active,
                     index, kick_buf, meas_buf, est, oqueue, started, kick, normal, observed,
                     pos_out, vel_out, tilt_out, queue_out, applied_out, t_out, failed_out,
                     meas_out, est_out, oqueue_out, started_out, cmd_out)
    return 0


@njit(parallel=True)
def batch_parallel(pos, vel, tilt, queue, t_s, phase, failed, cmd, active, index, kick_buf,
                   meas_buf, est, oqueue, started, c, oc, pos_out, vel_out, tilt_out,
                   queue_out, applied_out, t_out, failed_out, meas_out, est_out, oqueue_out,
                   started_out, cmd_out) -> int:
    """:func:`batch_serial` with its chunks split over numba's threads (the same numbers)."""
    code = _batch_ready(pos, vel, tilt, queue, t_s, phase, failed, cmd, active, index,
                        kick_buf, meas_buf, est, oqueue, started)
    if code:
        return code
    k, o = to_fixed_tuple(c, PC_SIZE), to_fixed_tuple(oc, OC_SIZE)
    n = pos.shape[0]
    kick, normal, observed = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    for chunk in prange(_chunks(n)):
        _batch_chunk(np.int64(chunk), k, o, pos, vel, tilt, queue, t_s, phase, failed, cmd, active,
                     index, kick_buf, meas_buf, est, oqueue, started, kick, normal, observed,
                     pos_out, vel_out, tilt_out, queue_out, applied_out, t_out, failed_out,
                     meas_out, est_out, oqueue_out, started_out, cmd_out)
    return 0
