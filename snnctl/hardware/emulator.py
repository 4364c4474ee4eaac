"""Plate emulator: a pseudo-terminal that behaves as a ball-on-plate speaking protocol v1.

Run ``snnctl-emulator [flags]`` or ``python -m snnctl.hardware.emulator [flags]``. It creates
a pseudo-terminal, prints the path of its slave end as the first line on stdout (open it as
``serial.url=/dev/pts/N``) and runs the simulator's physics
(:func:`snnctl.physics.plant.plant_step`) with its *own* :class:`~snnctl.envs.PlantParams`,
which may differ from the host's (a reality gap: ``--delay-steps 2 --friction-scale 2
--noise-scale 3``, or any field with ``--plant name=value``).

Timing (``--mode``):

* ``lockstep``: each CMD advances one control period and is answered by one POS whose ack
  is that CMD's seq. A CMD repeating the last applied seq (the host's resend, protocol
  revision 1.1) has its tilts applied again and is answered with a POS of the same ack and
  the same reading (the plate's clock has not moved) without advancing, however often it
  comes. HELLO is answered with HELLO, LEVEL is not answered.
* ``realtime``: the plate advances every control period of wall time and streams one POS
  per period carrying the ack of the last CMD received.

Watchdog: no CMD for ``--watchdog-s`` (0.5 s) of wall time and the plate goes level.

Fault injection (each a flag; random draws come from ``--seed``): ``--corrupt-rate`` and
``--drop-rate`` per outgoing line (corruptions cycle through the parser's reject reasons and
are logged with the reason the host must count), ``--burst-len N`` (a fault, once drawn,
repeats for N consecutive lines: the same kind, the same reason; the rates are those of a
burst starting), ``--fault-max-consecutive`` (at most this many faulted lines in a row, 0:
no limit, the default — faults are independent draws), ``--fault-at FIRST:COUNT[:KIND]`` (a
deterministic schedule: the lines FIRST .. FIRST+COUNT-1 the plate sends are dropped, or
corrupted for reason KIND; repeatable, so that bursts can be chained back to back),
``--latency-s`` + ``--jitter-s`` (extra delay before each line), ``--stall-after N
--stall-s S`` (after N POS frames nothing passes for S s), ``--disconnect-after N`` (after N
POS frames the emulator closes the terminal and exits), ``--touch-loss-after N
--touch-loss-frames M`` (POS frames N..N+M-1 report touch = 0).

``--log PATH`` appends one JSON object per line (JSON Lines, flushed per event so that the
log survives a kill) for every line received (``cmd`` with the raw wire tilt, ``level``,
``hello``, ``bad_input``), every POS sent (``pos`` with the true position) and every injected
fault (``fault``), plus ``watchdog``, ``respawn``, ``start`` and ``exit`` events.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from snnctl import protocol as pr
from snnctl.physics.params import PlantParams
from snnctl.physics.plant import NoiseStreams, initial_state, measure, plant_step

MODES = ("lockstep", "realtime")
WATCHDOG_S = 0.5
"""Spec: a plate that receives no CMD for 0.5 s goes level."""
FIRMWARE_ID = "snnctl-emulator"
CORRUPTIONS = (pr.Reject.BAD_CHECKSUM, pr.Reject.NO_DOLLAR, pr.Reject.TOO_LONG,
               pr.Reject.NOT_INTEGER, pr.Reject.FIELD_COUNT, pr.Reject.UNKNOWN_TYPE)
"""Kinds of corruption injected, in turn; each is the reason the host's parser reports."""
READ_CHUNK_BYTES = 4096
IDLE_POLL_S = 0.05
"""Longest sleep of the I/O loop when nothing is due (bounds the reaction to signals)."""
STOP_GRACE_S = 0.05
"""After a stop signal, how long to wait for lines still in the pty (e.g. the host's LEVEL)."""
FAULT_STREAM = 1
"""Second seed word of the fault-injection generator (independent of the plant's noise, so
that faults do not change the ball's trajectory)."""
EXIT_DISCONNECT = 3
"""Exit status after ``--disconnect-after``."""
SCHEDULE_DROP = "drop"
"""The kind of a scheduled fault that drops its lines (``EmulatorConfig.fault_schedule``)."""
SCHEDULE_KINDS = (SCHEDULE_DROP,) + tuple(r.value for r in CORRUPTIONS)
"""The kinds of a scheduled fault."""


def _schedule(entries: object) -> tuple[tuple[int, int, str], ...]:
    """``entries`` as a checked fault schedule (:attr:`EmulatorConfig.fault_schedule`);
    ``ValueError`` naming a bad entry."""
    out = []
    try:
        items = list(entries)  # type: ignore[call-overload]
    except TypeError:
        raise ValueError(f"fault_schedule={entries!r} must be a sequence of (first, count, "
                         "kind)") from None
    for entry in items:
        try:
            first, count, kind = entry
        except (TypeError, ValueError):
            raise ValueError(f"fault_schedule entry {entry!r} must be (first, count, kind)") \
                from None
        if isinstance(first, bool) or not isinstance(first, int) or first < 0 \
                or isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"fault_schedule entry {entry!r}: first must be an integer >= 0 "
                             "and count an integer >= 1")
        if kind not in SCHEDULE_KINDS:
            raise ValueError(f"fault_schedule entry {entry!r}: kind {kind!r} is unknown; "
                             f"allowed: {SCHEDULE_KINDS}")
        out.append((first, count, str(kind)))
    return tuple(out)


@dataclass(frozen=True)
class EmulatorConfig:
    """Everything the emulator does besides the plant (which is a :class:`PlantParams`)."""

    mode: str = "lockstep"
    """"lockstep" (one POS per CMD) or "realtime" (POS streamed every control period)."""
    seed: int = 0
    """Seed of the plant's random streams and (as a separate stream) of the faults."""
    watchdog_s: float = WATCHDOG_S
    """No CMD for this long (wall time): the plate goes level."""
    respawn_s: float = 1.0
    """Plate time after the ball left the plate until it is put back (an operator)."""
    firmware_id: str = FIRMWARE_ID
    """Name in the HELLO answer."""
    corrupt_rate: float = 0.0
    """Probability that an outgoing line is corrupted (kinds in turn: :data:`CORRUPTIONS`)."""
    drop_rate: float = 0.0
    """Probability that an outgoing line is dropped."""
    burst_len: int = 1
    """A fault, once drawn, applies to this many consecutive lines (same kind and reason);
    ``corrupt_rate`` / ``drop_rate`` are the probabilities that a burst starts on a line."""
    fault_max_consecutive: int = 0
    """At most this many faulted (dropped or corrupted) lines in a row (0: no limit); a burst
    starts only if it fits."""
    latency_s: float = 0.0
    """Extra delay before each outgoing line."""
    jitter_s: float = 0.0
    """Plus a uniform random delay in [0, jitter_s]."""
    stall_after: int = -1
    """POS frames after which the link stalls (-1: never)."""
    stall_s: float = 0.0
    """Length of the stall (wall time): nothing is answered, CMDs are ignored."""
    disconnect_after: int = -1
    """POS frames after which the emulator disconnects (-1: never)."""
    touch_loss_after: int = -1
    """First POS frame reporting touch = 0 (-1: never)."""
    touch_loss_frames: int = 0
    """Number of POS frames reporting touch = 0."""
    fault_schedule: tuple[tuple[int, int, str], ...] = ()
    """Deterministic faults, each ``(first, count, kind)``: the outgoing lines ``first`` ..
    ``first + count - 1`` (counting every line the plate produces from 0: HELLO answers,
    POS, answers to resends) are dropped (``kind`` :data:`SCHEDULE_DROP`) or corrupted for
    that :data:`CORRUPTIONS` reason, whatever the random draws say (which are still drawn,
    so the random faults elsewhere stay the same)."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode={self.mode!r} is unknown; allowed: {MODES}")
        for f in ("corrupt_rate", "drop_rate"):
            v = getattr(self, f)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"{f}={v!r} must be in [0, 1)")
        if self.corrupt_rate + self.drop_rate >= 1.0:
            raise ValueError("corrupt_rate + drop_rate must be < 1")
        for f in ("watchdog_s", "respawn_s"):
            if getattr(self, f) <= 0:
                raise ValueError(f"{f}={getattr(self, f)!r} must be > 0")
        for f in ("latency_s", "jitter_s", "stall_s"):
            if getattr(self, f) < 0:
                raise ValueError(f"{f}={getattr(self, f)!r} must be >= 0")
        if not isinstance(self.burst_len, int) or self.burst_len < 1:
            raise ValueError(f"burst_len={self.burst_len!r} must be an integer >= 1")
        if self.fault_max_consecutive < 0:
            raise ValueError(f"fault_max_consecutive={self.fault_max_consecutive!r} must "
                             "be >= 0 (0: no limit)")
        if 0 < self.fault_max_consecutive < self.burst_len:
            raise ValueError(f"burst_len={self.burst_len!r} exceeds fault_max_consecutive="
                             f"{self.fault_max_consecutive!r}: no burst could happen")
        if self.touch_loss_frames < 0:
            raise ValueError(f"touch_loss_frames={self.touch_loss_frames!r} must be >= 0")
        object.__setattr__(self, "fault_schedule", _schedule(self.fault_schedule))
        pr._check_text("firmware_id", self.firmware_id)


def corrupt_line(line: bytes, kind: pr.Reject) -> bytes:
    """A damaged copy of a valid ``line`` that the parser rejects for exactly ``kind``."""
    text = line.rstrip(b"\n")
    body = text[1:text.rfind(b"*")]
    fields = body.split(b",")
    if kind is pr.Reject.BAD_CHECKSUM:
        # Change one digit of the body, keep the old checksum.
        idx = max(i for i, b in enumerate(body) if 48 <= b <= 57)
        digit = bytes([48 + (body[idx] - 48 + 1) % 10])
        return b"$" + body[:idx] + digit + body[idx + 1:] + text[text.rfind(b"*"):] + b"\n"
    if kind is pr.Reject.NO_DOLLAR:
        return text[1:] + b"\n"
    if kind is pr.Reject.TOO_LONG:
        fields[-1] = b"0" * pr.MAX_LINE_BYTES + fields[-1]
        return pr.frame(b",".join(fields))
    if kind is pr.Reject.NOT_INTEGER:
        fields[-1] = b"x" + fields[-1]
        return pr.frame(b",".join(fields))
    if kind is pr.Reject.FIELD_COUNT:
        return pr.frame(b",".join(fields[:-1]))
    if kind is pr.Reject.UNKNOWN_TYPE:
        return pr.frame(b"Q" + body)
    raise ValueError(f"kind={kind!r} cannot be injected; allowed: {CORRUPTIONS}")


class PlateEmulator:
    """The emulated plate without I/O: lines in, timed lines out.

    :meth:`receive` takes received bytes and returns the lines to send, each with the delay
    (s) before it may leave; :meth:`tick` advances the real-time mode. ``log`` is called with
    one dict per event.
    """

    def __init__(self, plant: PlantParams, config: EmulatorConfig,
                 log: Callable[[dict[str, Any]], None] | None = None):
        self.plant = plant
        self.config = config
        self._log = log or (lambda event: None)
        self._rng = np.random.default_rng(config.seed)
        self._fault_rng = np.random.default_rng([config.seed, FAULT_STREAM])
        self.noise = NoiseStreams(plant, [self._rng])
        self.state = initial_state(plant, self._rng, 1)
        self.meas_m = measure(self.state, plant, self.noise.next())
        self.splitter = pr.LineSplitter()
        self.stats = pr.LinkStats()
        self.cmd_rad = np.zeros((1, 2))
        self.ack = pr.ACK_NONE
        self.last_reply: bytes | None = None
        self.frames = 0
        self.consecutive_faults = 0
        self.burst_left = 0
        """Lines still to fault in the current burst."""
        self.burst_fault: pr.Reject | None = None
        """The current burst's corruption reason (None: a burst of drops)."""
        self.corruption_index = 0
        self.lines_out = 0
        """Lines the plate has produced so far (the line index of
        :attr:`EmulatorConfig.fault_schedule`)."""
        self.injected: dict[str, int] = {"drop": 0, **{k.value: 0 for k in CORRUPTIONS}}
        self.last_cmd_wall: float | None = None
        """Wall time (s) of the last CMD obeyed (None: none yet; the watchdog waits)."""
        self.watchdog_fired = False
        self.off_plate_s = 0.0
        self.clock_s = 0.0
        """The plate's clock: runs on whatever the ball does (the physics freezes a failed
        plate's time)."""
        self.stall_until = -1.0
        self.disconnect = False

    # --- physics ---------------------------------------------------------------------
    def _advance(self) -> None:
        noise = self.noise.next()
        self.state = plant_step(self.state, self.cmd_rad, self.plant, noise)
        self.meas_m = measure(self.state, self.plant, noise)
        self.clock_s += self.plant.control_period_s
        if self.state.failed[0]:
            self.off_plate_s += self.plant.control_period_s
            if self.off_plate_s >= self.config.respawn_s:
                self.state = initial_state(self.plant, self._rng, 1)
                self.off_plate_s = 0.0
                self._log({"ev": "respawn", "pos_m": self.state.pos_m[0].tolist()})

    def _pos_line(self) -> bytes:
        frame = self.frames
        self.frames += 1
        cfg = self.config
        lost = (cfg.touch_loss_after >= 0
                and cfg.touch_loss_after <= frame < cfg.touch_loss_after + cfg.touch_loss_frames)
        touch = 0 if (lost or self.state.failed[0]) else 1
        xy = np.round(self.meas_m[0] * pr.UM_PER_M).astype(np.int64) if touch else (0, 0)
        xy = np.clip(xy, -pr.MAX_ABS_FIELD, pr.MAX_ABS_FIELD)
        t_us = int(round(self.clock_s * 1e6))
        self._log({"ev": "pos", "frame": frame, "ack": self.ack, "t_us": t_us,
                   "touch": touch, "true_pos_m": self.state.pos_m[0].tolist(),
                   "tilt_rad": self.state.tilt_rad[0].tolist()})
        return pr.encode_pos(self.ack, t_us, int(xy[0]), int(xy[1]), touch)

    # --- output with faults ----------------------------------------------------------
    def _scheduled(self, index: int) -> str | None:
        """The scheduled fault kind of outgoing line ``index`` (None: none)."""
        for first, count, kind in self.config.fault_schedule:
            if first <= index < first + count:
                return kind
        return None

    def _emit(self, line: bytes, now: float) -> list[tuple[bytes, float]]:
        cfg = self.config
        index = self.lines_out
        self.lines_out += 1
        if now < self.stall_until:
            self._log({"ev": "fault", "kind": "stall", "line": line.decode("ascii").strip()})
            return []
        delay = cfg.latency_s + (self._fault_rng.uniform(0.0, cfg.jitter_s)
                                 if cfg.jitter_s > 0 else 0.0)
        u = self._fault_rng.random()  # drawn for every line: the draws stay line-aligned
        scheduled = self._scheduled(index)
        if scheduled is not None:
            if self.burst_left > 0:  # a random burst runs on underneath
                self.burst_left -= 1
            self.consecutive_faults += 1
            return self._fault(line, None if scheduled == SCHEDULE_DROP
                               else pr.Reject(scheduled), delay, scheduled=True)
        if self.burst_left > 0:
            self.burst_left -= 1
        elif u < cfg.drop_rate + cfg.corrupt_rate and self._burst_fits():
            self.burst_left = cfg.burst_len - 1
            if u < cfg.drop_rate:
                self.burst_fault = None
            else:
                self.burst_fault = CORRUPTIONS[self.corruption_index % len(CORRUPTIONS)]
                self.corruption_index += 1
        else:
            self.consecutive_faults = 0
            self.stats.frames_sent += 1
            return [(line, delay)]
        self.consecutive_faults += 1
        return self._fault(line, self.burst_fault, delay, scheduled=False)

    def _fault(self, line: bytes, kind: pr.Reject | None, delay: float, scheduled: bool
               ) -> list[tuple[bytes, float]]:
        """Drop ``line`` (``kind`` None) or send it corrupted for reason ``kind`` after
        ``delay`` s; logged (``scheduled``: from the fault schedule)."""
        text = line.decode("ascii").strip()
        if kind is None:
            self.injected["drop"] += 1
            self._log({"ev": "fault", "kind": "drop", "line": text, "scheduled": scheduled})
            return []
        self.injected[kind.value] += 1
        self._log({"ev": "fault", "kind": "corrupt", "reason": kind.value, "line": text,
                   "scheduled": scheduled})
        return [(corrupt_line(line, kind), delay)]

    def _burst_fits(self) -> bool:
        """A new burst may start without exceeding ``fault_max_consecutive``."""
        cap = self.config.fault_max_consecutive
        return cap == 0 or self.consecutive_faults + self.config.burst_len <= cap

    def _after_frame(self, now: float) -> None:
        cfg = self.config
        if cfg.stall_after >= 0 and self.frames == cfg.stall_after:
            self.stall_until = now + cfg.stall_s
            self._log({"ev": "stall", "until_s": cfg.stall_s})
        if cfg.disconnect_after >= 0 and self.frames >= cfg.disconnect_after:
            self.disconnect = True

    # --- input -----------------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> list[tuple[bytes, float]]:
        """Handle received bytes at wall time ``now`` (s); returns (line, delay_s) to send."""
        out: list[tuple[bytes, float]] = []
        for item in self.splitter.feed(data):
            if isinstance(item, pr.Reject):
                self.stats.discard(item)
                self._log({"ev": "bad_input", "reason": item.value})
                continue
            parsed = pr.try_parse(item, pr.TO_PLATE)
            if parsed[0] is None:                   # rejected: (None, reason)
                self.stats.discard(parsed[1])
                self._log({"ev": "bad_input", "reason": parsed[1].value,
                           "line": item.decode("ascii", "replace").strip()})
                continue
            msg = parsed[0]
            self.stats.frames_received += 1
            stalled = now < self.stall_until
            if isinstance(msg, pr.Hello):
                self._log({"ev": "hello", "stalled": stalled})
                out += self._emit(pr.encode(pr.HelloReply(pr.PROTOCOL_VERSION,
                                                          self.config.firmware_id)), now)
            elif isinstance(msg, pr.Level):
                self.cmd_rad = np.zeros((1, 2))
                self._log({"ev": "level", "stalled": stalled})
            elif isinstance(msg, pr.Cmd):
                self._log({"ev": "cmd", "seq": msg.seq, "tx_urad": msg.tx_urad,
                           "ty_urad": msg.ty_urad, "stalled": stalled})
                if stalled:
                    continue
                self.last_cmd_wall = now
                self.watchdog_fired = False
                out += self._on_cmd(msg, now)
        return out

    def _on_cmd(self, msg: pr.Cmd, now: float) -> list[tuple[bytes, float]]:
        cmd = np.array([[msg.tx_urad, msg.ty_urad]], dtype=np.float64) / pr.URAD_PER_RAD
        if self.config.mode == "realtime":
            self.cmd_rad = cmd
            self.ack = msg.seq
            return []
        self.cmd_rad = cmd
        if msg.seq == self.ack and self.last_reply is not None:
            # A resend: the tilts again, the same reading (the clock has not moved), no step.
            self._log({"ev": "resend_answered", "seq": msg.seq})
            return self._emit(self.last_reply, now)
        self.ack = msg.seq
        self._advance()
        self.last_reply = self._pos_line()
        out = self._emit(self.last_reply, now)
        self._after_frame(now)
        return out

    # --- time ------------------------------------------------------------------------
    def check_watchdog(self, now: float) -> None:
        """Go level when no CMD arrived for ``watchdog_s`` of wall time."""
        if self.last_cmd_wall is None or self.watchdog_fired:
            return
        if now - self.last_cmd_wall >= self.config.watchdog_s:
            self.cmd_rad = np.zeros((1, 2))
            self.watchdog_fired = True
            self._log({"ev": "watchdog", "idle_s": now - self.last_cmd_wall})

    def tick(self, now: float) -> list[tuple[bytes, float]]:
        """Real-time mode: advance one control period and stream one POS."""
        self.check_watchdog(now)
        self._advance()
        out = self._emit(self._pos_line(), now)
        self._after_frame(now)
        return out


class InProcessPort:
    """A pyserial-like port wired to a :class:`PlateEmulator` in the same process (tests
    without a pseudo-terminal). Line delays are ignored; ``read`` waits ``timeout`` when
    nothing is queued, like a silent serial line.

    ``clock`` (monotonic s) and ``sleep`` are :func:`time.monotonic` and :func:`time.sleep`
    unless given: with a fake clock whose ``sleep`` advances it, a run is deterministic and
    takes no wall time. In the emulator's real-time mode the port streams one POS per
    control period of that clock (:meth:`PlateEmulator.tick`, caught up whenever the port is
    used).
    """

    def __init__(self, emulator: PlateEmulator, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.emulator = emulator
        self.timeout: float | None = 0.1
        self._out = bytearray()
        self.is_open = True
        self.written = bytearray()
        self._clock, self._sleep = clock, sleep
        self._next_tick = clock() + emulator.plant.control_period_s

    def _pump(self) -> None:
        """Real-time mode: the POS lines of the control periods that have passed."""
        if self.emulator.config.mode != "realtime":
            return
        period = self.emulator.plant.control_period_s
        while self._clock() >= self._next_tick:
            for line, _ in self.emulator.tick(self._next_tick):
                self._out += line
            self._next_tick += period

    @property
    def in_waiting(self) -> int:
        self._pump()
        return len(self._out)

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise OSError("port closed")
        self._pump()
        self.written += data
        for line, _ in self.emulator.receive(bytes(data), self._clock()):
            self._out += line
        return len(data)

    def inject(self, data: bytes) -> None:
        """Queue raw bytes as if the plate had sent them."""
        self._out += data

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise OSError("port closed")
        self._pump()
        if not self._out:
            wait = self.timeout or 0.0
            if self.emulator.config.mode == "realtime":  # wake up for the next sample
                wait = min(wait, max(self._next_tick - self._clock(), 0.0))
            self._sleep(wait)
            self._pump()
            if not self._out:
                return b""
        data = bytes(self._out[:size])
        del self._out[:size]
        return data

    def reset_input_buffer(self) -> None:
        self._pump()
        self._out.clear()

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.is_open = False
