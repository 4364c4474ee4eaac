"""Classical snnctl.baselines on the same plant: PD (a stated pole-placement rule) and discrete LQR.

Both act per axis on the controller's observation (measured position, observed velocity),
batch-first, with no Python loop over plates, and return tilt commands as a fraction of
``max_tilt_rad`` clipped to [-1, 1].

**Linearised plant** (per axis, ``docs/reference/physics.md``): with the drive gain
``b = g/(1+kappa)`` (rad -> m/s^2), viscous loss ``c_v``, servo lag ``tau`` and a command that
takes effect ``d = delay_steps`` control periods after it was sent::

    p' = v,   v' = b*theta - c_v*v,   theta' = (a - theta)/tau      (theta = a when tau = 0)

where ``a`` is the applied (delayed) command, constant over a control period ``T``. The
discrete model is the exact zero-order-hold discretisation (matrix exponential) of this,
augmented with the ``d`` commands waiting in the delay line, oldest first::

    z_k = [p, v, (theta), q_1, ..., q_d],   q_1 = command applied during period k,
    z_{k+1} = A z_k + B u_k                 (q shifts, q_d <- u_k; d = 0: a = u_k)

Friction's dead zone, the servo's rate limit and dead band and the nonlinear terms are left
out of the design model (they are what the controllers are tested against).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from snnctl.controllers.base import Controller, ControllerKind
from snnctl.physics import decision as dp
from snnctl.physics.params import PlantParams
from snnctl.spec import RunSpec
from snnctl.tasks.plate import as_batch

FLOAT = np.float64


# ------------------------------------------------------------------------------------------
# Linearised model
# ------------------------------------------------------------------------------------------
def continuous_axis_model(plant: PlantParams) -> tuple[np.ndarray, np.ndarray]:
    """Continuous per-axis model ``x' = F x + G a`` of (position m, velocity m/s[, tilt rad]).

    The tilt state is present only when ``servo_tau_s > 0``; otherwise the applied command
    is the tilt. Returns ``(F (n, n), G (n,))``.
    """
    b = plant.drive_gain_m_s2_rad
    cv = plant.viscous_friction
    if plant.servo_tau_s > 0:
        inv_tau = 1.0 / plant.servo_tau_s
        F = np.array([[0.0, 1.0, 0.0],
                      [0.0, -cv, b],
                      [0.0, 0.0, -inv_tau]])
        G = np.array([0.0, 0.0, inv_tau])
    else:
        F = np.array([[0.0, 1.0], [0.0, -cv]])
        G = np.array([0.0, b])
    return F, G


def discrete_axis_model(plant: PlantParams) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation over one control period of
    :func:`continuous_axis_model`: ``x_{k+1} = Ad x_k + Bd a_k``. Returns ``(Ad, Bd)``."""
    F, G = continuous_axis_model(plant)
    n = F.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = F
    M[:n, n] = G
    import scipy.linalg  # (here: the CLI's schemas import this module; scipy.linalg costs 0.1 s)

    E = scipy.linalg.expm(M * plant.control_period_s)
    return E[:n, :n], E[:n, n]


def augmented_axis_model(plant: PlantParams) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis model with the command delay line as extra states (module docstring).

    Returns ``(A (m, m), B (m,))`` with ``m = n + delay_steps``; the state is
    ``[p, v, (theta), q_1 .. q_d]`` and the input the command sent this period (rad).
    """
    Ad, Bd = discrete_axis_model(plant)
    n, d = Ad.shape[0], plant.delay_steps
    if d == 0:
        return Ad, Bd
    m = n + d
    A = np.zeros((m, m))
    A[:n, :n] = Ad
    A[:n, n] = Bd                      # the oldest queued command drives the plant
    for i in range(d - 1):
        A[n + i, n + i + 1] = 1.0      # the queue shifts by one period
    B = np.zeros(m)
    B[m - 1] = 1.0                     # the command sent now enters at the back
    return A, B


def dlqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: float) -> np.ndarray:
    """Infinite-horizon discrete LQR gain ``K`` (u = -K z) for a single input.

    ``P`` solves the discrete algebraic Riccati equation (``scipy.linalg.solve_discrete_are``)
    and ``K = (R + B'PB)^-1 B'PA``. Shapes: ``A (m, m)``, ``B (m,)``, ``Q (m, m)``; returns
    ``(m,)``.
    """
    Bc = np.asarray(B, dtype=FLOAT).reshape(-1, 1)
    Rm = np.array([[float(R)]])
    import scipy.linalg  # (as above: deferred, 0.1 s at start-up)

    P = scipy.linalg.solve_discrete_are(A, Bc, Q, Rm)
    K = np.linalg.solve(Rm + Bc.T @ P @ Bc, Bc.T @ P @ A)
    return K[0]


# ------------------------------------------------------------------------------------------
# Shared command bookkeeping
# ------------------------------------------------------------------------------------------
def _check_positive(name: str, value: Any) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or \
            not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}={value!r} must be a finite number > 0")


def _check_non_negative(name: str, value: Any) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or \
            not math.isfinite(value) or value < 0:
        raise ValueError(f"{name}={value!r} must be a finite number >= 0")


# ------------------------------------------------------------------------------------------
# PD
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PDConfig:
    """Design rule of the PD controller (the Quanser ball-balancer rule by default).

    The closed loop of the linearised ball (``p'' = b*theta``, ``b = g/(1+kappa)``, servo and
    delay neglected) under ``theta = -kp*e - kd*v`` is ``s^2 + b*kd*s + b*kp``; matching it to
    a second-order system with damping ``zeta`` and natural frequency ``omega_n`` gives
    ``kp = omega_n^2/b`` (rad/m) and ``kd = 2*zeta*omega_n/b`` (rad per m/s), with
    ``zeta = -ln(OS)/sqrt(pi^2 + ln(OS)^2)`` from the percent overshoot and
    ``omega_n = settling_coefficient/(zeta*settling_time_s)``.
    """

    overshoot: float = 0.10
    """Fractional peak overshoot of the step response (0.10 = 10 %)."""
    settling_time_s: float = 3.0
    """Settling time of the step response."""
    settling_coefficient: float = 4.0
    """c in t_s = c/(zeta*omega_n): 4 for the 2 % envelope (the Quanser rule's)."""

    def __post_init__(self) -> None:
        if not isinstance(self.overshoot, (int, float)) or not 0 < self.overshoot < 1:
            raise ValueError(f"overshoot={self.overshoot!r} must be in (0, 1)")
        _check_positive("settling_time_s", self.settling_time_s)
        _check_positive("settling_coefficient", self.settling_coefficient)

    @property
    def damping(self) -> float:
        """Damping ratio zeta of the overshoot."""
        lo = math.log(self.overshoot)
        return -lo / math.sqrt(math.pi ** 2 + lo ** 2)

    @property
    def natural_frequency_rad_s(self) -> float:
        """Natural frequency omega_n of the settling time."""
        return self.settling_coefficient / (self.damping * self.settling_time_s)


def pd_gains(plant: PlantParams, config: PDConfig) -> tuple[float, float]:
    """``(kp rad/m, kd rad/(m/s))`` of the design rule in :class:`PDConfig`."""
    b = plant.drive_gain_m_s2_rad
    wn = config.natural_frequency_rad_s
    return wn * wn / b, 2.0 * config.damping * wn / b


class PDController:
    """PD on the measured position error and the observed velocity:
    ``tilt = -kp*(p - target) - kd*v`` per axis, clipped to the tilt limit."""

    name = "pd"

    def __init__(self, plant: PlantParams, decision: dp.DecisionParams,
                 config: PDConfig | None = None):
        self.plant, self.decision = plant, decision
        self.config = config if config is not None else PDConfig()
        self.kp_rad_m, self.kd_rad_s_m = pd_gains(plant, self.config)
        self.target = np.asarray(plant.target_m, dtype=FLOAT)

    def reset(self, batch: int = 1, seed: int | None = None) -> None:
        pass

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, 2) in [-1, 1] for observations (B, 4)."""
        o = as_batch(obs)
        tilt = -self.kp_rad_m * (o[:, :2] - self.target) - self.kd_rad_s_m * o[:, 2:]
        return np.clip(tilt / self.plant.max_tilt_rad, -1.0, 1.0)

    def observe(self, obs_next: np.ndarray, env_reward: np.ndarray, info: Mapping[str, Any],
                terminated: np.ndarray) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {"kp_rad_m": self.kp_rad_m, "kd_rad_s_m": self.kd_rad_s_m}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.kp_rad_m = float(state["kp_rad_m"])
        self.kd_rad_s_m = float(state["kd_rad_s_m"])


# ------------------------------------------------------------------------------------------
# LQR
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LQRConfig:
    """Weights of the per-axis discrete LQR cost ``sum_k z'Qz + r*u^2`` (SI units).

    ``Q = diag(q_pos, q_vel, q_tilt, q_cmd, ..., q_cmd)`` over ``[p, v, (theta), q_1..q_d]``.
    Tuned defaults (Bryson-like: 1 cm of error costs as much as 0.032 rad of command, so
    ``kp`` is about 3 rad/m): the slowest closed-loop pole of the default plant is at
    ``|z| = 0.936`` (time constant 0.3 s); from an 80 mm offset the ball is in the 10 mm target
    region to stay after 0.72 s, with a steady-state error std of about 0.1 mm on the default
    plant (``tests/test_classical.py``). ``r = 1e4`` (half the gain) takes 1.14 s.
    """

    q_pos_per_m2: float = 1.0e4
    """Weight of the squared position error (1/m^2)."""
    q_vel_per_m2_s2: float = 0.0
    """Weight of the squared velocity ((s/m)^2)."""
    q_tilt_per_rad2: float = 0.0
    """Weight of the squared plate tilt (1/rad^2)."""
    q_cmd_per_rad2: float = 0.0
    """Weight of each squared command waiting in the delay line (1/rad^2)."""
    r_per_rad2: float = 1.0e3
    """Weight of the squared command sent (1/rad^2)."""

    def __post_init__(self) -> None:
        for name in ("q_pos_per_m2", "q_vel_per_m2_s2", "q_tilt_per_rad2", "q_cmd_per_rad2"):
            _check_non_negative(name, getattr(self, name))
        _check_positive("r_per_rad2", self.r_per_rad2)
        if self.q_pos_per_m2 <= 0:
            raise ValueError(f"q_pos_per_m2={self.q_pos_per_m2!r} must be > 0 (the position "
                             f"must be weighted for the ball to be regulated)")


def lqr_weights(plant: PlantParams, config: LQRConfig) -> np.ndarray:
    """``Q`` of :class:`LQRConfig` on the augmented state of ``plant`` (m, m)."""
    diag = [config.q_pos_per_m2, config.q_vel_per_m2_s2]
    if plant.servo_tau_s > 0:
        diag.append(config.q_tilt_per_rad2)
    diag += [config.q_cmd_per_rad2] * plant.delay_steps
    return np.diag(diag)


class LQRController:
    """Discrete LQR per axis on the augmented linearised plant (module docstring).

    The controller sees the measured position and the observed velocity; the tilt and the
    delay-line states are reconstructed from its own (clipped) command history through the
    model's servo-lag and delay equations, starting from a level plate and an empty delay
    line at :meth:`reset` (as the env does).
    """

    name = "lqr"

    def __init__(self, plant: PlantParams, decision: dp.DecisionParams,
                 config: LQRConfig | None = None):
        self.plant, self.decision = plant, decision
        self.config = config if config is not None else LQRConfig()
        self.A, self.B = augmented_axis_model(plant)
        self.K = dlqr_gain(self.A, self.B, lqr_weights(plant, self.config),
                           self.config.r_per_rad2)
        Ad, Bd = discrete_axis_model(plant)
        self._has_tilt = plant.servo_tau_s > 0
        # Servo row of the discrete model: theta_{k+1} = a_s*theta_k + b_s*applied_k.
        self._servo_a = float(Ad[2, 2]) if self._has_tilt else 0.0
        self._servo_b = float(Bd[2]) if self._has_tilt else 0.0
        self.target = np.asarray(plant.target_m, dtype=FLOAT)
        self.tilt_est_rad: np.ndarray | None = None
        """(B, 2) reconstructed servo angle."""
        self.queue_rad: np.ndarray | None = None
        """(B, delay_steps, 2) commands sent and not yet applied, oldest first."""

    @property
    def closed_loop_matrix(self) -> np.ndarray:
        """``A - B K`` of the design model (m, m)."""
        return self.A - np.outer(self.B, self.K)

    def reset(self, batch: int = 1, seed: int | None = None) -> None:
        """Level plate and empty delay line for ``batch`` plates."""
        if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
            raise ValueError(f"batch={batch!r} must be an integer >= 1")
        batch = int(batch)
        self.tilt_est_rad = np.zeros((batch, 2), dtype=FLOAT)
        self.queue_rad = np.zeros((batch, self.plant.delay_steps, 2), dtype=FLOAT)

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, 2) in [-1, 1] for observations (B, 4); advances the command history.

        Without a previous :meth:`reset` the history starts empty for the batch seen.
        """
        o = as_batch(obs)
        if self.tilt_est_rad is None:
            self.reset(o.shape[0])
        tilt, queue = self._history()
        if tilt.shape[0] != o.shape[0]:
            raise ValueError(f"observations have batch {o.shape[0]} but the controller was "
                             f"reset for {tilt.shape[0]}; call reset(batch)")
        parts = [o[:, :2] - self.target, o[:, 2:]]
        if self._has_tilt:
            parts.append(tilt)
        z = np.concatenate([np.stack(parts, axis=-1),
                            np.moveaxis(queue, 1, 2)], axis=-1)            # (B, 2, m)
        max_tilt = self.plant.max_tilt_rad
        cmd = np.clip(-(z @ self.K), -max_tilt, max_tilt)                   # (B, 2)
        d = self.plant.delay_steps
        applied = queue[:, 0, :] if d > 0 else cmd
        if self._has_tilt:
            self.tilt_est_rad = self._servo_a * tilt + self._servo_b * applied
        if d > 0:
            self.queue_rad = np.concatenate([queue[:, 1:, :], cmd[:, None, :]], axis=1)
        return cmd / max_tilt

    def _history(self) -> tuple[np.ndarray, np.ndarray]:
        """The command history: (tilt estimate (B, 2), delay line (B, delay_steps, 2))."""
        if self.tilt_est_rad is None or self.queue_rad is None:
            raise ValueError("the controller has no command history (tilt_est_rad="
                             f"{self.tilt_est_rad!r}, queue_rad={self.queue_rad!r}); call "
                             "reset(batch)")
        return self.tilt_est_rad, self.queue_rad

    def observe(self, obs_next: np.ndarray, env_reward: np.ndarray, info: Mapping[str, Any],
                terminated: np.ndarray) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {"K": self.K.copy(),
                "tilt_est_rad": None if self.tilt_est_rad is None else self.tilt_est_rad.copy(),
                "queue_rad": None if self.queue_rad is None else self.queue_rad.copy()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        K = np.asarray(state["K"], dtype=FLOAT)
        if K.shape != self.K.shape:
            raise ValueError(f"state['K'] has shape {K.shape}; expected {self.K.shape}")
        self.K = K
        self.tilt_est_rad = None if state["tilt_est_rad"] is None else \
            np.asarray(state["tilt_est_rad"], dtype=FLOAT).copy()
        self.queue_rad = None if state["queue_rad"] is None else \
            np.asarray(state["queue_rad"], dtype=FLOAT).copy()


class PDKind(ControllerKind):
    """``controller=pd``: PD on the measured position and observed velocity."""

    name: ClassVar[str] = "pd"
    config_type: ClassVar[type | None] = PDConfig
    plants: ClassVar[tuple[str, ...] | None] = ("plate",)

    def build(self, spec: RunSpec, run_dir: Path | None) -> Controller:
        return PDController(spec.plant, spec.task, spec.controller_config)


class LQRKind(ControllerKind):
    """``controller=lqr``: discrete LQR with servo-lag and delay states."""

    name: ClassVar[str] = "lqr"
    config_type: ClassVar[type | None] = LQRConfig
    plants: ClassVar[tuple[str, ...] | None] = ("plate",)

    def build(self, spec: RunSpec, run_dir: Path | None) -> Controller:
        return LQRController(spec.plant, spec.task, spec.controller_config)


PD_KIND = PDKind()
"""The registered kinds (:data:`snnctl.controllers.base.CONTROLLERS`)."""
LQR_KIND = LQRKind()
