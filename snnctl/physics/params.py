"""Plant parameters of the simulated ball-on-plate (see ``docs/reference/physics.md``).

Every physical constant of the simulator is a named field of the frozen dataclass
:class:`PlantParams`; nothing in the physics code is a bare number. Zero turns a term off:
``servo_tau_s=0`` removes the servo lag, ``servo_rate_rad_s=0`` its rate limit,
``delay_steps=0`` the command delay, ``pos_noise_std_m=0`` the sensor noise, zero friction
coefficients give a frictionless plate, ``turbulence_rate_hz=0`` no impulses.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

OBSERVERS = ("kalman", "lowpass")

Pair = tuple[float, float]


def _is_finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _as_pair(name: str, value: Any, allow_none: bool = False) -> Pair | None:
    """Convert ``value`` to a finite ``(x, y)`` pair of floats or raise ``ValueError``."""
    if value is None:
        if allow_none:
            return None
        raise ValueError(f"{name}=None is not allowed; give a pair (x, y) of finite floats")
    if _is_finite(value):
        return (float(value), float(value))
    try:
        items = list(value)
    except TypeError:
        raise ValueError(f"{name}={value!r} must be a pair (x, y) of finite floats") from None
    if len(items) != 2 or not all(_is_finite(v) for v in items):
        raise ValueError(f"{name}={value!r} must be a pair (x, y) of finite floats")
    return (float(items[0]), float(items[1]))


MAX_DELAY_STEPS = 1000
"""Longest command delay ``delay_steps`` accepted, control periods (20 s at 50 Hz; the delay
line holds one command per period and plate, allocated up front)."""


@dataclass(frozen=True)
class PlantParams:
    """Physical, actuator, sensor, disturbance and episode parameters of one plate.

    Units are in the field names. Positions are measured from the plate centre, x then y.
    """

    # --- ball -----------------------------------------------------------------------------
    gravity_m_s2: float = 9.81
    """Gravitational acceleration g."""
    inertia_factor: float = 0.4
    """kappa in J = kappa*m*r^2: 2/5 solid sphere, 2/3 thin shell, 0 a sliding point mass."""
    nonlinear: bool = True
    """True: (1+kappa)*a = g*sin(alpha) + x*alpha_dot^2; False: a = g*alpha/(1+kappa)."""
    # --- friction -------------------------------------------------------------------------
    viscous_friction: float = 0.05
    """Viscous rolling loss c_v in 1/s (deceleration c_v*v)."""
    rolling_resistance: float = 0.002
    """Rolling-resistance coefficient mu_r (deceleration mu_r*g against the motion; the ball
    does not start moving while |g*sin(alpha)/(1+kappa)| <= mu_r*g: the dead zone)."""
    friction_map_amplitude: float = 0.0
    """Relative amplitude of a smooth seeded friction map: mu_r(x, y) = mu_r*(1 + A*f(x, y)),
    f in [-1, 1]; 0 gives uniform friction. Must be < 1 so that friction stays >= 0."""
    friction_map_seed: int = 0
    """Seed of the friction map (the same map for every plate and episode)."""
    friction_map_wavelength_m: float = 0.08
    """Typical wavelength of the friction map's spatial variation."""
    # --- geometry and bounds --------------------------------------------------------------
    half_width_m: float = 0.10
    """Half width of the square movement space, centred on the plate centre."""
    axes: int = 2
    """2: the plate; 1: a ball-and-beam (the plate's physics on the x axis only: the ball
    stays on the beam at y = target_y, at rest, and the y command is ignored)."""
    walls: bool = False
    """False (simulation): leaving |x| > half_width ends the episode as a failure.
    True (real-rig mode): walls at the edge; the ball bounces with ``wall_restitution``."""
    wall_restitution: float = 0.5
    """Coefficient of restitution e_wall of the walls (real-rig mode)."""
    # --- actuator -------------------------------------------------------------------------
    max_tilt_rad: float = 0.10
    """Plate tilt limit alpha_max per axis; commands are clipped to +-max_tilt_rad."""
    servo_tau_s: float = 0.03
    """Servo first-order lag time constant (0: no lag)."""
    servo_rate_rad_s: float = 2.0
    """Servo rate limit (0: unlimited)."""
    servo_deadband_rad: float = 0.0005
    """Servo dead band: a commanded change smaller than this does not move the servo."""
    delay_steps: int = 1
    """Command delay in control periods (communication + servo); 0: none."""
    level_offset_rad: Pair = (0.0, 0.0)
    """Levelling error: a constant tilt offset per axis, added to the servo angle."""
    vibration_amp_rad: float = 0.0
    """Amplitude of the sinusoidal tilt vibration (0: off)."""
    vibration_freq_hz: float = 8.0
    """Frequency of the tilt vibration; the phase is random per episode and axis (seeded)."""
    # --- timing ---------------------------------------------------------------------------
    control_period_s: float = 0.02
    """Control period T (50 Hz); one env step."""
    physics_dt_s: float = 0.001
    """Physics sub-step; must divide ``control_period_s``."""
    # --- sensor ---------------------------------------------------------------------------
    pos_noise_std_m: float = 0.0005
    """Touch-screen position noise (Gaussian std)."""
    pos_quant_m: float = 0.0001
    """Touch-screen quantisation step (0: none)."""
    # --- observer -------------------------------------------------------------------------
    observer: str = "kalman"
    """Velocity observer: "kalman" (position, velocity, tilt; uses the commanded tilt) or
    "lowpass" (first-order low-passed finite difference)."""
    lowpass_tau_s: float = 0.05
    """Time constant of the low-pass observer's filter."""
    kalman_accel_std_m_s2: float = 0.1
    """Kalman process noise: std of the unmodelled ball acceleration (friction, kicks)."""
    kalman_tilt_std_rad: float = 0.001
    """Kalman process noise: std of the unmodelled tilt change per control period."""
    # --- disturbances ---------------------------------------------------------------------
    turbulence_rate_hz: float = 0.0
    """Rate lambda of the Poisson velocity impulses ("turbulence"); 0: off (0.5 when on)."""
    turbulence_std_m_s: float = 0.05
    """Gaussian std of each impulse's velocity change, per axis."""
    # --- episode --------------------------------------------------------------------------
    target_m: Pair = (0.0, 0.0)
    """Set point of the ball."""
    init_pos_m: Pair | None = None
    """Initial position; None draws it at reset (seeded): per axis |x - target| uniform in
    [init_pos_min_m, init_pos_max_m] with a random sign."""
    init_pos_min_m: float = 0.0
    """Smallest random initial |error| per axis."""
    init_pos_max_m: float = 0.08
    """Largest random initial |error| per axis."""
    init_vel_m_s: Pair | None = None
    """Initial velocity; None draws it at reset (seeded), uniform in +-init_vel_max_m_s."""
    init_vel_max_m_s: float = 0.0
    """Bound of the random initial velocity per axis (0: start at rest)."""

    # ------------------------------------------------------------------------------------
    def __post_init__(self) -> None:
        for name in ("level_offset_rad", "target_m"):
            object.__setattr__(self, name, _as_pair(name, getattr(self, name)))
        for name in ("init_pos_m", "init_vel_m_s"):
            object.__setattr__(self, name, _as_pair(name, getattr(self, name), allow_none=True))
        for name in ("nonlinear", "walls"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}={getattr(self, name)!r} must be a bool (true/false)")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type in ("float", float) and not _is_finite(value):
                raise ValueError(f"{f.name}={value!r} must be a finite number")
        positive = ("gravity_m_s2", "half_width_m", "max_tilt_rad", "control_period_s",
                    "physics_dt_s", "lowpass_tau_s", "friction_map_wavelength_m")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be > 0")
        non_negative = ("inertia_factor", "viscous_friction", "rolling_resistance",
                        "friction_map_amplitude", "servo_tau_s", "servo_rate_rad_s",
                        "servo_deadband_rad", "vibration_amp_rad", "vibration_freq_hz",
                        "pos_noise_std_m", "pos_quant_m", "kalman_accel_std_m_s2",
                        "kalman_tilt_std_rad", "turbulence_rate_hz", "turbulence_std_m_s",
                        "init_pos_min_m", "init_pos_max_m", "init_vel_max_m_s")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 0")
        if not 0 <= self.wall_restitution <= 1:
            raise ValueError(f"wall_restitution={self.wall_restitution!r} must be in [0, 1]")
        if self.friction_map_amplitude >= 1:
            raise ValueError(
                f"friction_map_amplitude={self.friction_map_amplitude!r} must be in [0, 1)")
        if not isinstance(self.delay_steps, int) or isinstance(self.delay_steps, bool) \
                or not 0 <= self.delay_steps <= MAX_DELAY_STEPS:
            raise ValueError(f"delay_steps={self.delay_steps!r} must be an integer in "
                             f"[0, {MAX_DELAY_STEPS}]")
        for k, t in enumerate(self.target_m):
            if abs(t) >= self.half_width_m:
                raise ValueError(f"target_m={list(self.target_m)!r}: |{'xy'[k]}| must be < "
                                 f"half_width_m={self.half_width_m!r} (the target lies on "
                                 f"the plate)")
        if self.axes not in (1, 2) or isinstance(self.axes, bool):
            raise ValueError(f"axes={self.axes!r} must be 2 (the plate) or 1 (a ball-and-beam)")
        if not isinstance(self.friction_map_seed, int) or isinstance(self.friction_map_seed, bool):
            raise ValueError(f"friction_map_seed={self.friction_map_seed!r} must be an integer")
        ratio = self.control_period_s / self.physics_dt_s
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise ValueError(
                f"physics_dt_s={self.physics_dt_s!r} must divide control_period_s="
                f"{self.control_period_s!r} into a whole number of sub-steps")
        if self.observer not in OBSERVERS:
            raise ValueError(f"observer={self.observer!r} is unknown; allowed: {OBSERVERS}")
        if self.init_pos_min_m > self.init_pos_max_m:
            raise ValueError(f"init_pos_min_m={self.init_pos_min_m!r} must be <= "
                             f"init_pos_max_m={self.init_pos_max_m!r}")
        if self.init_pos_max_m >= self.half_width_m:
            raise ValueError(f"init_pos_max_m={self.init_pos_max_m!r} must be < "
                             f"half_width_m={self.half_width_m!r}")
        for name in ("init_pos_m",):
            pos = getattr(self, name)
            if pos is not None:
                for k, (p, _t) in enumerate(zip(pos, self.target_m)):
                    if abs(p) >= self.half_width_m:
                        raise ValueError(f"{name}={pos!r}: |{'xy'[k]}| must be < half_width_m="
                                         f"{self.half_width_m!r}")

    # ------------------------------------------------------------------------------------
    @property
    def substeps(self) -> int:
        """Number of physics sub-steps per control period."""
        return int(round(self.control_period_s / self.physics_dt_s))

    @property
    def drive_gain_m_s2_rad(self) -> float:
        """Linearised acceleration per radian of tilt, g/(1+kappa)."""
        return self.gravity_m_s2 / (1.0 + self.inertia_factor)

    def replace(self, **changes: Any) -> PlantParams:
        """A copy with ``changes`` applied (validated)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_kwargs(cls, kwargs: Mapping[str, Any]) -> PlantParams:
        """Build from keyword arguments, rejecting unknown names with the allowed ones."""
        unknown = sorted(set(kwargs) - set(cls.field_names()))
        if unknown:
            raise ValueError(f"unknown plant parameter(s) {unknown}; allowed: "
                             f"{sorted(cls.field_names())}")
        return cls(**dict(kwargs))
