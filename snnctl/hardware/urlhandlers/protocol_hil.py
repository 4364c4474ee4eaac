"""pyserial protocol handler ``hil://``: the reference plate firmware (``firmware/``) running in
simavr, co-simulated with the project's plant: hardware in the loop, behind a port URL.

``serial.serial_for_url("hil:///abs/path/snnctl_plate_lockstep.elf?seed=0")`` (or
``snnctl mode=serial serial.url=hil:///abs/path/...elf``) starts the harness ``plate_hil`` (a C
program around libsimavr, ``firmware/hil/plate_hil.c``, built by ``make -C firmware/hil``) as
a subprocess, loads the ELF into a simulated ATmega328P at 16 MHz and returns a
pyserial-compatible port. A relative path (``hil://firmware/build/x.elf``) is taken from the
working folder. The link registers this handler's package
(:func:`snnctl.hardware.link.open_port`); nothing needs importing.

Where the harness is (the first that applies): the URL option ``harness=PATH``; the
environment variable ``SNNCTL_PLATE_HIL``; ``hil/build/plate_hil`` in the ELF's firmware
tree (the ELF's folder or the folder above it: ``firmware/build/x.elf`` finds
``firmware/hil/build/plate_hil``). A missing ELF or harness is one line naming the path and
the ``make`` that builds it, raised as :class:`HilError` (a ``serial.SerialException``: the
link's :class:`~snnctl.hardware.link.PortOpenError`, exit status 2).

Co-simulation: one time, the AVR's cycle counter.

* Time advances only inside the port's calls: a ``read`` with timeout T runs the simulation
  until the requested bytes are there or T *simulated* seconds passed; ``sleep(s)`` runs it
  for s; ``flush``/``out_waiting`` run it until the bytes written are on the wire. Between two
  calls nothing moves, so the host's own computing takes no simulated time. :meth:`Serial.clock`
  is the simulated time in seconds; :class:`~snnctl.hardware.serial_env.SerialPlateEnv`
  takes its clock and sleep from a port that offers them, so every deadline of the link
  (resends, the link timeout, the streaming gaps) is simulated time too and a run is a
  function of the seed: the same seed gives the same bytes at the same cycles and the same
  trajectory, bit for bit, in lock-step and in streaming, faults included. It runs as fast as
  the machine allows (``benchmarks/hil_speed.py`` prints simulated s per wall s).
* Every slice (``slice_ms``, 1 ms) the plant advances one step of the project's pure step
  function :func:`snnctl.physics.plant.plant_step` (``PlantParams`` with ``control_period_s =
  physics_dt_s =`` the slice, ``delay_steps = 0``: the delay is the firmware's real latency;
  ``pos_quant_m = 0``: the ADC quantises) under the plate tilt of the servo model. The harness
  measures every servo pulse to the cycle; the servo model turns the last pulse of each axis
  into a horn angle and, through the linkage, a plate tilt with the TRUE rig constants (which
  may differ from the firmware's calibration on purpose)::

      tilt[k] = servo_sign[k] * (pulse_us[k] - servo_centre_us[k])
                / (servo_us_per_rad * linkage_ratio)

  The plant's own servo dynamics (``servo_tau_s``, ``servo_rate_rad_s``,
  ``servo_deadband_rad``) then move the plate. The ball's sensed position
  (:func:`~snnctl.physics.plant.measure`: true position plus the plant's sensor noise) goes
  to the harness, whose resistive-screen model turns it into the voltages the firmware's ADC
  reads. A ball off the movement space is off the screen (touch = 0) and is put back after
  ``respawn_s`` (as the emulator does).
* Bytes the firmware sends reach the host a whole line at a time, when the line's ``\\n`` is
  complete on the wire (faults are decided per line); bytes the host writes go to the harness
  at once, paced there at the UART's byte time.

URL query options (all optional; an unknown name is an error naming the allowed ones):

* ``seed`` (0): the plant's random streams; the faults draw from ``[seed, 1]``.
* ``harness``: path of ``plate_hil`` (see above).
* ``trace=PATH``: when the port closes, write a JSON summary there (:meth:`HilSimulation.summary`:
  the firmware's counters, its stack peak, the last host lines, the last pulses, simulated and
  wall seconds), so that a run of ``snnctl`` in another process can be checked from outside.
* ``slice_ms`` (1.0), ``boot_ms`` (20: simulated when the port opens, so that the firmware has
  set up its UART before the host's first byte), ``respawn_s`` (1.0), ``record`` (1: keep
  the traces below; 0: not).
* Plant: any :class:`~snnctl.physics.params.PlantParams` field (pairs as ``x,y``), e.g.
  ``servo_tau_s=0.05&init_pos_m=0.05,-0.03``.
* True servo rig: ``servo_centre_us`` (1500,1500), ``servo_us_per_rad`` (636.62),
  ``servo_sign`` (1,-1), ``linkage_ratio`` (3.0): the defaults equal the firmware's header
  (:data:`RIG_DEFAULTS`).
* True screen (passed to the harness): ``screen_x_m``, ``screen_y_m``, ``screen_sign_x``,
  ``screen_sign_y``, ``offset_x_m``, ``offset_y_m``, ``layer_x_ohm``, ``layer_y_ohm``,
  ``lead_ohm``, ``drive_ohm``, ``pullup_ohm``, ``leak_ohm``, ``touch_ohm``, ``tau_us``
  (``plate_hil --help``).
* Faults, per line, as the emulator's: ``corrupt_to_plate``, ``drop_to_plate`` (host ->
  plate), ``corrupt_to_host``, ``drop_to_host`` (plate -> host); ``corrupt`` / ``drop`` set
  both directions. Corruptions cycle through :data:`CORRUPTIONS_TO_PLATE` /
  :data:`CORRUPTIONS_TO_HOST`.

Test hooks (what a hand does on a real rig; the measurement still goes through the firmware):
:meth:`Serial.place_ball` puts the ball at a position and holds it there at rest (a hand
holding it), :meth:`Serial.release_ball` lets go. ``Serial.hil`` is the
:class:`HilSimulation` (traces, the firmware's counters, screen faults).
"""

from __future__ import annotations

import os
import struct
import subprocess
import tempfile
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import serial

from snnctl import protocol as pr
from snnctl.common.io import atomic_write_json
from snnctl.hardware.emulator import corrupt_line as corrupt_to_host_line
from snnctl.physics.params import PlantParams
from snnctl.physics.plant import NoiseStreams, PlantState, initial_state, measure, plant_step

SCHEME = "hil"
"""The URL scheme of this handler."""
HARNESS_ENV = "SNNCTL_PLATE_HIL"
"""Environment variable naming the harness binary (when the URL has no ``harness``)."""
HARNESS_IN_TREE = Path("hil") / "build" / "plate_hil"
"""The harness's path inside a firmware tree (``make -C firmware/hil`` builds it there)."""
FIRMWARE_BUILD = "make -C firmware"
"""The command that builds the firmware ELFs (``firmware/build/*.elf``)."""
HARNESS_BUILD = "make -C firmware/hil"
"""The command that builds the harness."""
SERVO_CHANNELS = 2
"""Channel 0: D9/OC1A, the plate's x axis; 1: D10/OC1B, the y axis (the firmware's wiring)."""
FAULT_STREAM = 1
"""Second seed word of the fault generator (independent of the plant's noise)."""
MAX_BLOCKING_S = 60.0
"""A read without timeout (``timeout=None``) runs at most this long in simulated time."""
US_PER_S = 1e6
NEWLINE = 0x0A
AVR_RAM_START = 0x100
"""First RAM address of the ATmega328P (below it: registers and I/O)."""
DIAG_SYMBOL = "plate_diag"
"""The firmware's diagnostic counters (struct PlateDiag in snnctl_plate.ino)."""
DIAG_MAGIC = 0x44504E53
"""PLATE_DIAG_MAGIC ("SNPD")."""
DIAG_LAYOUT = 1
"""PLATE_DIAG_LAYOUT this handler decodes."""
DIAG_COUNTERS = ("lines_ok", "hellos", "cmds", "resends", "levels", "clamped",
                 "watchdog_trips", "pos_sent", "err_sent", "tx_dropped", "rx_overruns",
                 "rx_frame_errors", "readings", "frames", "rx_line_overruns")
DIAG_FIELDS = (("magic", "layout", "size") + tuple(f"discard_{r.value}" for r in pr.Reject)
               + DIAG_COUNTERS
               + ("rx_gap_max_ticks", "sensor_fault", "pulse_ticks_x", "pulse_ticks_y"))
"""The fields of PlateDiag, in order (discards in the order of :class:`~snnctl.protocol.Reject`,
which is the firmware's ``enum Discard``)."""
DIAG_FORMAT = "<IHH" + "I" * len(pr.Reject) + "I" * len(DIAG_COUNTERS) + "HHhh"
"""Little-endian layout of PlateDiag, layout 1 (the AVR packs structs without padding)."""
DIAG_BYTES = struct.calcsize(DIAG_FORMAT)

CORRUPTIONS_TO_PLATE = ("bad_checksum", "truncated", "no_dollar", "field_count")
"""Damage done to a host -> plate line, in turn (truncated: cut in the middle, '\\n' kept)."""
CORRUPTIONS_TO_HOST = (pr.Reject.BAD_CHECKSUM, pr.Reject.NO_DOLLAR, pr.Reject.TOO_LONG,
                       pr.Reject.NOT_INTEGER, pr.Reject.FIELD_COUNT, pr.Reject.UNKNOWN_TYPE)
"""Damage done to a plate -> host line, in turn (the emulator's): each is the reason the host's
parser reports."""

RIG_DEFAULTS: dict[str, tuple[float, float] | float] = {
    "servo_centre_us": (1500.0, 1500.0),
    "servo_us_per_rad": 636.62,
    "servo_sign": (1.0, -1.0),
    "linkage_ratio": 3.0,
}
"""The true servo rig of the simulation; by default the firmware's calibration
(plate_config.h: SERVO_*_CENTRE_US, SERVO_US_PER_RAD, SERVO_*_SIGN, LINKAGE_RATIO)."""
SCREEN_OPTIONS = ("screen_x_m", "screen_y_m", "screen_sign_x", "screen_sign_y", "offset_x_m",
                  "offset_y_m", "layer_x_ohm", "layer_y_ohm", "lead_ohm", "drive_ohm",
                  "pullup_ohm", "leak_ohm", "touch_ohm", "tau_us")
"""True screen options, passed to the harness as ``--screen-x-m`` etc."""
LINK_DEFAULTS: dict[str, float] = {"seed": 0, "slice_ms": 1.0, "boot_ms": 20.0,
                                   "respawn_s": 1.0, "record": 1,
                                   "corrupt_to_plate": 0.0, "drop_to_plate": 0.0,
                                   "corrupt_to_host": 0.0, "drop_to_host": 0.0}
"""The handler's own options and their defaults."""
FAULT_OPTIONS = ("corrupt_to_plate", "drop_to_plate", "corrupt_to_host", "drop_to_host")
PLANT_HIL_DEFAULTS: dict[str, Any] = {"delay_steps": 0, "pos_quant_m": 0.0}
"""Plant fields the HIL sets besides the slice (overridable from the URL)."""
DIRECTIONS = ("to_plate", "to_host")
TRACE_SETTLE_S = 0.025
"""Before the ``trace`` summary the simulation runs this long after the host's last byte, so
that a LEVEL just sent is in force (one 20 ms servo frame, and the pulse)."""
TRACE_HOST_LINES = 8
"""The host's last lines kept in the ``trace`` summary."""


class HilError(serial.SerialException):
    """The harness cannot be started or failed; the message says what and where (one line)."""


def _pair(name: str, text: str) -> tuple[float, float]:
    try:
        items = [float(v) for v in text.split(",")]
    except ValueError:
        raise HilError(f"hil:// option {name}={text!r} must be a number or a pair x,y") from None
    if len(items) == 1:
        items = items * 2
    if len(items) != 2 or not all(np.isfinite(items)):
        raise HilError(f"hil:// option {name}={text!r} must be a number or a pair x,y")
    return (items[0], items[1])


def _number(name: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise HilError(f"hil:// option {name}={text!r} must be a number") from None
    if not np.isfinite(v):
        raise HilError(f"hil:// option {name}={text!r} must be finite")
    return v


def _plant_value(name: str, text: str) -> Any:
    """A PlantParams field value from URL text (bool, int, pair or float by the default's
    type)."""
    default = getattr(PlantParams(), name)
    if isinstance(default, bool):
        if text not in ("true", "false", "1", "0"):
            raise HilError(f"hil:// option {name}={text!r} must be true or false")
        return text in ("true", "1")
    if isinstance(default, int):
        try:
            return int(text)
        except ValueError:
            raise HilError(f"hil:// option {name}={text!r} must be an integer") from None
    if isinstance(default, str):
        return text
    if isinstance(default, tuple) or default is None or "," in text:
        return _pair(name, text) if "," in text or isinstance(default, tuple) \
            else _number(name, text)
    return _number(name, text)


def find_harness(elf: Path, given: str | None = None) -> Path:
    """The harness binary for ``elf``: ``given`` (the URL's ``harness``), else
    ``$SNNCTL_PLATE_HIL``, else ``hil/build/plate_hil`` in the ELF's folder or the one above
    it (the first that exists; else the first candidate, for the error message)."""
    if given:
        return Path(given) if os.path.isabs(given) else Path.cwd() / given
    env = os.environ.get(HARNESS_ENV)
    if env:
        return Path(env)
    candidates = [elf.parent.parent / HARNESS_IN_TREE, elf.parent / HARNESS_IN_TREE]
    for path in candidates:
        if path.is_file():
            return path
    return candidates[0]


@dataclass
class HilOptions:
    """Everything a ``hil://`` URL says (see the module docstring)."""

    elf: Path
    harness: Path
    link: dict[str, float]
    plant: dict[str, Any]
    rig: dict[str, Any]
    screen: dict[str, float] = field(default_factory=dict)
    harness_given: bool = False
    """The harness was named by the URL or the environment (not found in the tree)."""
    trace: Path | None = None
    """Where :meth:`HilSimulation.summary` is written when the port closes (None: nowhere)."""

    @classmethod
    def from_url(cls, url: str) -> HilOptions:
        """Parse ``url``; :class:`HilError` names a bad option and what is allowed."""
        parts = urllib.parse.urlsplit(url)
        if parts.scheme.lower() != SCHEME:
            raise HilError(f"{url!r} is not a hil:// URL")
        raw_path = urllib.parse.unquote(parts.netloc + parts.path)
        if not raw_path:
            raise HilError(f"{url!r} names no firmware: use hil:///abs/path/firmware.elf or "
                           "hil://relative/path/firmware.elf")
        elf = Path(raw_path) if os.path.isabs(raw_path) else Path.cwd() / raw_path
        link = dict(LINK_DEFAULTS)
        plant: dict[str, Any] = dict(PLANT_HIL_DEFAULTS)
        rig: dict[str, Any] = dict(RIG_DEFAULTS)
        screen: dict[str, float] = {}
        harness: str | None = None
        trace: Path | None = None
        plant_fields = set(PlantParams.field_names())
        for name, value in urllib.parse.parse_qsl(parts.query, keep_blank_values=True):
            if name == "harness":
                harness = value
            elif name == "trace":
                trace = Path(value) if os.path.isabs(value) else Path.cwd() / value
            elif name in ("corrupt", "drop"):
                v = _number(name, value)
                link[f"{name}_to_plate"] = link[f"{name}_to_host"] = v
            elif name in link:
                link[name] = _number(name, value)
            elif name in rig:
                rig[name] = _pair(name, value) if isinstance(RIG_DEFAULTS[name], tuple) \
                    else _number(name, value)
            elif name in SCREEN_OPTIONS:
                screen[name] = _number(name, value)
            elif name in plant_fields:
                plant[name] = _plant_value(name, value)
            else:
                allowed = sorted(set(link) | {"harness", "trace", "corrupt", "drop"} | set(rig)
                                 | set(SCREEN_OPTIONS) | plant_fields)
                raise HilError(f"hil:// option {name!r} is unknown; allowed: "
                               f"{', '.join(allowed)}")
        cls._check(link, rig)
        given = bool(harness) or bool(os.environ.get(HARNESS_ENV))
        return cls(elf=elf, harness=find_harness(elf, harness), link=link, plant=plant,
                   rig=rig, screen=screen, harness_given=given, trace=trace)

    @staticmethod
    def _check(link: dict[str, float], rig: dict[str, Any]) -> None:
        if not float(link["seed"]).is_integer() or link["seed"] < 0:
            raise HilError(f"hil:// option seed={link['seed']!r} must be an integer >= 0")
        if link["record"] not in (0, 1):
            raise HilError(f"hil:// option record={link['record']!r} must be 0 or 1")
        for name in FAULT_OPTIONS:
            if not 0.0 <= link[name] < 1.0:
                raise HilError(f"hil:// option {name}={link[name]!r} must be in [0, 1)")
        for direction in DIRECTIONS:
            if link[f"corrupt_{direction}"] + link[f"drop_{direction}"] >= 1.0:
                raise HilError(f"hil:// options corrupt_{direction} + drop_{direction} must "
                               "be < 1")
        for name in ("slice_ms", "respawn_s"):
            if link[name] <= 0:
                raise HilError(f"hil:// option {name}={link[name]!r} must be > 0")
        if link["boot_ms"] < 0:
            raise HilError(f"hil:// option boot_ms={link['boot_ms']!r} must be >= 0")
        for name in ("servo_us_per_rad", "linkage_ratio"):
            if rig[name] <= 0:
                raise HilError(f"hil:// option {name}={rig[name]!r} must be > 0")
        if not all(s in (-1.0, 1.0) for s in rig["servo_sign"]):
            raise HilError(f"hil:// option servo_sign={rig['servo_sign']!r}: each must be 1 "
                           "or -1")


def corrupt_to_plate_line(line: bytes, kind: str) -> bytes:
    """A damaged copy of a valid host -> plate ``line`` that the firmware must discard:
    ``kind`` one of :data:`CORRUPTIONS_TO_PLATE`."""
    text = line.rstrip(b"\n")
    star = text.rfind(b"*")
    body = text[1:star]
    if kind == "bad_checksum":
        good = text[star + 1:]
        bad = b"00" if good != b"00" else b"11"
        return b"$" + body + b"*" + bad + b"\n"
    if kind == "truncated":
        return text[:max(1, len(text) // 2)] + b"\n"
    if kind == "no_dollar":
        return text[1:] + b"\n"
    if kind == "field_count":
        fields = body.split(b",")
        return pr.frame(b",".join(fields[:-1] if len(fields) > 1 else fields + [b"0"]))
    raise ValueError(f"kind={kind!r} cannot be injected; allowed: {CORRUPTIONS_TO_PLATE}")


class HilSimulation:
    """The co-simulation behind one ``hil://`` port: harness subprocess + plant + faults.

    Not thread-safe. ``rx`` holds the bytes for the host; :meth:`write` takes the host's
    bytes; :meth:`run_until` / :meth:`run_for` advance time. Traces (``record=1``): ``lines``
    (cycle, line) as sent by the firmware (before faults), ``pulses`` (channel, rise cycle,
    width cycles), ``host_lines`` (cycle, line) as written by the host (before faults),
    ``trajectory`` (cycle, true x m, y m, plate tilt x rad, y rad, on the plate 0/1) per slice.
    """

    def __init__(self, options: HilOptions):
        self.options = options
        self._check_files(options)
        link = options.link
        self.record = bool(link["record"])
        seed = int(link["seed"])
        self.rng = np.random.default_rng(seed)
        self.fault_rng = np.random.default_rng([seed, FAULT_STREAM])
        self.cycle = 0
        self.pulse_us: list[float | None] = [None] * SERVO_CHANNELS
        self.rx = bytearray()
        self._from_plate = bytearray()
        self.to_plate = bytearray()
        """Host bytes held back until their line is complete (host -> plate faults on)."""
        self.rx_pending = 0
        self.rx_overruns = 0
        self.lines: list[tuple[int, bytes]] = []
        self.host_lines: list[tuple[int, bytes]] = []
        self.pulses: list[tuple[int, int, int]] = []
        self.trajectory: list[tuple[int, float, float, float, float, int]] = []
        self.injected: dict[str, int] = {}
        self._corrupt_index = dict.fromkeys(DIRECTIONS, 0)
        self.screen_ball: tuple[float, float, int] | None = None
        """Tests: (x_m, y_m, touch) handed to the screen instead of the plant's ball."""
        self.held: tuple[float, float] | None = None
        """Where a hand holds the ball at rest (None: the ball rolls)."""
        self._t_open = time.perf_counter()
        self._proc, self._stdin, self._stdout, self._stderr = self._start(options)
        self.f_cpu = self._ready()
        self.slice_s = link["slice_ms"] / 1e3
        self.slice_cycles = max(1, int(round(self.slice_s * self.f_cpu)))
        self.slice_end = self.slice_cycles
        try:
            self.params = PlantParams.from_kwargs({**options.plant,
                                                   "control_period_s": self.slice_s,
                                                   "physics_dt_s": self.slice_s})
        except ValueError as err:
            self._stop()
            raise HilError(f"hil:// plant options: {err}") from err
        self.noise = NoiseStreams(self.params, [self.rng])
        self.state: PlantState = initial_state(self.params, self.rng, 1)
        self.meas_m = np.array(self.state.pos_m[0])
        self.off_plate_s = 0.0
        self._send_ball()
        boot = int(round(link["boot_ms"] / 1e3 * self.f_cpu))
        self.run_until(lambda: False, boot)

    # --- start-up ----------------------------------------------------------------------
    @staticmethod
    def _check_files(options: HilOptions) -> None:
        if not options.elf.is_file():
            raise HilError(f"hil://: firmware ELF {str(options.elf)!r} does not exist (build "
                           f"it with `{FIRMWARE_BUILD}`)")
        if not options.harness.is_file():
            where = ("" if options.harness_given else
                     " (looked next to the ELF's firmware tree)")
            raise HilError(f"hil://: HIL harness {str(options.harness)!r} does not exist"
                           f"{where}; build it with `{HARNESS_BUILD}`, or name it with "
                           f"?harness=PATH or ${HARNESS_ENV}")

    @staticmethod
    def _start(options: HilOptions) -> tuple[subprocess.Popen, IO[str], IO[str], IO[bytes]]:
        args = [str(options.harness)]
        for name, value in options.screen.items():
            args += ["--" + name.replace("_", "-"), repr(float(value))]
        args.append(str(options.elf))
        stderr = tempfile.TemporaryFile()
        try:
            proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=stderr, text=True)
        except OSError as err:
            stderr.close()
            raise HilError(f"hil://: cannot start the HIL harness {str(options.harness)!r}: "
                           f"{err} (rebuild it with `{HARNESS_BUILD}`)") from err
        if proc.stdin is None or proc.stdout is None:
            raise HilError("hil://: the harness's pipes did not open")
        return proc, proc.stdin, proc.stdout, stderr

    def _ready(self) -> float:
        """Read the harness's READY line; returns its CPU clock (Hz)."""
        ready = self._stdout.readline()
        if not ready.startswith("READY"):
            message = self._harness_error(ready)
            self._stop()
            raise HilError(f"hil://: the harness did not start: {message}")
        fields = dict(item.split("=", 1) for item in ready.split()[1:] if "=" in item)
        return float(fields.get("f_cpu", 0)) or 16e6

    # --- harness I/O -----------------------------------------------------------------
    def _harness_error(self, line: str) -> str:
        self._stderr.seek(0)
        err = " ".join(self._stderr.read().decode("utf-8", "replace").split())
        code = self._proc.poll()
        return "; ".join(x for x in (line.strip(), err,
                                     f"exit status {code}" if code is not None else "") if x)

    def _command(self, text: str) -> None:
        try:
            self._stdin.write(text + "\n")
        except (BrokenPipeError, OSError, ValueError) as err:
            raise HilError(f"hil://: the harness is gone: {self._harness_error('')}") from err

    def _ask(self, text: str) -> str:
        """Send a command and read its one-line answer."""
        self._command(text)
        try:
            self._stdin.flush()
        except (BrokenPipeError, OSError, ValueError) as err:
            raise HilError(f"hil://: the harness is gone: {self._harness_error('')}") from err
        return self._stdout.readline()

    def _send_ball(self) -> None:
        if self.screen_ball is not None:
            x, y, touch = self.screen_ball
        else:
            touch = 0 if self.state.failed[0] else 1
            x, y = (float(v) for v in self.meas_m)
        self._command(f"BALL {float(x)!r} {float(y)!r} {int(touch)}")

    def _run(self, until: int, stop_on_newline: bool) -> None:
        """One RUN of the harness to cycle ``until`` (or the next complete line)."""
        line = self._ask(f"RUN {int(until)} {1 if stop_on_newline else 0}")
        while True:
            if not line:
                raise HilError(f"hil://: the harness ended: {self._harness_error('')}")
            kind = line[0]
            if kind == "T":
                _, cyc, hh = line.split()
                self._plate_byte(int(cyc), int(hh, 16))
            elif kind == "P":
                _, ch, rise, width = line.split()
                c, w = int(ch), int(width)
                self.pulse_us[c] = w * US_PER_S / self.f_cpu
                if self.record:
                    self.pulses.append((c, int(rise), w))
            elif line.startswith("END"):
                _, cyc, reason, pending, overruns = line.split()
                self.cycle = int(cyc)
                self.rx_pending = int(pending)
                self.rx_overruns = int(overruns)
                if reason in ("crashed", "done"):
                    raise HilError(f"hil://: the firmware stopped ({reason}) at cycle {cyc}")
                return
            else:
                raise HilError(f"hil://: unexpected harness output {line.strip()!r} "
                               f"({self._harness_error('')})")
            line = self._stdout.readline()

    def _plate_byte(self, cycle: int, byte: int) -> None:
        self._from_plate.append(byte)
        if byte != NEWLINE:
            return
        line = bytes(self._from_plate)
        self._from_plate.clear()
        if self.record:
            self.lines.append((cycle, line))
        self.rx += self._fault(line, "to_host")

    def _after_run(self) -> None:
        while self.cycle >= self.slice_end:
            self._step_plant()
            self.slice_end += self.slice_cycles

    # --- plant -------------------------------------------------------------------------
    def servo_tilt_rad(self) -> np.ndarray:
        """(2,) plate tilt the servos were last commanded, rad (true rig; 0 before any
        pulse)."""
        rig = self.options.rig
        gain = rig["servo_us_per_rad"] * rig["linkage_ratio"]
        tilt = np.zeros(2)
        for k in range(SERVO_CHANNELS):
            us = self.pulse_us[k]
            if us is not None:
                tilt[k] = rig["servo_sign"][k] * (us - rig["servo_centre_us"][k]) / gain
        return tilt

    def _hold(self) -> None:
        """The ball where the hand holds it, at rest, on the plate."""
        if self.held is None:
            return
        self.state = self.state._replace(pos_m=np.array([self.held], dtype=np.float64),
                                         vel_m_s=np.zeros((1, 2)),
                                         failed=np.zeros(1, dtype=bool))
        self.off_plate_s = 0.0

    def _step_plant(self) -> None:
        cmd = self.servo_tilt_rad()
        noise = self.noise.next()
        self.state = plant_step(self.state, cmd[None], self.params, noise)
        self._hold()
        self.meas_m = measure(self.state, self.params, noise)[0]
        if self.state.failed[0]:
            self.off_plate_s += self.slice_s
            if self.off_plate_s >= self.options.link["respawn_s"]:
                self.state = initial_state(self.params, self.rng, 1)
                self.meas_m = np.array(self.state.pos_m[0])
                self.off_plate_s = 0.0
        if self.record:
            p, t = self.state.pos_m[0], self.state.tilt_rad[0]
            self.trajectory.append((self.cycle, float(p[0]), float(p[1]), float(t[0]),
                                    float(t[1]), int(not self.state.failed[0])))
        self._send_ball()

    def place_ball(self, x_m: float, y_m: float, hold: bool = True) -> None:
        """Put the ball at (``x_m``, ``y_m``) (plate axes, m from the centre) at rest; with
        ``hold`` keep holding it there (a hand on it) until :meth:`release_ball`."""
        for name, v in (("x_m", x_m), ("y_m", y_m)):
            if not np.isfinite(v) or abs(v) >= self.params.half_width_m:
                raise ValueError(f"{name}={v!r} must be on the plate: |{name}| < "
                                 f"half_width_m={self.params.half_width_m}")
        self.held = (float(x_m), float(y_m))
        self._hold()
        self.meas_m = np.array(self.held)
        if not hold:
            self.held = None
        self._send_ball()

    def release_ball(self) -> None:
        """Let go of the ball (it rolls from where it was held, at rest)."""
        self.held = None

    def set_screen_ball(self, ball: tuple[float, float, int] | None) -> None:
        """Tests of the screen alone: the screen sees a ball (x_m, y_m, touch) from now on
        instead of the plant's (None: the plant's again)."""
        self.screen_ball = ball
        self._send_ball()

    # --- faults ---------------------------------------------------------------------------
    def _fault(self, line: bytes, direction: str) -> bytes:
        link = self.options.link
        drop, corrupt = link[f"drop_{direction}"], link[f"corrupt_{direction}"]
        if drop == 0 and corrupt == 0:
            return line
        u = self.fault_rng.random()          # one draw per line: the draws stay line-aligned
        if u < drop:
            self._count(f"{direction}:drop")
            return b""
        if u < drop + corrupt:
            k = self._corrupt_index[direction]
            self._corrupt_index[direction] += 1
            if direction == "to_plate":
                kind = CORRUPTIONS_TO_PLATE[k % len(CORRUPTIONS_TO_PLATE)]
                self._count(f"{direction}:{kind}")
                return corrupt_to_plate_line(line, kind)
            reason = CORRUPTIONS_TO_HOST[k % len(CORRUPTIONS_TO_HOST)]
            self._count(f"{direction}:{reason.value}")
            return corrupt_to_host_line(line, reason)
        return line

    def _count(self, key: str) -> None:
        self.injected[key] = self.injected.get(key, 0) + 1

    # --- the port's operations -----------------------------------------------------------
    def write(self, data: bytes) -> None:
        """Host -> plate bytes: complete lines (through the faults) go to the harness at once;
        a trailing partial line goes at once too when no host -> plate faults are set, else
        it waits for its '\\n'."""
        self.to_plate += data
        faults = self.options.link["drop_to_plate"] or self.options.link["corrupt_to_plate"]
        out = bytearray()
        while True:
            nl = self.to_plate.find(b"\n")
            if nl < 0:
                break
            line = bytes(self.to_plate[:nl + 1])
            del self.to_plate[:nl + 1]
            if self.record:
                self.host_lines.append((self.cycle, line))
            out += self._fault(line, "to_plate")
        if not faults and self.to_plate:
            out += self.to_plate
            self.to_plate.clear()
        if out:
            self._command("SEND " + bytes(out).hex())

    def run_until(self, done: Callable[[], bool], limit_cycle: int) -> bool:
        """Advance until ``done()`` (checked after every stop) or ``limit_cycle``; returns
        ``done()``."""
        while not done():
            if self.cycle >= limit_cycle:
                return False
            self._run(min(limit_cycle, self.slice_end), stop_on_newline=True)
            self._after_run()
        return True

    def run_for(self, seconds: float) -> None:
        """Advance ``seconds`` of simulated time."""
        limit = self.cycle + int(round(max(0.0, seconds) * self.f_cpu))
        self.run_until(lambda: False, limit)

    def deliver_output(self) -> None:
        """Run until every byte the host wrote is on the wire to the firmware."""
        self._run(self.cycle, stop_on_newline=False)   # runs nothing: learn what is pending
        while self.rx_pending:
            self._run(min(self.cycle + self.slice_cycles, self.slice_end),
                      stop_on_newline=False)
            self._after_run()

    @property
    def sim_s(self) -> float:
        """Simulated seconds since reset."""
        return self.cycle / self.f_cpu

    def diag(self) -> dict[str, int]:
        """The firmware's counters (``plate_diag``), decoded (:data:`DIAG_FIELDS`)."""
        line = self._ask(f"PEEK {DIAG_SYMBOL} {DIAG_BYTES}").split()
        if not line or line[0] != "MEM":
            raise HilError(f"hil://: PEEK failed: {' '.join(line)} {self._harness_error('')}")
        values = dict(zip(DIAG_FIELDS, struct.unpack(DIAG_FORMAT, bytes.fromhex(line[3]))))
        if values["magic"] != DIAG_MAGIC or values["layout"] != DIAG_LAYOUT \
                or values["size"] != DIAG_BYTES:
            raise HilError(f"hil://: {DIAG_SYMBOL} has magic {values['magic']:#x} layout "
                           f"{values['layout']} size {values['size']}; this handler reads "
                           f"magic {DIAG_MAGIC:#x} layout {DIAG_LAYOUT} size {DIAG_BYTES}")
        return values

    def stack_peak_bytes(self) -> tuple[int, int]:
        """(the most stack the firmware has used since reset, bytes; its static RAM (.data +
        .bss), bytes), measured by the harness's painted RAM."""
        line = self._ask("STACK").split()
        if len(line) != 4 or line[0] != "STACK":
            raise HilError(f"hil://: STACK failed: {' '.join(line)} "
                           f"{self._harness_error('')}")
        peak, bss_end = int(line[1]), int(line[2])
        return peak, bss_end - AVR_RAM_START

    def fault(self, name: str, on: bool) -> None:
        """Screen fault in the harness: ``x_open`` or ``y_open``."""
        self._command(f"FAULT {name} {1 if on else 0}")

    def summary(self) -> dict[str, Any]:
        """What the ``trace`` option writes: the firmware's counters (``diag``), its stack peak
        and static RAM (bytes), the host's last lines (cycle, text) as the firmware received
        them (before faults), the last pulse of each servo (us), the faults injected, the
        simulated seconds and the wall seconds since the port opened."""
        peak, static = self.stack_peak_bytes()
        return {"diag": self.diag(), "stack_peak_bytes": peak, "static_ram_bytes": static,
                "host_lines": [(c, line.decode("ascii", "replace"))
                               for c, line in self.host_lines[-TRACE_HOST_LINES:]],
                "last_pulse_us": list(self.pulse_us), "injected": dict(self.injected),
                "sim_s": self.sim_s, "wall_s": time.perf_counter() - self._t_open}

    def _write_trace(self) -> None:
        path = self.options.trace
        if path is None or self._proc.poll() is not None:
            return
        try:
            self.deliver_output()
            self.run_for(TRACE_SETTLE_S)       # a LEVEL just sent is in force
            atomic_write_json(path, self.summary())
        except (HilError, OSError) as err:
            raise HilError(f"hil://: the trace {str(path)!r} could not be written: {err}") \
                from err

    def close(self) -> None:
        """Write the ``trace`` summary (if asked), stop the harness (idempotent)."""
        try:
            self._write_trace()
        finally:
            self._stop()

    def _stop(self) -> None:
        if self._proc.poll() is None:
            try:
                self._command("QUIT")
                self._stdin.close()
            except (HilError, OSError, ValueError):
                pass
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for stream in (self._stdout, self._stderr):
            try:
                stream.close()
            except (OSError, ValueError):
                pass


class Serial(serial.SerialBase):
    """A pyserial port whose other end is the simulated plate (see the module docstring).

    What the host uses: ``read``, ``write``, ``in_waiting``, ``timeout``,
    ``reset_input_buffer``, ``out_waiting``, ``flush``, ``close``; and :meth:`clock` /
    :meth:`sleep`, the simulated time. ``hil`` is the :class:`HilSimulation`.
    """

    hil: HilSimulation | None = None

    def open(self) -> None:
        if self.port is None:
            raise serial.SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise serial.SerialException("Port is already open.")
        self.hil = HilSimulation(HilOptions.from_url(str(self.port)))
        self.is_open = True

    def from_url(self, url: str) -> str:
        return url

    def _reconfigure_port(self, *args: Any, **kwargs: Any) -> None:
        """The baud rate and the rest: the firmware sets its own UART."""

    def close(self) -> None:
        if self.hil is not None:
            self.hil.close()
            self.hil = None
        self.is_open = False

    def _sim(self) -> HilSimulation:
        if not self.is_open or self.hil is None:
            raise serial.PortNotOpenError()
        return self.hil

    # --- simulated time ----------------------------------------------------------------
    def clock(self) -> float:
        """Simulated seconds since the firmware's reset (the host's monotonic clock)."""
        return self._sim().sim_s

    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` of simulated time pass."""
        self._sim().run_for(seconds)

    # --- the test hooks (a hand on the ball) --------------------------------------------
    def place_ball(self, x_m: float, y_m: float, hold: bool = True) -> None:
        """Put the ball at (``x_m``, ``y_m``), at rest, and (``hold``) keep it there."""
        self._sim().place_ball(x_m, y_m, hold)

    def release_ball(self) -> None:
        """Let go of the ball."""
        self._sim().release_ball()

    # --- pyserial ------------------------------------------------------------------------
    @property
    def in_waiting(self) -> int:
        return len(self._sim().rx)

    @property
    def out_waiting(self) -> int:
        """Runs the simulation until the bytes written are on the wire, then 0 (the host polls
        this after LEVEL; a co-simulated wire only drains while time runs)."""
        self._sim().deliver_output()
        return 0

    def flush(self) -> None:
        self._sim().deliver_output()

    def read(self, size: int = 1) -> bytes:
        sim = self._sim()
        if size > 0 and len(sim.rx) < size and self.timeout != 0:
            budget_s = MAX_BLOCKING_S if self.timeout is None else float(self.timeout)
            limit = sim.cycle + max(1, int(round(budget_s * sim.f_cpu)))
            sim.run_until(lambda: len(sim.rx) >= size, limit)
        data = bytes(sim.rx[:size])
        del sim.rx[:size]
        return data

    def write(self, data: Any) -> int:
        sim = self._sim()
        data = bytes(data)
        sim.write(data)
        return len(data)

    def reset_input_buffer(self) -> None:
        self._sim().rx.clear()

    def reset_output_buffer(self) -> None:
        self._sim().to_plate.clear()

    # Modem lines: a USB serial adapter's; nothing to do in the simulation.
    def _update_break_state(self) -> None:
        """No break condition in the simulation."""

    def _update_rts_state(self) -> None:
        """No RTS line in the simulation."""

    def _update_dtr_state(self) -> None:
        """No DTR line in the simulation (a real Uno resets on DTR; this one does not)."""

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
