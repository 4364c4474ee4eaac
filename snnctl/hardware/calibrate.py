"""Guided calibration of a plate (``snnctl-calibrate``): from raw readings and raw tilts to the
rig calibration and the host's plant model that ``mode=serial`` uses.

The plate is driven with raw wire tilts and read in raw touch units (so the calibration in
force does not matter); a *hand* puts the ball where each measurement needs it: on a real rig
a person, prompted (:class:`PromptHand`: "place the ball on the top-left corner ..."); on the
``hil://`` plate the port's test hook (:class:`PortHand`: it holds the simulated ball where a
hand would, the position is still measured by the firmware through the screen). Plate axes:
+x to the right of the person at the plate, +y away from them; the corners are
``(+-corner_m, +-corner_m)`` from the plate's mechanical centre (mark them).

1. **Touch screen** (:func:`measure_touch`): the ball held on the centre and the four corners;
   the mean raw reading of each (the spread of the readings at rest is the sensor noise).
   Least squares of raw = c + A p (p the known position) per raw axis give the centre, the
   metres per raw unit and the sign; raw x following the plate's y is a swapped screen.
2. **Servos** (:func:`measure_tilt`): per axis, the ball let go on the centre under raw wire
   tilts of both signs (:attr:`CalibrationConfig.tilt_tilts_rad`); a parabola through the
   calibrated positions of each roll (after the servo's transient) is its acceleration a.
   Least squares of a = alpha + beta w - f sign(a) (w the wire tilt, f the rolling
   resistance) give the direction ``tilt_sign = sign(beta)``, the gain ``|beta| / D`` (D =
   g / (1 + kappa), the ball's acceleration per rad of plate tilt) and the trim
   ``-alpha / beta`` (the wire tilt of a level plate). The other axis's acceleration
   following w more than this one's is a swapped servo.
3. **Step test** (:func:`measure_step`): per axis and direction, the ball let go at rest on
   the trimmed plate, then a tilt step of :attr:`CalibrationConfig.step_tilt_rad`. The
   project's plant model (:func:`snnctl.physics.plant.plant_step`, the host's parameters
   with the measured gain) is run over the same commands for every command delay (control
   periods, 0 .. ``max_delay_steps``) and servo lag (0 .. ``tau_max_s``); the pair whose
   positions are closest to the measured ones (least squares) is the command delay and the
   servo lag.

:func:`calibrate` runs the three and returns a :class:`CalibrationResult`: the
:class:`~snnctl.hardware.config.RigCalibration` and the plant fields (``delay_steps``,
``servo_tau_s``, ``pos_noise_std_m``) that ``snnctl-calibrate`` writes as config files, every
measurement, and the ``plate_config.h`` constants that would make the firmware's own
calibration right (:func:`header_suggestions`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np

from snnctl import protocol as pr
from snnctl.hardware.config import RigCalibration, SerialConfig
from snnctl.hardware.link import PlateLink
from snnctl.physics.params import PlantParams
from snnctl.physics.plant import NoiseStreams, initial_state, plant_step

US_PER_S = 1e6
POINTS = (("the centre", 0.0, 0.0), ("the top-left corner", -1.0, 1.0),
          ("the top-right corner", 1.0, 1.0), ("the bottom-right corner", 1.0, -1.0),
          ("the bottom-left corner", -1.0, -1.0))
"""Where the ball is held for the touch screen (name, x and y in units of ``corner_m``)."""
AXES = ("x", "y")


class CalibrationError(RuntimeError):
    """A measurement could not be made or makes no sense (no ball on the screen, swapped
    axes, no motion); the message says which and what to check."""


@dataclass(frozen=True)
class CalibrationConfig:
    """The measurements' constants (durations in control periods of the host's plant)."""

    corner_m: float = 0.07
    """The corners of the touch test are at (+-corner_m, +-corner_m) from the centre, m."""
    place_steps: int = 5
    """Control periods after each placement before readings count (the ball settles)."""
    samples: int = 25
    """Readings averaged per touch-test position (0.5 s at 50 Hz)."""
    check_tilt_rad: float = 0.02
    """Raw wire tilt of the direction check (both signs, from the centre), rad."""
    check_steps: int = 20
    """Control periods of each roll of the direction check (0.4 s)."""
    tilt_tilts_rad: tuple[float, ...] = (-0.024, -0.012, 0.012, 0.024)
    """Raw wire tilts of the servo test's rolls, rad (both signs, two magnitudes at least).
    Small tilts and long rolls: the sensor noise's share of a fitted acceleration falls as
    the square of the roll's length."""
    tilt_start_m: float = 0.08
    """A roll starts this far from the centre, opposite to where it will roll, m."""
    tilt_steps: int = 100
    """Longest roll of the servo test, control periods (2 s). The error of a fitted
    acceleration falls as the roll's length to the power 2.5, so a roll goes on until the
    ball reaches :attr:`edge_m`: over 5 noise seeds of the HIL plate, rolls cut at 1.2 s
    left tilt-gain errors up to 10 %."""
    edge_m: float = 0.085
    """A roll (and its fit) ends where the ball comes this far from the centre on either axis
    (the ball near the plate's edge), m."""
    fit_skip_s: float = 0.3
    """The first seconds of a roll left out of its fit: the command delay and the servo's
    transient (to a few per mille after delay + 5 servo lags; :func:`calibrate` says when the
    measured delay and lag need more)."""
    moved_m: float = 0.0
    """A roll's fit starts only once the ball has moved this far from its start (a hand that
    lets go late; ``snnctl-calibrate`` sets 3 mm for a person), m; 0: from the skip on."""
    step_tilt_rad: float = 0.06
    """Plate tilt of the step test, rad."""
    step_start_m: float = 0.06
    """The step test's ball starts this far from the centre, opposite to where it will roll, m."""
    step_trials: int = 3
    """Step-test trials per axis and direction."""
    pre_steps: int = 20
    """Control periods on the trimmed level plate before a step (the ball let go, at rest)."""
    step_steps: int = 25
    """Control periods after the step (0.5 s)."""
    rest_speed_m_s: float = 0.02
    """A ball slower than this before the step is at rest, m/s."""
    max_delay_steps: int = 4
    """Largest command delay tried, control periods."""
    delay_rms_tolerance: float = 0.01
    """The step response of a ball fixes the sum of command delay and servo lag well, their
    split only coarsely (the position is the double integral of the tilt): of the delays whose
    best fit is within this fraction of the best RMS, the shortest is taken. On the HIL plate
    (true delay 1.1 periods) the best and the next delay's fits differ by 1-7 %; at 5 % a
    delay of 0 with a lag 30 ms too long was taken in 3 of 5 noise seeds."""
    tau_max_s: float = 0.15
    """Largest servo lag tried, s."""
    tau_step_s: float = 0.002
    """Resolution of the servo lag, s."""
    min_readings_frac: float = 0.8
    """A measurement needs this fraction of its readings with the ball on the screen."""

    def __post_init__(self) -> None:
        for name in ("corner_m", "check_tilt_rad", "tilt_start_m", "edge_m", "fit_skip_s",
                     "step_tilt_rad", "step_start_m", "rest_speed_m_s", "tau_max_s",
                     "tau_step_s", "min_readings_frac", "delay_rms_tolerance"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"{name}={v!r} must be a finite number > 0")
        if not isinstance(self.moved_m, (int, float)) or not 0 <= self.moved_m < 1:
            raise ValueError(f"moved_m={self.moved_m!r} must be a number in [0, 1) m")
        if self.fit_skip_s >= self.tilt_steps * 0.02 * 0.75:
            raise ValueError(f"fit_skip_s={self.fit_skip_s!r} leaves less than a quarter of "
                             f"a roll of tilt_steps={self.tilt_steps} (50 Hz) to fit")
        for name in ("place_steps", "samples", "check_steps", "tilt_steps", "step_trials",
                     "pre_steps", "step_steps", "max_delay_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}={v!r} must be an integer >= 1")
        tilts = tuple(float(t) for t in self.tilt_tilts_rad)
        object.__setattr__(self, "tilt_tilts_rad", tilts)
        if sum(t > 0 for t in tilts) < 1 or sum(t < 0 for t in tilts) < 1 \
                or len({abs(t) for t in tilts}) < 2:
            raise ValueError(f"tilt_tilts_rad={tilts!r} needs both signs and two magnitudes "
                             "at least (the fit has three unknowns)")
        if self.min_readings_frac > 1:
            raise ValueError(f"min_readings_frac={self.min_readings_frac!r} must be <= 1")


# --- the hand --------------------------------------------------------------------------------
class Hand(Protocol):
    """Whoever puts the ball where a measurement needs it."""

    def place(self, x_m: float, y_m: float, where: str) -> None:
        """Put the ball at (``x_m``, ``y_m``) (plate axes, m) and hold it there, at rest."""

    def release(self) -> None:
        """Let go of the ball."""


class PromptHand:
    """A person at a real plate, told what to do (``ask`` waits for Enter, ``say`` prints)."""

    def __init__(self, ask: Callable[[str], Any], say: Callable[[str], Any]):
        self.ask, self.say = ask, say

    def place(self, x_m: float, y_m: float, where: str) -> None:
        self.ask(f"Place the ball on {where} (x = {x_m:+.3f} m, y = {y_m:+.3f} m; +x to your "
                 "right, +y away from you) and hold it still with a fingertip; press Enter.")

    def release(self) -> None:
        self.say("Lift your finger now.")


class PortHand:
    """The ``hil://`` port's test hook: the simulated ball put and held where a hand would put
    and hold it (:meth:`~snnctl.hardware.urlhandlers.protocol_hil.Serial.place_ball`)."""

    def __init__(self, port: Any):
        if not has_hand_hook(port):
            raise ValueError(f"port {port!r} has no ball-placing hook (place_ball, "
                             "release_ball): only a hil:// port has one")
        self.port = port

    def place(self, x_m: float, y_m: float, where: str) -> None:
        self.port.place_ball(x_m, y_m, True)

    def release(self) -> None:
        self.port.release_ball()


def has_hand_hook(port: Any) -> bool:
    """The port can put the ball itself (``hil://``'s test hook)."""
    return callable(getattr(port, "place_ball", None)) and \
        callable(getattr(port, "release_ball", None))


# --- the plate, raw ----------------------------------------------------------------------
class RawPlate:
    """CMD / POS exchanges in raw units, one CMD per control period (lock-step: the plate's
    answer; streaming: its next sample acking the CMD), over an open :class:`PlateLink`."""

    def __init__(self, link: PlateLink, config: SerialConfig, period_s: float):
        self.link = link
        self.seq = pr.ACK_NONE
        self.min_wait_s = (config.gap_wait_periods * period_s
                           if config.timing == "streaming" else 0.0)

    def command(self, wire_urad: Sequence[int]) -> pr.Pos:
        """Send one CMD of raw wire tilts (urad); returns the POS acking it."""
        self.seq = (self.seq + 1) % pr.SEQ_MODULO
        line = pr.encode_cmd(self.seq, int(wire_urad[0]), int(wire_urad[1]))
        pos, _ = self.link.exchange(self.seq, line, self.min_wait_s)
        return pos

    def hold(self, wire_urad: Sequence[int], steps: int) -> list[pr.Pos]:
        """``steps`` CMDs of the same wire tilts; their POS."""
        return [self.command(wire_urad) for _ in range(steps)]

    def level(self) -> None:
        self.link.level()


def _wire(axis: int, tilt_rad: float) -> tuple[int, int]:
    """Raw wire tilts (urad) with ``tilt_rad`` on ``axis`` and 0 on the other."""
    w = [0, 0]
    w[axis] = int(round(tilt_rad * pr.URAD_PER_RAD))
    return (w[0], w[1])


def _touched(readings: Sequence[pr.Pos], need: int, what: str) -> list[pr.Pos]:
    got = [p for p in readings if p.touch]
    if len(got) < need:
        raise CalibrationError(f"{what}: the ball was on the screen in {len(got)} of "
                               f"{len(readings)} readings (touch=0 in the others; at least "
                               f"{need} needed): is it on the screen, pressing it?")
    return got


def _times_s(readings: Sequence[pr.Pos]) -> np.ndarray:
    """The plate clock of ``readings`` in s from the first (unwrapped)."""
    t0 = readings[0].t_us
    return np.array([((p.t_us - t0) % pr.T_US_MODULO) / US_PER_S for p in readings])


# --- 1. the touch screen ------------------------------------------------------------------
@dataclass
class TouchFit:
    """The touch screen's calibration and how well it fits (see :func:`measure_touch`)."""

    centre: tuple[float, float]
    """Raw reading at the plate centre, x and y."""
    m_per_unit: tuple[float, float]
    sign: tuple[float, float]
    cross_ratio: tuple[float, float]
    """|raw x per m of y| / |raw x per m of x| (and for y): a rotated or skewed screen."""
    errors_m: list[float]
    """The calibrated position's error at each point, m."""
    noise_std_m: float
    """Spread of the readings of a ball held still (the sensor noise), m."""
    points: list[dict[str, Any]] = field(default_factory=list)
    """Per point: its name, the true position (m) and the mean raw reading."""


def measure_touch(plate: RawPlate, hand: Hand, cfg: CalibrationConfig) -> TouchFit:
    """The ball held on the centre and the corners (:data:`POINTS`); the raw readings fitted
    (module docstring)."""
    need = int(math.ceil(cfg.min_readings_frac * cfg.samples))
    truth, raw, spread, points = [], [], [], []
    for where, fx, fy in POINTS:
        x, y = fx * cfg.corner_m, fy * cfg.corner_m
        hand.place(x, y, where)
        readings = plate.hold((0, 0), cfg.place_steps + cfg.samples)[cfg.place_steps:]
        got = _touched(readings, need, f"touch screen, ball on {where}")
        r = np.array([[p.x_um, p.y_um] for p in got], dtype=np.float64)
        truth.append((x, y))
        raw.append(r.mean(axis=0))
        spread.append(r - r.mean(axis=0))
        points.append({"where": where, "true_m": [x, y], "raw": r.mean(axis=0).tolist()})
    hand.release()
    plate.level()
    p, q = np.array(truth), np.array(raw)
    design = np.column_stack([np.ones(len(p)), p])
    coef, *_ = np.linalg.lstsq(design, q, rcond=None)          # (3, 2): c, d/dx, d/dy
    centre, slope = coef[0], coef[1:]                            # slope[j, k] = d raw_k / d p_j
    for k in range(2):
        if abs(slope[1 - k, k]) > abs(slope[k, k]):
            raise CalibrationError(
                f"touch screen: raw {AXES[k]} follows the plate's {AXES[1 - k]} "
                f"({slope[1 - k, k]:.4g} per m) more than its {AXES[k]} ({slope[k, k]:.4g} per "
                "m): the screen's axes are swapped (swap its X and Y leads: A0/A2 with "
                "A1/A3) or it is turned by 90 degrees")
    sign = (float(np.sign(slope[0, 0])), float(np.sign(slope[1, 1])))
    m_per_unit = (float(1.0 / abs(slope[0, 0])), float(1.0 / abs(slope[1, 1])))
    cal = RigCalibration(touch_m_per_unit=m_per_unit,
                         touch_centre=(float(centre[0]), float(centre[1])), touch_sign=sign)
    errors = [float(np.hypot(*(cal.position_m(*r) - t))) for r, t in zip(q, p)]
    noise = np.concatenate(spread) * np.asarray(m_per_unit)
    cross = [float(abs(slope[1 - k, k] / slope[k, k])) for k in range(2)]
    return TouchFit(centre=(float(centre[0]), float(centre[1])),
                    m_per_unit=(m_per_unit[0], m_per_unit[1]), sign=(sign[0], sign[1]),
                    cross_ratio=(cross[0], cross[1]), errors_m=errors,
                    noise_std_m=float(noise.std()), points=points)


# --- 2. the servos ------------------------------------------------------------------------
def roll_acceleration(t_s: np.ndarray, pos_m: np.ndarray, skip_s: float, moved_m: float,
                      drag_per_s: float, edge_m: float = math.inf) -> tuple[np.ndarray, int]:
    """The constant drive (2,) m/s^2 of a roll: per axis the least-squares fit of the motion
    under a constant acceleration a and the viscous drag c (``drag_per_s``, the plant's
    ``viscous_friction``), x'' = a - c x', whose solution is linear in (x0, v0, a)::

        x(t) = x0 + v0 (1 - e^(-c t)) / c + a (t - (1 - e^(-c t)) / c) / c

    (the parabola x0 + v0 t + a t^2 / 2 for c = 0), through the samples after ``skip_s`` and
    after the ball has moved ``moved_m`` from its start, up to where it first comes
    ``edge_m`` from the centre. Returns (a, the number of samples fitted); ``ValueError`` when
    fewer than four."""
    moved = np.hypot(*(pos_m - pos_m[0]).T) >= moved_m
    first = int(np.argmax(moved)) if moved.any() else len(t_s)
    out = np.any(np.abs(pos_m) >= edge_m, axis=1)
    last = int(np.argmax(out)) if out.any() else len(t_s)
    index = np.arange(len(t_s))
    keep = (t_s >= skip_s) & (index >= first) & (index < last)
    if keep.sum() < 4:
        raise ValueError(f"{int(keep.sum())} samples of the roll after {skip_s} s and "
                         f"{moved_m} m of motion; 4 needed")
    t = t_s[keep]
    if drag_per_s > 0:
        rise = -np.expm1(-drag_per_s * t) / drag_per_s
        design = np.column_stack([np.ones_like(t), rise, (t - rise) / drag_per_s])
    else:
        design = np.column_stack([np.ones_like(t), t, 0.5 * t * t])
    coef, *_ = np.linalg.lstsq(design, pos_m[keep], rcond=None)
    return coef[2], int(keep.sum())


@dataclass
class TiltFit:
    """The servos' direction, gain and trim per axis (see :func:`measure_tilt`)."""

    sign: tuple[float, float]
    gain: tuple[float, float]
    """Plate tilt per wire tilt."""
    trim_rad: tuple[float, float]
    """The wire tilt of a level plate, rad."""
    friction_m_s2: tuple[float, float]
    """The rolling resistance's deceleration seen in the fit, m/s^2."""
    cross_ratio: tuple[float, float]
    """|the other axis's acceleration per wire tilt| / |this axis's|."""
    residual_m_s2: tuple[float, float]
    """RMS residual of the line fit, m/s^2."""
    rolls: list[dict[str, Any]] = field(default_factory=list)
    """Per roll: axis, wire tilt (rad), acceleration (m/s^2, both axes), samples fitted."""


class Roll(NamedTuple):
    """One roll of the ball: where it starts, under which raw wire tilt, for how long."""

    axis: int
    wire_rad: float
    start_m: float
    """Start on ``axis`` (0 on the other), m."""
    steps: int
    """Longest roll, control periods."""
    what: str
    """Where the hand puts the ball (told to a person)."""
    edge_m: float = math.inf
    """The roll ends once a reading puts the ball this far from the centre on either axis."""


def _roll(plate: RawPlate, hand: Hand, touch: RigCalibration, roll: Roll, min_frac: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """One roll: the ball held at ``roll.start_m`` on ``roll.axis``, let go under the raw wire
    tilt for ``roll.steps`` control periods or until it reaches ``roll.edge_m``; returns
    (plate clock s, calibrated positions (n, 2) m) of its readings."""
    axis, wire_rad, start_m, steps, what, edge_m = roll
    start = [0.0, 0.0]
    start[axis] = start_m
    hand.place(start[0], start[1], what)
    plate.hold((0, 0), PLACE_HOLD_STEPS)
    hand.release()
    wire = _wire(axis, wire_rad)
    readings: list[pr.Pos] = []
    for _ in range(steps):
        p = plate.command(wire)
        readings.append(p)
        if p.touch and np.max(np.abs(touch.position_m(p.x_um, p.y_um))) >= edge_m:
            break
    plate.level()
    got = _touched(readings, int(math.ceil(min_frac * len(readings))),
                   f"servo test, {AXES[axis]} wire tilt {wire_rad:+.3f} rad")
    return _times_s(got), np.array([touch.position_m(p.x_um, p.y_um) for p in got])


PLACE_HOLD_STEPS = 3
"""Control periods the hand holds the ball on the level plate before a roll (the plate
levelled after the previous roll)."""


def check_direction(plate: RawPlate, hand: Hand, touch: RigCalibration,
                    cfg: CalibrationConfig) -> tuple[float, float]:
    """The direction check: per axis, a roll from the centre under each sign of
    :attr:`CalibrationConfig.check_tilt_rad`; returns the sign (+1/-1) per axis with which
    the ball rolls toward + under a positive wire tilt. ``CalibrationError`` for a swapped or
    dead servo, or a trim so large that both rolls go the same way."""
    signs = []
    for axis in range(2):
        moved = []
        for sign in (1.0, -1.0):
            _, pos = _roll(plate, hand, touch, Roll(axis, sign * cfg.check_tilt_rad, 0.0,
                                                   cfg.check_steps, "the centre"),
                           cfg.min_readings_frac)
            moved.append(pos[-1] - pos[0])
        along = moved[0][axis] - moved[1][axis]
        across = moved[0][1 - axis] - moved[1][1 - axis]
        if abs(across) > abs(along):
            raise CalibrationError(
                f"direction check: the {AXES[axis]} wire tilt moved the ball along "
                f"{AXES[1 - axis]} ({across * 1e3:+.1f} mm) more than along {AXES[axis]} "
                f"({along * 1e3:+.1f} mm): the servos are swapped (swap the plugs on D9 and "
                "D10), or this servo does not move the plate")
        if moved[0][axis] * moved[1][axis] > 0:
            raise CalibrationError(
                f"direction check: under both signs of the {AXES[axis]} wire tilt "
                f"(+-{cfg.check_tilt_rad} rad) the ball rolled the same way: the plate is "
                f"far from level at a level command (re-centre the {AXES[axis]} servo horn)")
        signs.append(float(np.sign(along)))
    return (signs[0], signs[1])


def measure_tilt(plate: RawPlate, hand: Hand, touch: RigCalibration, plant: PlantParams,
                 cfg: CalibrationConfig) -> TiltFit:
    """The direction check (:func:`check_direction`), then per axis the rolls of
    :attr:`CalibrationConfig.tilt_tilts_rad`, each from the side it rolls away from; the line
    fit of the module docstring."""
    drive = plant.drive_gain_m_s2_rad
    direction = check_direction(plate, hand, touch, cfg)
    out: dict[str, list[float]] = {k: [] for k in ("gain", "trim", "friction", "cross",
                                                   "residual")}
    rolls: list[dict[str, Any]] = []
    for axis in range(2):
        accel = []
        for tilt in cfg.tilt_tilts_rad:
            start = -direction[axis] * float(np.sign(tilt)) * cfg.tilt_start_m
            t, pos = _roll(plate, hand, touch,
                           Roll(axis, tilt, start, cfg.tilt_steps,
                                f"the start mark of the {AXES[axis]} roll", cfg.edge_m),
                           cfg.min_readings_frac)
            try:
                a, n = roll_acceleration(t, pos, cfg.fit_skip_s, cfg.moved_m,
                                         plant.viscous_friction, cfg.edge_m)
            except ValueError as err:
                raise CalibrationError(f"servo test, {AXES[axis]} tilt {tilt:+.3f} rad: {err} "
                                       "(did the ball roll? is the servo powered?)") from None
            accel.append(a)
            rolls.append({"axis": AXES[axis], "wire_rad": tilt, "start_m": start,
                          "accel_m_s2": a.tolist(), "samples": n})
        acc = np.array(accel)                              # (tilts, 2)
        w = np.array(cfg.tilt_tilts_rad)
        own, other = acc[:, axis], acc[:, 1 - axis]
        design = np.column_stack([np.ones_like(w), w, -np.sign(own)])
        (alpha, beta, friction), *_ = np.linalg.lstsq(design, own, rcond=None)
        slope_other = np.polyfit(w, other, 1)[0]
        if np.sign(beta) != direction[axis]:
            raise CalibrationError(
                f"servo test: the {AXES[axis]} rolls say direction {np.sign(beta):+.0f}, the "
                f"direction check {direction[axis]:+.0f}: the ball's motion does not follow "
                "the servo (binding linkage? a loose horn?)")
        out["gain"].append(float(abs(beta) / drive))
        out["trim"].append(float(-alpha / beta))
        out["friction"].append(float(friction))
        out["cross"].append(float(abs(slope_other / beta)))
        out["residual"].append(float(np.sqrt(np.mean((design @ [alpha, beta, friction]
                                                      - own) ** 2))))

    def pair(name: str) -> tuple[float, float]:
        return (out[name][0], out[name][1])

    return TiltFit(sign=direction, gain=pair("gain"), trim_rad=pair("trim"),
                   friction_m_s2=pair("friction"), cross_ratio=pair("cross"),
                   residual_m_s2=pair("residual"), rolls=rolls)


# --- 3. the step test ---------------------------------------------------------------------
@dataclass
class StepTrial:
    """One step of the step test: the axis, the plate tilt commanded per control period (rad,
    in plate axes), and the measured position (m) answering each command."""

    axis: int
    start_m: np.ndarray
    """(2,) where the ball rested before the step."""
    velocity_m_s: np.ndarray
    """(2,) its measured velocity then (at rest: the noise's; the model starts at rest)."""
    commands_rad: np.ndarray
    """(steps, 2)."""
    positions_m: np.ndarray
    """(steps, 2)."""


@dataclass
class StepFit:
    """The command delay and the servo lag that fit the step test best."""

    delay_steps: int
    servo_tau_s: float
    delay_s: float
    """``delay_steps`` control periods, s."""
    total_s: float
    """``delay_s + servo_tau_s``: the effective dead time the host sees (the best-determined
    number of the step test), s."""
    rms_m: float
    """RMS distance between the model's and the measured positions, m."""
    best_per_delay: dict[int, tuple[float, float]]
    """Per command delay: (its best servo lag s, its RMS m): how clearly the delay is set."""
    trials: int


def measure_step(plate: RawPlate, hand: Hand, rig: RigCalibration, plant: PlantParams,
                 cfg: CalibrationConfig, host_limit_rad: float) -> list[StepTrial]:
    """Per axis and direction, :attr:`CalibrationConfig.step_trials` steps of the trimmed plate
    from a ball at rest; the commands and the positions of each."""
    need = int(math.ceil(cfg.min_readings_frac * cfg.step_steps))
    level = rig.wire_tilt_urad(np.zeros(2), host_limit_rad)[0]
    level_wire = (int(level[0]), int(level[1]))
    trials = []
    for axis in range(2):
        for direction in (1.0, -1.0) * cfg.step_trials:
            start = np.zeros(2)
            start[axis] = -direction * cfg.step_start_m
            hand.place(float(start[0]), float(start[1]),
                       f"the start mark of the {AXES[axis]} step")
            plate.hold(level_wire, cfg.place_steps)
            hand.release()
            pre = _touched(plate.hold(level_wire, cfg.pre_steps), cfg.pre_steps // 2,
                           f"step test, {AXES[axis]}: before the step")
            tail = pre[len(pre) // 2:]
            pos_pre = np.array([rig.position_m(p.x_um, p.y_um) for p in tail])
            vel = np.polyfit(_times_s(tail), pos_pre, 1)[0] if len(tail) > 2 else np.zeros(2)
            if np.hypot(*vel) > cfg.rest_speed_m_s:
                raise CalibrationError(
                    f"step test, {AXES[axis]}: the ball was not at rest before the step "
                    f"({np.hypot(*vel):.3f} m/s > {cfg.rest_speed_m_s} m/s): let go of it at "
                    "once, on a level plate (is the trim right?)")
            cmd = np.zeros(2)
            cmd[axis] = direction * cfg.step_tilt_rad
            wire, applied = rig.wire_tilt_urad(cmd, host_limit_rad)
            readings = plate.hold((int(wire[0]), int(wire[1])), cfg.step_steps)
            plate.level()
            _touched(readings, need, f"step test, {AXES[axis]}: after the step")
            positions = np.array([rig.position_m(p.x_um, p.y_um) if p.touch
                                  else np.full(2, np.nan) for p in readings])
            # At rest (the ball in the rolling resistance's dead zone): the model starts at
            # rest where it lay; the measured speed is the sensor noise's.
            trials.append(StepTrial(axis=axis, start_m=pos_pre.mean(axis=0), velocity_m_s=vel,
                                    commands_rad=np.tile(applied, (cfg.step_steps, 1)),
                                    positions_m=positions))
    return trials


def simulate_steps(trials: Sequence[StepTrial], plant: PlantParams) -> np.ndarray:
    """The project's plant model over the trials' commands, all trials as one batch, each
    from its measured start at rest (no noise): (trials, steps, 2) positions after each
    step."""
    params = plant.replace(pos_noise_std_m=0.0, pos_quant_m=0.0, turbulence_rate_hz=0.0,
                           vibration_amp_rad=0.0, init_pos_m=None, init_vel_m_s=None)
    batch = len(trials)
    rng = np.random.default_rng(0)
    state = initial_state(params, rng, batch, np.array([t.start_m for t in trials]),
                          np.zeros((batch, 2)))
    noise = NoiseStreams(params, [np.random.default_rng(k) for k in range(batch)])
    steps = trials[0].commands_rad.shape[0]
    out = np.empty((batch, steps, 2))
    for k in range(steps):
        cmd = np.array([t.commands_rad[k] for t in trials])
        state = plant_step(state, cmd, params, noise.next())
        out[:, k] = state.pos_m
    return out


def fit_step(trials: Sequence[StepTrial], plant: PlantParams, cfg: CalibrationConfig
             ) -> StepFit:
    """The command delay (0 .. ``max_delay_steps``) and servo lag (a grid of ``tau_step_s`` up
    to ``tau_max_s``) whose model positions (:func:`simulate_steps`) are closest to the
    measured ones along each trial's axis (least squares): per delay the best lag; then the
    shortest delay whose fit is within :attr:`CalibrationConfig.delay_rms_tolerance` of the
    best one, with its lag."""
    if not trials:
        raise ValueError("fit_step needs at least one trial")
    measured = np.array([t.positions_m[:, t.axis] for t in trials])
    axes = [t.axis for t in trials]
    valid = np.isfinite(measured)
    taus = np.round(np.arange(0.0, cfg.tau_max_s + cfg.tau_step_s / 2, cfg.tau_step_s), 9)
    best: dict[int, tuple[float, float]] = {}
    for delay in range(cfg.max_delay_steps + 1):
        for tau in taus:
            sim = simulate_steps(trials, plant.replace(delay_steps=delay,
                                                       servo_tau_s=float(tau)))
            model = sim[np.arange(len(trials)), :, axes]
            rms = float(np.sqrt(np.mean((model - measured)[valid] ** 2)))
            if delay not in best or rms < best[delay][1]:
                best[delay] = (float(tau), rms)
    lowest = min(rms for _, rms in best.values())
    delay = min(d for d, (_, rms) in best.items()
                if rms <= lowest * (1.0 + cfg.delay_rms_tolerance))
    tau, rms = best[delay]
    delay_s = delay * plant.control_period_s
    return StepFit(delay_steps=delay, servo_tau_s=tau, delay_s=delay_s, total_s=delay_s + tau,
                   rms_m=rms, best_per_delay=best, trials=len(trials))


# --- all of it ------------------------------------------------------------------------------
@dataclass
class CalibrationResult:
    """What :func:`calibrate` found."""

    rig: RigCalibration
    plant_fields: dict[str, Any]
    """The host's plant model: ``delay_steps``, ``servo_tau_s``, ``pos_noise_std_m``."""
    touch: TouchFit
    tilt: TiltFit
    step: StepFit

    def as_dict(self) -> dict[str, Any]:
        """Plain data (for ``calibration.json``)."""
        step = dataclasses.asdict(self.step)
        step["best_per_delay"] = {str(k): list(v) for k, v in self.step.best_per_delay.items()}
        return {"rig": self.rig.to_dict(), "plant": dict(self.plant_fields),
                "touch": dataclasses.asdict(self.touch), "tilt": dataclasses.asdict(self.tilt),
                "step": step}


def calibrate(plate: RawPlate, hand: Hand, plant: PlantParams, cfg: CalibrationConfig,
              name: str, servo_limit_rad: tuple[float, float], host_limit_rad: float,
              say: Callable[[str], Any] = lambda text: None) -> CalibrationResult:
    """The touch screen, the servos, then the step test (module docstring); ``say`` reports
    progress. The plate is left level."""
    try:
        say("1/3 touch screen: the centre and the four corners")
        touch = measure_touch(plate, hand, cfg)
        touch_cal = RigCalibration(name=name, touch_m_per_unit=touch.m_per_unit,
                                   touch_centre=touch.centre, touch_sign=touch.sign,
                                   servo_limit_rad=servo_limit_rad)
        say(f"    centre {touch.centre[0]:.1f}, {touch.centre[1]:.1f} raw units, "
            f"{touch.m_per_unit[0]:.4g} / {touch.m_per_unit[1]:.4g} m per unit, signs "
            f"{touch.sign[0]:+.0f} / {touch.sign[1]:+.0f}; largest error at a point "
            f"{max(touch.errors_m) * 1e3:.2f} mm")
        say("2/3 servos: direction, gain and trim, rolls from the centre")
        tilt = measure_tilt(plate, hand, touch_cal, plant, cfg)
        for k in range(2):
            if abs(tilt.trim_rad[k]) >= servo_limit_rad[k]:
                raise CalibrationError(f"servo test: the {AXES[k]} trim {tilt.trim_rad[k]:+.4f} "
                                       f"rad is beyond the servo limit {servo_limit_rad[k]} rad"
                                       ": re-centre the servo horn on its spline")
        rig = dataclasses.replace(touch_cal, tilt_sign=tilt.sign, tilt_gain=tilt.gain,
                                  tilt_trim_rad=tilt.trim_rad)
        say(f"    signs {tilt.sign[0]:+.0f} / {tilt.sign[1]:+.0f}, gains {tilt.gain[0]:.3f} / "
            f"{tilt.gain[1]:.3f}, trims {tilt.trim_rad[0] * 1e3:+.2f} / "
            f"{tilt.trim_rad[1] * 1e3:+.2f} mrad")
        say("3/3 step test: command delay and servo lag")
        trials = measure_step(plate, hand, rig, plant, cfg, host_limit_rad)
        step = fit_step(trials, plant, cfg)
        say(f"    command delay {step.delay_steps} control periods ({step.delay_s * 1e3:.0f} "
            f"ms), servo lag {step.servo_tau_s * 1e3:.0f} ms (model RMS "
            f"{step.rms_m * 1e3:.2f} mm)")
    finally:
        plate.level()
    fields = {"delay_steps": step.delay_steps, "servo_tau_s": step.servo_tau_s,
              "pos_noise_std_m": touch.noise_std_m}
    return CalibrationResult(rig=rig, plant_fields=fields, touch=touch, tilt=tilt, step=step)


# --- the firmware's own constants -----------------------------------------------------------
HEADER_SERVO = ("SERVO_X_CENTRE_US", "SERVO_Y_CENTRE_US", "SERVO_X_SIGN", "SERVO_Y_SIGN",
                "SERVO_US_PER_RAD", "LINKAGE_RATIO")
"""The servo constants of plate_config.h that :func:`header_suggestions` needs."""
HEADER_SCREEN = ("SCREEN_X_UM", "SCREEN_Y_UM", "SCREEN_X_ADC_AT_MINUS_EDGE",
                 "SCREEN_X_ADC_AT_PLUS_EDGE", "SCREEN_Y_ADC_AT_MINUS_EDGE",
                 "SCREEN_Y_ADC_AT_PLUS_EDGE", "SCREEN_X_SIGN", "SCREEN_Y_SIGN")
"""The screen constants of plate_config.h that :func:`header_suggestions` needs."""


def header_suggestions(result: CalibrationResult, header: dict[str, float]) -> dict[str, float]:
    """The ``plate_config.h`` values that make the firmware's own calibration what was
    measured (then the host's rig calibration is the identity: ``serial.rig=emulator``),
    from the values in force (``header``: the constants of :data:`HEADER_SERVO` and
    :data:`HEADER_SCREEN`). Valid for a firmware that reports micrometres (the reference
    firmware). The linkage ratio absorbs the gain."""
    missing = [k for k in HEADER_SERVO + HEADER_SCREEN if k not in header]
    if missing:
        raise ValueError(f"header lacks {missing}")
    out: dict[str, float] = {}
    rig = result.rig
    us_rad = header["SERVO_US_PER_RAD"] * header["LINKAGE_RATIO"]
    for k, ax in enumerate(AXES):
        old_sign = header[f"SERVO_{ax.upper()}_SIGN"]
        # The pulse of a level plate: the one the old firmware sends for the trim's wire tilt.
        out[f"SERVO_{ax.upper()}_CENTRE_US"] = round(
            header[f"SERVO_{ax.upper()}_CENTRE_US"] + old_sign * rig.tilt_trim_rad[k] * us_rad, 1)
        out[f"SERVO_{ax.upper()}_SIGN"] = old_sign * rig.tilt_sign[k]
        # The firmware's width, ADC ends and sign give raw_um = s (adc - mid) W / span; the
        # rig maps raw to metres: p = s_r (raw - c) m. New ends so that the firmware reports p.
        width = header[f"SCREEN_{ax.upper()}_UM"]
        lo = header[f"SCREEN_{ax.upper()}_ADC_AT_MINUS_EDGE"]
        hi = header[f"SCREEN_{ax.upper()}_ADC_AT_PLUS_EDGE"]
        s_old = header[f"SCREEN_{ax.upper()}_SIGN"]
        counts_per_um = (hi - lo) / width
        adc_centre = (lo + hi) / 2 + s_old * rig.touch_centre[k] * counts_per_um
        # d adc / d p (per um of true position)
        slope = s_old * rig.touch_sign[k] / (rig.touch_m_per_unit[k] * 1e6) * counts_per_um
        half = abs(slope) * width / 2
        out[f"SCREEN_{ax.upper()}_ADC_AT_MINUS_EDGE"] = round(adc_centre - half)
        out[f"SCREEN_{ax.upper()}_ADC_AT_PLUS_EDGE"] = round(adc_centre + half)
        out[f"SCREEN_{ax.upper()}_SIGN"] = float(np.sign(slope))
    gain = float(np.mean(rig.tilt_gain))
    out["LINKAGE_RATIO"] = round(header["LINKAGE_RATIO"] / gain, 4)
    return out
