"""Velocity observers: the one implementation used by the simulated and the hardware envs.

Velocity is never measured; it is estimated from successive touch-screen positions.

* ``lowpass``: a finite difference of successive positions through a first-order low-pass
  filter with time constant ``lowpass_tau_s``.
* ``kalman``: a steady-state Kalman filter per axis on (position, velocity, tilt) with the
  commanded tilt as input. Its model is the linearised plant with the servo lag and the
  command delay (a delay line of past commands):
  tilt_{k+1} = tilt_k + (1-exp(-T/tau))(u_k - tilt_k),
  v_{k+1} = v_k + T*g/(1+kappa)*tilt_k, p_{k+1} = p_k + T*v_k + T^2/2*g/(1+kappa)*tilt_k.
  Unmodelled friction and kicks enter as process noise ``kalman_accel_std_m_s2``.

Both are batch-first: state arrays are (B, 2) per estimated quantity. The update runs
compiled (:mod:`snnctl.physics.kernels`); :func:`observer_update_reference` is its NumPy twin.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from snnctl.physics import kernels as kn
from snnctl.physics.compiled import kernel_array, kernels_ready, per_params, register_group
from snnctl.physics.params import PlantParams

FLOAT = np.float64
OBSERVER_GROUP = "observer"
"""The compiled group of the observer (:func:`snnctl.physics.compiled.kernels_ready`)."""


class ObserverState(NamedTuple):
    """Explicit observer state of B plates."""

    est: np.ndarray
    """(B, 2, 3) estimate per axis of (position m, velocity m/s, tilt rad)."""
    cmd_queue_rad: np.ndarray
    """(B, delay_steps, 2) commands sent but not yet applied, oldest first."""
    started: np.ndarray
    """(B,) bool: a first measurement has been seen."""


class KalmanModel(NamedTuple):
    """Matrices of the per-axis linear model and its steady-state Kalman gain."""

    A: np.ndarray  # (3, 3)
    B: np.ndarray  # (3,)
    C: np.ndarray  # (3,)
    K: np.ndarray  # (3,) steady-state gain (predicted -> filtered)


_MODELS: dict = {}


def kalman_model(params: PlantParams) -> KalmanModel:
    """The per-axis (position, velocity, tilt) model of ``params`` and its Kalman gain."""
    key = (params.control_period_s, params.servo_tau_s, params.gravity_m_s2,
           params.inertia_factor, params.pos_noise_std_m, params.pos_quant_m,
           params.kalman_accel_std_m_s2, params.kalman_tilt_std_rad)
    if key in _MODELS:
        return _MODELS[key]
    T = params.control_period_s
    g = params.drive_gain_m_s2_rad
    lag = 1.0 - math.exp(-T / params.servo_tau_s) if params.servo_tau_s > 0 else 1.0
    A = np.array([[1.0, T, 0.5 * T * T * g],
                  [0.0, 1.0, T * g],
                  [0.0, 0.0, 1.0 - lag]])
    B = np.array([0.0, 0.0, lag])
    C = np.array([1.0, 0.0, 0.0])
    qa = params.kalman_accel_std_m_s2
    G = np.array([0.5 * T * T, T, 0.0])
    Q = qa * qa * np.outer(G, G) + np.diag([0.0, 0.0, params.kalman_tilt_std_rad ** 2])
    # Measurement noise: Gaussian noise plus uniform quantisation error (q^2/12).
    R = params.pos_noise_std_m ** 2 + params.pos_quant_m ** 2 / 12.0
    R = max(R, 1e-12)
    Q = Q + np.eye(3) * 1e-16
    import scipy.linalg  # (imported when a model is first built: ~0.3 s at start-up)

    P = scipy.linalg.solve_discrete_are(A.T, C[:, None], Q, np.array([[R]]))
    K = (P @ C) / (C @ P @ C + R)
    model = KalmanModel(A=A, B=B, C=C, K=K)
    _MODELS[key] = model
    return model


def observer_init(params: PlantParams, batch: int) -> ObserverState:
    """Observer state before the first measurement."""
    return ObserverState(est=np.zeros((batch, 2, 3), dtype=FLOAT),
                         cmd_queue_rad=np.zeros((batch, params.delay_steps, 2), dtype=FLOAT),
                         started=np.zeros(batch, dtype=bool))


def observer_reset(state: ObserverState, params: PlantParams, mask: np.ndarray) -> ObserverState:
    """Forget everything for the plates where ``mask`` (B,) is True."""
    fresh = observer_init(params, int(mask.sum()))
    est = state.est.copy()
    queue = state.cmd_queue_rad.copy()
    started = state.started.copy()
    est[mask] = fresh.est
    queue[mask] = fresh.cmd_queue_rad
    started[mask] = False
    return ObserverState(est=est, cmd_queue_rad=queue, started=started)


@per_params
def observer_constants(params: PlantParams) -> np.ndarray:
    """The observer kernel's view of ``params`` (cached): the vector (:data:`kernels.OC_SIZE`,)
    float64 named by the ``kernels.OC_*`` indices (the Kalman model's entries and gain, or the
    low-pass factor)."""
    c = np.zeros(kn.OC_SIZE, dtype=FLOAT)
    c[kn.OC_MAX_TILT] = params.max_tilt_rad
    c[kn.OC_PERIOD] = params.control_period_s
    if params.observer == "kalman":
        m = kalman_model(params)
        c[kn.OC_KALMAN] = 1.0
        c[kn.OC_A01], c[kn.OC_A02], c[kn.OC_A12] = m.A[0, 1], m.A[0, 2], m.A[1, 2]
        c[kn.OC_A22], c[kn.OC_B2] = m.A[2, 2], m.B[2]
        c[kn.OC_K0:kn.OC_K0 + 3] = m.K
    else:
        c[kn.OC_LOWPASS_ALPHA] = 1.0 - math.exp(-params.control_period_s / params.lowpass_tau_s)
    c.setflags(write=False)
    return c


def _shift_commands(queue_rad: np.ndarray, cmd_rad: np.ndarray, params: PlantParams):
    """(applied (B, 2), new queue): the command sent now (clipped) enters the delay line
    ``queue_rad`` (B, delay_steps, 2) and the one sent ``delay_steps`` periods ago is
    applied."""
    cmd = np.clip(np.asarray(cmd_rad, dtype=FLOAT), -params.max_tilt_rad, params.max_tilt_rad)
    if params.delay_steps > 0:
        applied = queue_rad[:, 0, :]
        queue = np.concatenate([queue_rad[:, 1:, :], cmd[:, None, :]], axis=1)
    else:
        applied, queue = cmd, queue_rad
    return applied, queue


def _model_predict(est: np.ndarray, applied: np.ndarray, m: KalmanModel):
    """(position, velocity, tilt), each (B, 2), one control period after ``est`` (B, 2, 3)
    under the applied command (B, 2), by the (upper-triangular) model ``m``."""
    A, B = m.A, m.B
    p, v, a = est[..., 0], est[..., 1], est[..., 2]
    return p + A[0, 1] * v + A[0, 2] * a, v + A[1, 2] * a, A[2, 2] * a + B[2] * applied


def observer_update(state: ObserverState, pos_meas_m: np.ndarray, cmd_rad: np.ndarray,
                    params: PlantParams) -> ObserverState:
    """Take the position measured at the end of a control period.

    Args:
        state: observer state (not modified).
        pos_meas_m: (B, 2) measured position.
        cmd_rad: (B, 2) tilt command sent at the start of the period that just ended
            (the observer applies its own delay line of ``delay_steps`` periods).
        params: the nominal plant parameters the observer's model is built from.

    Returns the new state (new arrays). Runs the compiled kernel
    (:func:`snnctl.physics.kernels.observe_axis` per plate and axis); where numba cannot run, its
    NumPy twin :func:`observer_update_reference` (the same numbers).
    """
    if not kernels_ready(OBSERVER_GROUP):
        return observer_update_reference(state, pos_meas_m, cmd_rad, params)
    est = kernel_array(state.est, FLOAT, np.shape(state.est), "state.est")
    if est.ndim != 3 or est.shape[1:] != (2, 3):
        raise ValueError(f"state.est has shape {est.shape}; expected (B, 2, 3)")
    b = est.shape[0]
    queue = kernel_array(state.cmd_queue_rad, FLOAT, (b, params.delay_steps, 2),
                         "state.cmd_queue_rad")
    started = kernel_array(state.started, np.bool_, (b,), "state.started")
    z = kernel_array(pos_meas_m, FLOAT, (b, 2), "pos_meas_m")
    cmd = kernel_array(cmd_rad, FLOAT, (b, 2), "cmd_rad")
    out = ObserverState(est=np.empty(est.shape), cmd_queue_rad=np.empty(queue.shape),
                        started=np.empty(b, dtype=bool))
    kn.observe_batch((est, queue, started), z, cmd, observer_constants(params), tuple(out))
    return out


def observer_update_reference(state: ObserverState, pos_meas_m: np.ndarray,
                              cmd_rad: np.ndarray, params: PlantParams) -> ObserverState:
    """The NumPy twin of :func:`observer_update` (the same arguments, the same numbers).

    Args:
        state: observer state.
        pos_meas_m: (B, 2) measured position.
        cmd_rad: (B, 2) tilt command sent at the start of the period that just ended
            (the observer applies its own delay line of ``delay_steps`` periods).
        params: the nominal plant parameters the observer's model is built from.
    """
    applied, queue = _shift_commands(state.cmd_queue_rad, cmd_rad, params)
    est = state.est
    z = np.asarray(pos_meas_m, dtype=FLOAT)
    T = params.control_period_s
    if params.observer == "kalman":
        m = kalman_model(params)
        K = m.K
        # Predict with the (upper-triangular) model, then correct with the measurement.
        p_pred, v_pred, a_pred = _model_predict(est, applied, m)
        innov = z - p_pred
        new = np.stack([p_pred + K[0] * innov, v_pred + K[1] * innov, a_pred + K[2] * innov],
                       axis=-1)
    else:
        alpha = 1.0 - math.exp(-T / params.lowpass_tau_s)
        v_fd = (z - est[..., 0]) / T
        v = est[..., 1] + alpha * (v_fd - est[..., 1])
        new = np.stack([z, v, applied], axis=-1)
    # The first measurement initialises the position; velocity and tilt start at zero.
    first = ~state.started
    if first.any():
        init = np.zeros_like(new)
        init[..., 0] = z
        new = np.where(first[:, None, None], init, new)
    return ObserverState(est=new, cmd_queue_rad=queue, started=np.ones_like(state.started))


def observer_predict(state: ObserverState, cmd_rad: np.ndarray,
                     params: PlantParams) -> ObserverState:
    """One control period without a measurement (a sample that did not come).

    The estimate is carried forward by the model the Kalman observer predicts with
    (:func:`kalman_model`, with the commands sent through the same delay line), for either
    observer (the low-pass one has no model of its own); for the Kalman observer it is
    :func:`observer_update` with a measurement equal to the predicted position. Plates without
    a first measurement keep their (empty) estimate.

    Args:
        state: observer state.
        cmd_rad: (B, 2) tilt command sent at the start of the period that just ended.
        params: the nominal plant parameters the observer's model is built from.
    """
    applied, queue = _shift_commands(state.cmd_queue_rad, cmd_rad, params)
    new = np.stack(_model_predict(state.est, applied, kalman_model(params)), axis=-1)
    new = np.where(state.started[:, None, None], new, state.est)
    return ObserverState(est=new, cmd_queue_rad=queue, started=state.started.copy())


class CommandModel(NamedTuple):
    """What a controller knows of its own commands: those sent but not yet applied and the
    servo angle they have driven (the observer's actuator model run on the commands alone)."""

    queue_rad: np.ndarray
    """(B, delay_steps, 2) commands sent, not yet applied, oldest first."""
    tilt_rad: np.ndarray
    """(B, 2) modelled servo angle at the start of the coming control period."""


def command_model_init(params: PlantParams, batch: int) -> CommandModel:
    """A level plate with nothing queued."""
    return CommandModel(queue_rad=np.zeros((batch, params.delay_steps, 2), dtype=FLOAT),
                        tilt_rad=np.zeros((batch, 2), dtype=FLOAT))


def command_model_step(state: CommandModel, cmd_rad: np.ndarray, params: PlantParams
                       ) -> CommandModel:
    """One control period after sending ``cmd_rad`` (B, 2): the oldest queued command is
    applied (``cmd_rad`` itself without delay) and the servo angle follows it with the
    observer's first-order lag (:func:`kalman_model`)."""
    m = kalman_model(params)
    applied, queue = _shift_commands(state.queue_rad, cmd_rad, params)
    return CommandModel(queue_rad=queue, tilt_rad=m.A[2, 2] * state.tilt_rad + m.B[2] * applied)


def predict_ahead(pos_m: np.ndarray, vel_m_s: np.ndarray, commands: CommandModel,
                  params: PlantParams, lead_steps: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The observed (position, velocity) (B, 2) predicted forward to when a command sent now
    takes effect: ``delay_steps`` control periods of the observer's linear model driven by
    the queued commands (a Smith predictor); then ``lead_steps`` periods more with the newest
    command held (the newest queued command; without a delay, the servo held where the model
    has it). Returns (pos_m, vel_m_s)."""
    m = kalman_model(params)
    p = np.asarray(pos_m, dtype=FLOAT)
    v = np.asarray(vel_m_s, dtype=FLOAT)
    a = commands.tilt_rad
    for i in range(params.delay_steps):
        p, v, a = _model_predict(np.stack([p, v, a], axis=-1), commands.queue_rad[:, i, :], m)
    for _ in range(lead_steps):
        held = commands.queue_rad[:, -1, :] if params.delay_steps > 0 else a
        p, v, a = _model_predict(np.stack([p, v, a], axis=-1), held, m)
    return p, v


def _warm_observer() -> None:
    """Run the observer's update once on one plate."""
    params = PlantParams()
    observer_update(observer_init(params, 1), np.zeros((1, 2)), np.zeros((1, 2)), params)


register_group(OBSERVER_GROUP, "the plate's observer", (kn.observe_batch,), _warm_observer)
