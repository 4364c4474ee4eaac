"""Configuration of the serial backend: the link (:class:`SerialConfig`) and the rig's
calibration (:class:`RigCalibration`, one preset per rig in :data:`RIG_PRESETS`).

Both are frozen dataclasses of simple field types so that a Hydra layer can map
``serial.<field>=...`` onto them; nothing here knows about Hydra.

Calibration model (per axis k in x, y)::

    position_m[k] = touch_sign[k] * (raw[k] - touch_centre[k]) * touch_m_per_unit[k]
    raw_tilt[k]   = tilt_sign[k] * tilt_rad[k] / tilt_gain[k] + tilt_trim_rad[k]  (then clipped)

``raw`` are the integers of a POS line (micrometres for the emulator; a rig's firmware may
send raw touch-controller counts). The tilt the host sends on the wire is always clipped to
``[-limit, +limit]`` with ``limit = min(SerialConfig.max_tilt_rad, servo_limit_rad[k])``,
after sign and trim, so no command outside the configured limits ever leaves the host.

``SerialConfig.rig`` names a preset of :data:`RIG_PRESETS` or a rig calibration file (YAML
with :class:`RigCalibration`'s fields, as ``snnctl-calibrate`` writes it:
:func:`load_rig_file`). How to calibrate a rig by hand (``snnctl-calibrate`` measures all of
it, :mod:`snnctl.hardware.calibrate`):

1. ``touch_centre``: place the ball on the plate's mechanical centre; read the raw x, y.
2. ``touch_m_per_unit``: roll the ball to two marks a known distance apart along each axis;
   metres / difference of raw readings.
3. ``touch_sign``: +1 if the raw value grows when the ball moves toward the plate's +x (+y),
   else -1.
4. ``tilt_sign``: send a small positive tilt on x; +1 if the ball accelerates toward +x.
5. ``tilt_trim_rad``: the wire tilt at which a ball at rest on the centre does not roll.
6. ``tilt_gain``: plate tilt per wire tilt (1 when the firmware's servo and linkage constants
   are right): the ball's acceleration per wire tilt divided by g / (1 + kappa).
7. ``servo_limit_rad``: the largest tilt the mechanics allow without binding, per axis.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from snnctl.common.io import CheckpointError, atomic_write_text, read_user_file
from snnctl.protocol import URAD_PER_RAD

TIMINGS = ("lockstep", "streaming")

Pair = tuple[float, float]


def _pair(name: str, value: Any) -> Pair:
    try:
        items = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} must be a pair (x, y) of finite numbers") from None
    if len(items) != 2 or not all(math.isfinite(v) for v in items):
        raise ValueError(f"{name}={value!r} must be a pair (x, y) of finite numbers")
    return items


@dataclass(frozen=True)
class RigCalibration:
    """Touch-screen and servo calibration of one rig (see the module docstring)."""

    name: str = "emulator"
    """Preset name, written into run records."""
    touch_m_per_unit: Pair = (1e-6, 1e-6)
    """Metres per raw touch unit, x and y (the emulator sends micrometres: 1e-6)."""
    touch_centre: Pair = (0.0, 0.0)
    """Raw reading at the plate centre, x and y."""
    touch_sign: Pair = (1.0, 1.0)
    """+1 or -1: direction of the raw touch axes relative to the plate's axes."""
    tilt_sign: Pair = (1.0, 1.0)
    """+1 or -1: direction of the servo axes relative to the protocol's tilt convention."""
    tilt_trim_rad: Pair = (0.0, 0.0)
    """Wire tilt that levels the plate (added after the sign)."""
    servo_limit_rad: Pair = (0.10, 0.10)
    """Largest |wire tilt| the mechanics allow, per axis."""
    tilt_gain: Pair = (1.0, 1.0)
    """Plate tilt per wire tilt, per axis (1: the firmware's servo gain and linkage ratio are
    right; the host divides the tilt it wants by this)."""

    def __post_init__(self) -> None:
        for f in ("touch_m_per_unit", "touch_centre", "touch_sign", "tilt_sign",
                  "tilt_trim_rad", "servo_limit_rad", "tilt_gain"):
            object.__setattr__(self, f, _pair(f, getattr(self, f)))
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name={self.name!r} must be a non-empty string")
        if not all(v > 0 for v in self.touch_m_per_unit):
            raise ValueError(f"touch_m_per_unit={self.touch_m_per_unit!r} must be > 0")
        if not all(v > 0 for v in self.tilt_gain):
            raise ValueError(f"tilt_gain={self.tilt_gain!r} must be > 0")
        if not all(v > 0 for v in self.servo_limit_rad):
            raise ValueError(f"servo_limit_rad={self.servo_limit_rad!r} must be > 0")
        for f in ("touch_sign", "tilt_sign"):
            if not all(v in (-1.0, 1.0) for v in getattr(self, f)):
                raise ValueError(f"{f}={getattr(self, f)!r}: each entry must be +1 or -1")
        if not all(abs(t) < lim for t, lim in zip(self.tilt_trim_rad, self.servo_limit_rad)):
            raise ValueError(f"tilt_trim_rad={self.tilt_trim_rad!r} must be within "
                             f"servo_limit_rad={self.servo_limit_rad!r}")


    # --- the calibration itself ----------------------------------------------------
    def position_m(self, raw_x: float, raw_y: float) -> np.ndarray:
        """(2,) ball position in metres (plate axes) of a POS reading in raw units."""
        raw = np.array([raw_x, raw_y], dtype=np.float64)
        return (np.asarray(self.touch_sign) * (raw - np.asarray(self.touch_centre))
                * np.asarray(self.touch_m_per_unit))

    def tilt_limit_rad(self, host_limit_rad: float) -> np.ndarray:
        """(2,) largest |wire tilt| per axis: min(host limit, servo limit)."""
        return np.minimum(float(host_limit_rad), np.asarray(self.servo_limit_rad))

    def wire_tilt_urad(self, tilt_rad: np.ndarray, host_limit_rad: float
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Tilt command (2,) in plate axes -> (wire tilt (2,) int µrad, tilt (2,) rad the
        plate will apply in plate axes). The wire value is within the limits whatever
        ``tilt_rad`` is (NaN counts as 0)."""
        host = float(host_limit_rad)
        wire_urad = np.zeros(2, dtype=np.int64)
        applied = np.zeros(2)
        for k, t in enumerate(np.asarray(tilt_rad, dtype=np.float64).reshape(2).tolist()):
            lim = min(host, self.servo_limit_rad[k])
            t = t if math.isfinite(t) else 0.0
            gain = self.tilt_gain[k]
            w = self.tilt_sign[k] * min(max(t, -lim), lim) / gain + self.tilt_trim_rad[k]
            w = min(max(w, -lim), lim)
            # Round toward zero so that rounding can never leave the limit.
            wire_urad[k] = math.trunc(w * URAD_PER_RAD)
            applied[k] = self.tilt_sign[k] * (wire_urad[k] / URAD_PER_RAD
                                              - self.tilt_trim_rad[k]) * gain
        return wire_urad, applied


    def to_dict(self) -> dict[str, Any]:
        """The fields as plain data (pairs as lists): what a rig file holds."""
        return {f.name: (list(v) if isinstance(v, tuple) else v)
                for f in dataclasses.fields(self) for v in (getattr(self, f.name),)}


RIG_FILE_SUFFIXES = (".yaml", ".yml")
"""A ``SerialConfig.rig`` ending so is a rig calibration file, not a preset name."""
MAX_RIG_FILE_BYTES = 1 << 20
"""A rig calibration file is read only up to this size (a few hundred bytes are written)."""


def is_rig_file(rig: str) -> bool:
    """``rig`` names a rig calibration file (a path ending in ``.yaml`` / ``.yml``)."""
    return isinstance(rig, str) and rig.lower().endswith(RIG_FILE_SUFFIXES)


def load_rig_file(path: str | Path) -> RigCalibration:
    """The :class:`RigCalibration` of a rig calibration file (YAML mapping of its fields, as
    ``snnctl-calibrate`` writes it); ``ValueError`` naming the file and what is wrong."""
    try:
        data = yaml.safe_load(read_user_file(path, MAX_RIG_FILE_BYTES).decode("utf-8"))
    except CheckpointError as err:            # (read_user_file's: missing, empty, a folder)
        raise ValueError(f"rig file {str(path)!r}: {err.problem}") from None
    except (OSError, ValueError, yaml.YAMLError) as err:
        raise ValueError(f"rig file {str(path)!r} cannot be read: "
                         f"{' '.join(str(err).split())}") from None
    if not isinstance(data, dict):
        raise ValueError(f"rig file {str(path)!r} must be a mapping of RigCalibration fields, "
                         f"not {type(data).__name__}")
    fields = [f.name for f in dataclasses.fields(RigCalibration)]
    unknown = sorted(str(k) for k in data if k not in fields)
    if unknown:
        raise ValueError(f"rig file {str(path)!r}: {unknown} are not RigCalibration fields; "
                         f"allowed: {fields}")
    try:
        values: dict[str, Any] = {str(k): tuple(v) if isinstance(v, list) else v
                                  for k, v in data.items()}
        return RigCalibration(**values)
    except (TypeError, ValueError) as err:
        raise ValueError(f"rig file {str(path)!r}: {err}") from None


def write_rig_file(path: str | Path, calibration: RigCalibration, comment: str = "") -> Path:
    """Write ``calibration`` as a rig calibration file (YAML, atomically), ``comment`` lines
    first (as ``#`` comments)."""
    head = "".join(f"# {line}\n" if line else "#\n" for line in comment.splitlines())
    return atomic_write_text(path, head + yaml.safe_dump(calibration.to_dict(), sort_keys=False,
                                                        default_flow_style=None))


RIG_PRESETS: dict[str, RigCalibration] = {
    "emulator": RigCalibration(),
    # A template for a rig like the paper's (a 7-inch capacitive touch screen reporting pixels,
    # 800 x 480, y axis pointing down, two hobby servos). The numbers are examples of the
    # order of magnitude, not a measurement: calibrate your rig (module docstring) and add it.
    "touch7_example": RigCalibration(
        name="touch7_example", touch_m_per_unit=(0.000193, 0.000193),
        touch_centre=(400.0, 240.0), touch_sign=(1.0, -1.0), tilt_sign=(1.0, 1.0),
        tilt_trim_rad=(0.0, 0.0), servo_limit_rad=(0.08, 0.08)),
}
"""Calibration presets by rig name (``SerialConfig.rig``)."""


@dataclass(frozen=True)
class SerialConfig:
    """How the host talks to a plate over a serial link (``docs/reference/protocol.md``)."""

    url: str = "loop://"
    """Port URL for ``serial.serial_for_url``: ``/dev/ttyUSB0``, ``/dev/pts/N``,
    ``socket://host:port``, ``loop://``."""
    baudrate: int = 115200
    """Link speed (8N1)."""
    timing: str = "lockstep"
    """"lockstep": one POS per CMD; "streaming": the plate streams POS at its own rate."""
    read_timeout_s: float = 0.1
    """The resend timeout (RTO) before any round trip has been measured: how long the first
    request (the HELLO, or the first CMD without a handshake) waits for its answer before it
    is sent again. From the first answer on, the RTO follows the measured round trips
    (:attr:`rto_min_s` .. :attr:`rto_max_s`, RFC 6298: ``docs/reference/protocol.md``). The
    resends of a request go on until :attr:`link_timeout_s`. Within ``rto_min_s`` ..
    ``rto_max_s``."""
    rto_min_s: float = 0.005
    """Floor of the RTO: a request is never resent sooner than this after its last send for
    lack of an answer. A few ms: above a pseudo-terminal's ~1 ms round trip and the
    scheduling jitter of a loaded host; on a pty it lets the link timeout hold 20 resends."""
    rto_max_s: float = 0.1
    """Ceiling of the RTO and of its backoff (the fixed read timeout of revision 1.1 before
    resend pacing): however slow the round trips, a request waiting this long is resent."""
    rtt_alpha: float = 0.125
    """Weight of a new round trip in the smoothed round trip SRTT (RFC 6298's alpha, 1/8);
    in (0, 1]."""
    rtt_beta: float = 0.25
    """Weight of a new deviation in the round-trip variation RTTVAR (RFC 6298's beta, 1/4);
    in (0, 1]."""
    rto_k: float = 4.0
    """RTO = SRTT + rto_k * RTTVAR (RFC 6298's K), then clamped to ``rto_min_s`` ..
    ``rto_max_s``; > 0."""
    rto_backoff: float = 2.0
    """Each successive timeout of one request multiplies its wait by this (exponential
    backoff; the next request starts again from the RTO); >= 1 (1: no backoff)."""
    rto_backoff_cap: float = 4.0
    """The backed-off wait of a request is at most this many times the RTO it started with
    (and never above ``rto_max_s``): with the defaults a pty's waits run 5, 10, 20, 20, ...
    ms; >= 1."""
    link_timeout_s: float = 0.5
    """The link is dead after this long without a valid POS (the plate's watchdog: it goes
    level by itself after 0.5 s without a CMD): LEVEL, the record saved, an error. Lock-step:
    counted from a CMD's first send; streaming: from the last accepted sample of the episode
    (the wait between a reset and the episode's first step excepted), whatever was silent,
    the plate or the host. At least ``rto_max_s``."""
    resend_on_discard: bool = True
    """When a discarded line arrives while an answer is awaited (the plate answers each CMD
    with one line, so it was the answer, damaged), resend at once instead of waiting out the
    RTO; at most once per wait (the request's current, backed-off RTO), so an echoing line
    cannot start a resend storm."""
    gap_wait_periods: float = 1.5
    """Streaming: a step whose CMD is not acked by a sample within this many control periods
    is a gap; the observer predicts the step's observation."""
    touch_lost_s: float = 0.5
    """touch = 0 for longer than this (plate clock) ends the episode as a failure."""
    reset_wait_s: float = 5.0
    """At reset, how long to wait (plate clock) for a ball on the screen before an error."""
    handshake: bool = True
    """Send HELLO when the port opens and require a protocol v1 answer."""
    hello_timeout_s: float = 1.0
    """Longest wait for the HELLO answer; HELLO is resent meanwhile, first after
    ``read_timeout_s`` (no round trip is known yet), then with backoff."""
    max_tilt_rad: float = 0.10
    """Host tilt limit per axis; the wire tilt never exceeds min(this, rig servo limit)."""
    rig: str = "emulator"
    """The rig's calibration: a preset, a key of :data:`RIG_PRESETS`, or the path of a rig
    calibration file (``.yaml``, as ``snnctl-calibrate`` writes it: :func:`load_rig_file`)."""
    max_episode_steps: int = 5000
    """Episode length in control periods (truncation)."""
    record_path: str = ""
    """Where the step record is saved (JSON) on a fatal link error and on close; "" = never."""

    def __post_init__(self) -> None:
        if not isinstance(self.url, str) or not self.url:
            raise ValueError(f"url={self.url!r} must be a non-empty port URL")
        if self.timing not in TIMINGS:
            raise ValueError(f"timing={self.timing!r} is unknown; allowed: {TIMINGS}")
        if not isinstance(self.baudrate, int) or self.baudrate <= 0:
            raise ValueError(f"baudrate={self.baudrate!r} must be a positive integer")
        for f in ("read_timeout_s", "link_timeout_s", "touch_lost_s", "reset_wait_s",
                  "hello_timeout_s", "max_tilt_rad", "gap_wait_periods", "rto_min_s",
                  "rto_max_s", "rtt_alpha", "rtt_beta", "rto_k", "rto_backoff",
                  "rto_backoff_cap"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"{f}={v!r} must be a finite number > 0")
        self._check_resend_pacing()
        if self.gap_wait_periods < 1.0:
            raise ValueError(f"gap_wait_periods={self.gap_wait_periods!r} must be >= 1 (a "
                             "sample is due one control period after the CMD)")
        if not isinstance(self.resend_on_discard, bool):
            raise ValueError(f"resend_on_discard={self.resend_on_discard!r} must be true or "
                             "false")
        if not isinstance(self.max_episode_steps, int) or self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps={self.max_episode_steps!r} must be an "
                             "integer >= 1")
        if is_rig_file(self.rig):
            load_rig_file(self.rig)       # (read again by :attr:`calibration`; checked now)
        elif self.rig not in RIG_PRESETS:
            raise ValueError(f"rig={self.rig!r} is unknown; allowed: {sorted(RIG_PRESETS)} "
                             "or a rig calibration file (.yaml, written by snnctl-calibrate)")

    def _check_resend_pacing(self) -> None:
        """The RTO's bounds and constants fit together (each is already a finite number > 0)."""
        if self.rto_min_s > self.rto_max_s:
            raise ValueError(f"rto_min_s={self.rto_min_s!r} must be <= rto_max_s="
                             f"{self.rto_max_s!r} (the floor of the resend timeout cannot lie "
                             "above its ceiling)")
        if not self.rto_min_s <= self.read_timeout_s <= self.rto_max_s:
            raise ValueError(f"read_timeout_s={self.read_timeout_s!r} must lie within rto_min_s="
                             f"{self.rto_min_s!r} .. rto_max_s={self.rto_max_s!r} (it is the "
                             "resend timeout before any round trip is measured)")
        if self.link_timeout_s < self.rto_max_s:
            raise ValueError(f"link_timeout_s={self.link_timeout_s!r} must be >= rto_max_s="
                             f"{self.rto_max_s!r} (the link is judged over at least one "
                             "longest resend timeout)")
        for f in ("rtt_alpha", "rtt_beta"):
            if getattr(self, f) > 1.0:
                raise ValueError(f"{f}={getattr(self, f)!r} must be in (0, 1] (the weight of a "
                                 "new sample in a running mean)")
        for f in ("rto_backoff", "rto_backoff_cap"):
            if getattr(self, f) < 1.0:
                raise ValueError(f"{f}={getattr(self, f)!r} must be >= 1 (a backed-off wait is "
                                 "never shorter than the RTO; 1: no backoff)")

    @property
    def calibration(self) -> RigCalibration:
        """The rig calibration :attr:`rig` names (a preset, or read from its file)."""
        return load_rig_file(self.rig) if is_rig_file(self.rig) else RIG_PRESETS[self.rig]

    def replace(self, **changes: Any) -> SerialConfig:
        return dataclasses.replace(self, **changes)
