"""Plate serial protocol v1 (``docs/reference/protocol.md``): framing and parsing over bytes.

Pure functions; no I/O. A line is ``$BODY*HH\\n`` where BODY is comma-separated fields and HH
is the XOR of every byte of BODY as two upper-case hex digits (the NMEA 0183 checksum); a
``\\r`` before the ``\\n`` is accepted.

Messages (the type is BODY's first field)::

    host -> plate   HELLO                 CMD,seq,tx_urad,ty_urad      LEVEL
    plate -> host   HELLO,1,firmware_id   POS,ack,t_us,x_um,y_um,touch ERR,code,text

``HELLO`` has a different shape in each direction, so parsing takes the direction of the
line (:data:`TO_PLATE` or :data:`TO_HOST`).

Every malformed line is rejected with a :class:`Reject` reason code (:class:`ParseError`
carries it) and counted by :class:`LinkStats`; it never reaches the controller.

Choices the spec leaves open (documented here, tested in ``tests/test_protocol.py``):

* The 80-byte limit counts the whole line including ``\\r\\n``.
* Integer fields are ``-?[0-9]+`` (no ``+``, blanks or ``_``); an integer outside its range
  (seq/ack not in 0..65535, t_us not in 0..2^32-1, touch not 0/1, |tilt| or |position|
  beyond :data:`MAX_ABS_FIELD`, HELLO version not a positive int) is rejected as
  :attr:`Reject.OUT_OF_RANGE` (a seventh reason, beyond the spec's six).
* A line without a ``*HH`` trailer, or with lower-case or non-hex digits, is
  :attr:`Reject.BAD_CHECKSUM`. Free-form text fields (firmware id, error text) are printable
  ASCII without ``,``, ``*`` or ``$``.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

PROTOCOL_VERSION = 1
"""The protocol version this module speaks (``HELLO,1,...``)."""
MAX_LINE_BYTES = 80
"""Longest valid line in bytes, ``$`` to ``\\n`` inclusive."""
SEQ_MODULO = 65536
"""CMD sequence numbers run 0..65535 and wrap."""
ACK_NONE = 65535
"""The ack a plate reports before it has applied any CMD."""
T_US_MODULO = 2 ** 32
"""The plate clock (µs) wraps at 2^32."""
MAX_ABS_FIELD = 10 ** 9
"""Largest accepted magnitude of a tilt (µrad) or position (µm / raw touch units) field."""
URAD_PER_RAD = 1e6
"""Microradians per radian (the wire unit of tilt)."""
UM_PER_M = 1e6
"""Micrometres per metre (the emulator's wire unit of position)."""

TO_PLATE = "to_plate"
"""Direction of lines the host sends (HELLO, CMD, LEVEL)."""
TO_HOST = "to_host"
"""Direction of lines the plate sends (HELLO, POS, ERR)."""
DIRECTIONS = (TO_PLATE, TO_HOST)

_INT_RE = re.compile(r"-?[0-9]+\Z")
_HEX = "0123456789ABCDEF"
_TEXT_FORBIDDEN = set(",*$")


class Reject(str, enum.Enum):
    """Why a line was discarded."""

    TOO_LONG = "too_long"
    NO_DOLLAR = "no_dollar"
    BAD_CHECKSUM = "bad_checksum"
    UNKNOWN_TYPE = "unknown_type"
    FIELD_COUNT = "field_count"
    NOT_INTEGER = "not_integer"
    OUT_OF_RANGE = "out_of_range"


class ParseError(ValueError):
    """A rejected line; ``reason`` is the :class:`Reject` code, ``line`` the raw bytes."""

    def __init__(self, reason: Reject, detail: str, line: bytes = b""):
        super().__init__(f"{reason.value}: {detail} (line {line[:MAX_LINE_BYTES + 8]!r})")
        self.reason = reason
        self.line = line


# --- messages ---------------------------------------------------------------------------
class Hello(NamedTuple):
    """Host -> plate: who is there?"""


class Level(NamedTuple):
    """Host -> plate: go level now (tilt 0, 0)."""


class Cmd(NamedTuple):
    """Host -> plate: set the plate tilt (integer microradians per axis)."""

    seq: int
    tx_urad: int
    ty_urad: int


class HelloReply(NamedTuple):
    """Plate -> host: protocol version and firmware name."""

    version: int
    firmware_id: str


class Pos(NamedTuple):
    """Plate -> host: ball position (µm, or raw touch units on a rig) and the last applied seq."""

    ack: int
    t_us: int
    x_um: int
    y_um: int
    touch: int


class Err(NamedTuple):
    """Plate -> host: a plate-side fault."""

    code: int
    text: str


Message = Hello | Level | Cmd | HelloReply | Pos | Err

# (type name, direction) -> (message class, field kinds); "i" integer, "s" free text.
_SCHEMA: dict[tuple[str, str], tuple[type[Message], str]] = {
    ("HELLO", TO_PLATE): (Hello, ""),
    ("LEVEL", TO_PLATE): (Level, ""),
    ("CMD", TO_PLATE): (Cmd, "iii"),
    ("HELLO", TO_HOST): (HelloReply, "is"),
    ("POS", TO_HOST): (Pos, "iiiii"),
    ("ERR", TO_HOST): (Err, "is"),
}
_NAMES: dict[type[Message], str] = {Hello: "HELLO", Level: "LEVEL", Cmd: "CMD",
                                    HelloReply: "HELLO", Pos: "POS", Err: "ERR"}
# Message class -> per field (min, max) of an integer field, None for a text field.
_RANGES: dict[type[Message], tuple[tuple[int, int] | None, ...]] = {
    Cmd: ((0, SEQ_MODULO - 1), (-MAX_ABS_FIELD, MAX_ABS_FIELD), (-MAX_ABS_FIELD, MAX_ABS_FIELD)),
    Pos: ((0, SEQ_MODULO - 1), (0, T_US_MODULO - 1), (-MAX_ABS_FIELD, MAX_ABS_FIELD),
          (-MAX_ABS_FIELD, MAX_ABS_FIELD), (0, 1)),
    HelloReply: ((1, MAX_ABS_FIELD), None),
    Err: ((-MAX_ABS_FIELD, MAX_ABS_FIELD), None),
}


# --- framing ----------------------------------------------------------------------------
def checksum(body: bytes) -> int:
    """XOR of every byte of ``body`` (0..255)."""
    c = 0
    for b in body:
        c ^= b
    return c


def frame(body: bytes) -> bytes:
    """``$BODY*HH\\n`` for a raw BODY (no validation of the fields; see :func:`encode`)."""
    c = checksum(body)
    return b"$" + body + b"*" + (_HEX[c >> 4] + _HEX[c & 15]).encode("ascii") + b"\n"


def _check_text(name: str, text: object) -> str:
    """``text`` if it is a valid free-text field, else ``ValueError``."""
    if not isinstance(text, str) or not text.isascii() or not text.isprintable() \
            or _TEXT_FORBIDDEN & set(text):
        raise ValueError(f"{name}={text!r} must be printable ASCII without ',', '*' or '$'")
    return text


def encode(msg: Message) -> bytes:
    """The wire line of ``msg``; raises ``ValueError`` for a field outside its range or a line
    longer than :data:`MAX_LINE_BYTES`."""
    cls = type(msg)
    if cls not in _NAMES:
        raise ValueError(f"cannot encode {msg!r}: not a protocol v1 message")
    ranges = _RANGES.get(cls, ())
    parts = [_NAMES[cls]]
    for k, value in enumerate(msg):
        name = msg._fields[k]
        rng = ranges[k] if k < len(ranges) else None
        if rng is None:
            parts.append(_check_text(name, value))
            continue
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name}={value!r} must be an integer")
        if not rng[0] <= int(value) <= rng[1]:
            raise ValueError(f"{name}={value!r} is out of range; allowed {rng[0]}..{rng[1]}")
        parts.append(str(int(value)))
    line = frame(",".join(parts).encode("ascii"))
    if len(line) > MAX_LINE_BYTES:
        raise ValueError(f"{msg!r} encodes to {len(line)} bytes; at most {MAX_LINE_BYTES}")
    return line


def encode_cmd(seq: int, tx_urad: int, ty_urad: int) -> bytes:
    """``$CMD,seq,tx,ty*HH\\n``; ``seq`` is taken modulo 65536."""
    return encode(Cmd(int(seq) % SEQ_MODULO, int(tx_urad), int(ty_urad)))


def encode_pos(ack: int, t_us: int, x_um: int, y_um: int, touch: int) -> bytes:
    """``$POS,ack,t_us,x,y,touch*HH\\n``; ``t_us`` is taken modulo 2^32."""
    return encode(Pos(int(ack), int(t_us) % T_US_MODULO, int(x_um), int(y_um), int(touch)))


HELLO_LINE = encode(Hello())
LEVEL_LINE = encode(Level())


def parse_line(line: bytes, direction: str) -> Message:
    """Parse one line (with or without its ``\\n``) sent in ``direction``.

    Raises :class:`ParseError` whose ``reason`` says why the line is rejected; checks run in
    the order too long, no ``$``, bad checksum, unknown type, field count, not integer,
    out of range.
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"direction={direction!r} is unknown; allowed: {DIRECTIONS}")
    raw = bytes(line)
    if len(raw) > MAX_LINE_BYTES:
        raise ParseError(Reject.TOO_LONG, f"{len(raw)} bytes > {MAX_LINE_BYTES}", raw)
    text = raw
    if text.endswith(b"\n"):
        text = text[:-1]
    if text.endswith(b"\r"):
        text = text[:-1]
    if not text.startswith(b"$"):
        raise ParseError(Reject.NO_DOLLAR, "line does not start with '$'", raw)
    star = text.rfind(b"*")
    if star < 0 or len(text) - star != 3:
        raise ParseError(Reject.BAD_CHECKSUM, "no '*HH' checksum trailer", raw)
    body, hh = text[1:star], text[star + 1:]
    try:
        hh_s = hh.decode("ascii")
    except UnicodeDecodeError:
        hh_s = "??"
    if any(ch not in _HEX for ch in hh_s) or int(hh_s, 16) != checksum(body):
        raise ParseError(Reject.BAD_CHECKSUM, f"checksum {hh!r} != {checksum(body):02X}", raw)
    try:
        fields = body.decode("ascii").split(",")
    except UnicodeDecodeError:
        raise ParseError(Reject.UNKNOWN_TYPE, "body is not ASCII", raw) from None
    key = (fields[0], direction)
    if key not in _SCHEMA:
        raise ParseError(Reject.UNKNOWN_TYPE, f"type {fields[0]!r} is not a {direction} "
                                              "message", raw)
    cls, kinds = _SCHEMA[key]
    args = fields[1:]
    if len(args) != len(kinds):
        raise ParseError(Reject.FIELD_COUNT, f"{fields[0]} needs {len(kinds)} fields, got "
                                             f"{len(args)}", raw)
    values: list[int | str] = []
    for kind, arg in zip(kinds, args):
        if kind == "i":
            if not _INT_RE.match(arg):
                raise ParseError(Reject.NOT_INTEGER, f"field {arg!r} is not an integer", raw)
            values.append(int(arg))
        else:
            values.append(arg)  # free-form text
    ranges = _RANGES.get(cls, ())
    for k, (value, rng) in enumerate(zip(values, ranges)):
        if rng is not None and isinstance(value, int) and not rng[0] <= value <= rng[1]:
            raise ParseError(Reject.OUT_OF_RANGE, f"{cls._fields[k]}={value} not in "
                                                  f"{rng[0]}..{rng[1]}", raw)
    return cls._make(values)


def try_parse(line: bytes, direction: str
              ) -> tuple[Message, None] | tuple[None, Reject]:
    """``(message, None)`` for a valid line, ``(None, reason)`` for a rejected one."""
    try:
        return parse_line(line, direction), None
    except ParseError as err:
        return None, err.reason


# --- byte stream -> lines ---------------------------------------------------------------
class LineSplitter:
    """Cuts a byte stream into lines at ``\\n``.

    A line that grows beyond :data:`MAX_LINE_BYTES` before its ``\\n`` arrives is cut off
    and reported as :attr:`Reject.TOO_LONG` once; the bytes up to the next ``\\n`` are
    dropped, so a runaway sender cannot grow the buffer.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._overflow = False

    def feed(self, data: bytes) -> Iterator[bytes | Reject]:
        """Yield each complete line (bytes, ``\\n`` included) or :attr:`Reject.TOO_LONG`."""
        start = 0
        while True:
            nl = data.find(b"\n", start)
            if nl < 0:
                break
            piece = data[start:nl + 1]
            start = nl + 1
            if self._overflow:
                self._overflow = False
                self._buf.clear()
                continue
            if self._buf:
                self._buf += piece
                piece = bytes(self._buf)
                self._buf.clear()
            if len(piece) > MAX_LINE_BYTES:
                yield Reject.TOO_LONG
            else:
                yield piece
        rest = data[start:]
        if rest and not self._overflow:
            self._buf += rest
            if len(self._buf) > MAX_LINE_BYTES:
                self._buf.clear()
                self._overflow = True
                yield Reject.TOO_LONG

    def clear(self) -> None:
        """Forget a partial line."""
        self._buf.clear()
        self._overflow = False


# --- statistics -------------------------------------------------------------------------
RTT_WINDOW = 100_000
"""Round-trip times kept for the percentiles (the newest ones)."""
GAP_SILENT = "silent"
"""Gap reason: nothing arrived (a lost line, or an answer later than the wait)."""
GAP_STALE = "stale"
"""Gap reason: only valid POS lines with another ack arrived."""
GAP_REASONS = (GAP_SILENT, GAP_STALE) + tuple(r.value for r in Reject)
"""Why an awaited answer was missing: silence, stale POS only, or (first) a discarded line
with its :class:`Reject` reason."""


def gap_reason(discard: Reject | None, saw_stale: bool) -> str:
    """The :data:`GAP_REASONS` entry of a wait without a valid answer during which the first
    discarded line had reason ``discard`` (None: none) and ``saw_stale`` says whether a POS
    with another ack arrived."""
    if discard is not None:
        return Reject(discard).value
    return GAP_STALE if saw_stale else GAP_SILENT


@dataclass
class LinkStats:
    """Counters of one serial link: frames, discards by reason, resends, gaps, round trips.

    A *gap* is one wait for an answer that ended without a valid one: in lock-step each send
    of a CMD (or HELLO) whose answer did not come (each is followed by a resend or the fatal
    error); in streaming each control period without a sample acking the CMD sent (each is a
    predicted step). ``gaps`` counts them by :data:`GAP_REASONS`.
    """

    frames_sent: int = 0
    frames_received: int = 0
    """Valid lines received."""
    discards: dict[str, int] = field(default_factory=lambda: {r.value: 0 for r in Reject})
    stale: int = 0
    """Valid POS lines whose ack was not the awaited seq (late replies); not discards."""
    resends: int = 0
    """CMD (and HELLO) lines sent again with the same seq."""
    max_consecutive_resends: int = 0
    """The most resends one request needed (its sends in a row without a valid answer, less
    the first)."""
    timeouts: int = 0
    """Waits that ran for the whole resend timeout (RTO) without an answer."""
    gaps: dict[str, int] = field(default_factory=lambda: {r: 0 for r in GAP_REASONS})
    predicted_steps: int = 0
    """Streaming steps whose observation is the observer's prediction (no sample came)."""
    longest_gap_s: float = 0.0
    """Longest time without a valid answer, counted as the link timeout counts it (lock-step:
    from a CMD's first send to its POS; streaming: between two accepted samples)."""
    errors_from_plate: int = 0
    levels_sent: int = 0
    """LEVEL lines written (a LEVEL right after a LEVEL is not repeated, nor counted)."""
    srtt_s: float | None = None
    """Smoothed round trip (RFC 6298's SRTT) of the answers that were not resent; None before
    the first."""
    rttvar_s: float | None = None
    """Round-trip variation (RFC 6298's RTTVAR); None before the first round trip."""
    rto_s: float | None = None
    """The resend timeout in force (before a request's backoff)."""
    rto_peak_s: float = 0.0
    """The largest RTO computed from the measured round trips so far (before backoff; 0
    before the first; the RTO before any round trip, ``read_timeout_s``, is not counted)."""
    rtt_s: list[float] = field(default_factory=list)

    def discard(self, reason: Reject) -> None:
        """Count a discarded line."""
        self.discards[Reject(reason).value] += 1

    def gap(self, reason: str) -> None:
        """Count a wait that ended without a valid answer, for ``reason`` (:data:`GAP_REASONS`)."""
        if reason not in self.gaps:
            raise ValueError(f"gap reason {reason!r} is unknown; allowed: {GAP_REASONS}")
        self.gaps[reason] += 1

    def waited(self, seconds: float) -> None:
        """Record a time without a valid answer (keeps the longest)."""
        self.longest_gap_s = max(self.longest_gap_s, float(seconds))

    def request_done(self, resends: int) -> None:
        """A request got its answer after ``resends`` resends (keeps the most)."""
        self.max_consecutive_resends = max(self.max_consecutive_resends, int(resends))

    def set_rto(self, srtt_s: float | None, rttvar_s: float | None, rto_s: float) -> None:
        """Record the resend timer's state after a round-trip sample (s)."""
        self.srtt_s, self.rttvar_s, self.rto_s = srtt_s, rttvar_s, float(rto_s)
        self.rto_peak_s = max(self.rto_peak_s, self.rto_s)

    def add_rtt(self, seconds: float) -> None:
        """Record one CMD -> POS round-trip time."""
        self.rtt_s.append(float(seconds))
        if len(self.rtt_s) > 2 * RTT_WINDOW:
            del self.rtt_s[:-RTT_WINDOW]

    @property
    def discards_total(self) -> int:
        return sum(self.discards.values())

    @property
    def gaps_total(self) -> int:
        return sum(self.gaps.values())

    def as_dict(self) -> dict[str, object]:
        """JSON-ready summary; round-trip percentiles and the longest gap in milliseconds
        (percentiles None before any), the resend timer's state and the longest gap also in
        seconds."""
        rtt = np.asarray(self.rtt_s[-RTT_WINDOW:], dtype=np.float64) * 1e3
        pct = (lambda q: float(np.percentile(rtt, q))) if rtt.size else (lambda q: None)
        return {
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "discards": dict(self.discards),
            "discards_total": self.discards_total,
            "stale": self.stale,
            "resends": self.resends,
            "max_consecutive_resends": self.max_consecutive_resends,
            "timeouts": self.timeouts,
            "gaps": dict(self.gaps),
            "gaps_total": self.gaps_total,
            "predicted_steps": self.predicted_steps,
            "longest_gap_ms": self.longest_gap_s * 1e3,
            "longest_gap_s": self.longest_gap_s,
            "errors_from_plate": self.errors_from_plate,
            "levels_sent": self.levels_sent,
            "srtt_s": self.srtt_s,
            "rttvar_s": self.rttvar_s,
            "rto_s": self.rto_s,
            "rto_peak_s": self.rto_peak_s,
            "rtt_count": int(rtt.size),
            "rtt_p50_ms": pct(50),
            "rtt_p99_ms": pct(99),
            "rtt_max_ms": float(rtt.max()) if rtt.size else None,
        }
