"""The host's end of the plate's serial protocol (``docs/reference/protocol.md``, revision 1.1):
:class:`PlateLink` exchanges CMD / POS / LEVEL / HELLO lines on an open port, resends until
the link timeout, counts every discarded line and gap; :class:`SerialLinkError` when the
link is dead. :class:`snnctl.hardware.serial_env.SerialPlateEnv` runs episodes over it.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeGuard, TypeVar

import serial

from snnctl import protocol as pr
from snnctl.hardware.config import SerialConfig

log = logging.getLogger("snnctl.hardware.serial_env")

Answer = TypeVar("Answer", bound="pr.Message")
"""The message type a request waits for."""

US_PER_S = 1e6
WRITE_TIMEOUT_S = 1.0
"""Longest blocking write (a stuck port raises instead of hanging)."""
TIMEOUT_RESOLUTION_S = 1e-3
"""The port's read timeout is reprogrammed only when it changes by more than this."""
DRAIN_WAIT_S = 1e-3
"""Streaming: how long to collect already-buffered lines after the awaited POS."""
LEVEL_DRAIN_S = 0.5
"""LEVEL waits at most this long for the port's output buffer to empty (a bounded flush:
pyserial's ``flush()`` is ``tcdrain``, which on a pseudo-terminal whose reader stalls never
returns, and would keep a Ctrl-C'd host from exiting)."""
LEVEL_DRAIN_POLL_S = 1e-3
"""Poll interval of that wait."""
RECORD_FIELDS = ("episode", "step", "seq", "ack", "t_us", "touch", "x_m", "y_m", "vx_m_s",
                 "vy_m_s", "cmd_x_rad", "cmd_y_rad", "wire_x_urad", "wire_y_urad", "rtt_s",
                 "reward_x", "reward_y", "resends", "predicted")
"""Columns of the step record (one row per step). A predicted step (streaming gap) has
``ack`` and ``t_us`` :data:`NO_SAMPLE`, the predicted position and ``rtt_s`` the time waited."""
NO_SAMPLE = -1
"""``ack`` / ``t_us`` of a record row without a sample (a predicted step)."""


class SerialLinkError(RuntimeError):
    """The link to the plate failed; the message names the port and what was missing."""

    def __init__(self, port: str, message: str):
        super().__init__(f"serial port {port}: {message}")
        self.port = port


class PortOpenError(ValueError):
    """The serial port cannot be opened (no such device, no permission, a bad URL): the run
    cannot start. A ``ValueError``, as every input that stops a run before it starts."""

    def __init__(self, port: str, message: str):
        super().__init__(f"serial port {port}: {message}")
        self.port = port


class PlateFaultError(SerialLinkError):
    """The plate reported ``ERR``."""


def _open_port(config: SerialConfig):
    try:
        port = serial.serial_for_url(config.url, baudrate=config.baudrate,
                                     timeout=config.read_timeout_s,
                                     write_timeout=WRITE_TIMEOUT_S)
    except (serial.SerialException, OSError, ValueError) as err:
        raise PortOpenError(config.url, f"cannot open: {err}") from err
    return port


class PlateLink:
    """Protocol v1 endpoint on an open pyserial-like port (``read``, ``write``,
    ``in_waiting``, ``timeout``, ``reset_input_buffer``, ``close``)."""

    def __init__(self, port: Any, url: str, config: SerialConfig):
        self.port = port
        self.url = url
        self.config = config
        self.stats = pr.LinkStats()
        self.splitter = pr.LineSplitter()
        self._pending: collections.deque[bytes | pr.Reject] = collections.deque()
        """Lines read from the port, not yet handed out (see :meth:`_read_until`)."""
        self._timeout = getattr(port, "timeout", None)
        self.closed = False
        self.is_level = False
        """LEVEL was the last line sent (a second LEVEL would add nothing)."""
        self.last_valid_s: float | None = None
        """Monotonic time of the last accepted answer (None before the first)."""

    # --- raw I/O ---------------------------------------------------------------------
    def _fail(self, what: str, err: BaseException) -> SerialLinkError:
        return SerialLinkError(self.url, f"{what}: {type(err).__name__}: {err}")

    def write(self, line: bytes) -> None:
        try:
            self.port.write(line)
        except Exception as err:  # pyserial raises SerialException / OSError / timeouts
            raise self._fail(f"write of {line.strip()!r} failed (link lost?)", err) from err
        self.stats.frames_sent += 1
        self.is_level = False

    def level(self) -> bool:
        """Send LEVEL unless it was the last line sent; False when the port is gone (never
        raises)."""
        if self.closed:
            return False
        if self.is_level:
            return True
        try:
            self.port.write(pr.LEVEL_LINE)
            self._wait_output_sent(LEVEL_DRAIN_S)
        except Exception as err:  # the port may be gone; nothing else to do
            log.warning("serial port %s: LEVEL could not be sent: %s", self.url, err)
            return False
        self.stats.levels_sent += 1
        self.is_level = True
        return True

    def _wait_output_sent(self, timeout_s: float) -> None:
        """Wait until the port's output buffer is empty, at most ``timeout_s`` (a port without
        ``out_waiting``, e.g. ``loop://``, returns at once)."""
        deadline = time.monotonic() + timeout_s
        while getattr(self.port, "out_waiting", 0) and time.monotonic() < deadline:
            time.sleep(LEVEL_DRAIN_POLL_S)

    def _read_until(self, deadline: float) -> Iterator[pr.Message | pr.Reject]:
        """Yield what arrives (plate -> host) until ``deadline`` (monotonic s): each valid
        message, and the reason of each discarded line (already counted).

        Lines already read but not yet yielded when the caller stops (its answer came) stay
        queued for the next call, so that no line read from the port is lost or uncounted.
        """
        last = False
        while True:
            while self._pending:
                yield self._classify(self._pending.popleft())
            if last:
                return
            remaining = deadline - time.monotonic()
            try:
                waiting = self.port.in_waiting
                if remaining <= 0:
                    # Past the deadline: what is already buffered still counts (the host may
                    # have been descheduled while the answer arrived), then stop.
                    if not waiting:
                        return
                    last = True
                elif self._timeout is None \
                        or abs(self._timeout - remaining) > TIMEOUT_RESOLUTION_S:
                    self.port.timeout = remaining
                    self._timeout = remaining
                data = self.port.read(waiting if waiting > 0 else 1)
            except Exception as err:
                raise self._fail("link lost while reading", err) from err
            if data:
                self._pending.extend(self.splitter.feed(data))

    def _classify(self, item: bytes | pr.Reject) -> pr.Message | pr.Reject:
        """A line from the splitter as a valid message, or its reject reason (counted)."""
        if isinstance(item, pr.Reject):
            self._discard(item, b"")
            return item
        parsed = pr.try_parse(item, pr.TO_HOST)
        if parsed[0] is None:                       # rejected: (None, reason)
            self._discard(parsed[1], item)
            return parsed[1]
        self.stats.frames_received += 1
        return parsed[0]

    def _discard(self, reason: pr.Reject, line: bytes) -> None:
        self.stats.discard(reason)
        log.info("serial port %s: discarded line (%s): %r", self.url, reason.value, line)

    def _buffered(self) -> bool:
        """Lines or bytes are waiting to be read."""
        try:
            return bool(self._pending) or self.port.in_waiting > 0
        except Exception as err:
            raise self._fail("link lost while reading", err) from err

    def _drain(self) -> list[pr.Message]:
        """Valid messages already buffered, without waiting (discards are counted)."""
        out = []
        if self._buffered():
            for item in self._read_until(time.monotonic() + DRAIN_WAIT_S):
                if not isinstance(item, pr.Reject):
                    out.append(item)
                if not self._buffered():
                    break
        return out

    def _on_err(self, msg: pr.Err) -> None:
        self.stats.errors_from_plate += 1
        self.level()
        raise PlateFaultError(self.url, f"plate reported ERR {msg.code}: {msg.text}")

    def _accepted(self, now: float, silent_s: float) -> None:
        """An awaited answer arrived at ``now`` after ``silent_s`` without one."""
        self.last_valid_s = now
        self.stats.waited(silent_s)

    # --- exchanges -------------------------------------------------------------------
    def _request(self, line: bytes, answers: Callable[[pr.Message], TypeGuard[Answer]],
                 stale: Callable[[pr.Message], bool], timeout_s: float,
                 what: Callable[[float, int, int, int], str]) -> tuple[Answer, float]:
        """Send ``line`` until an answer arrives (protocol revision 1.1); returns (the answer,
        seconds since the last send).

        The line is sent again after every ``read_timeout_s`` without an answer, and at once
        after a discarded line (``resend_on_discard``, at most once per read timeout). After
        ``timeout_s`` without an answer: LEVEL and :class:`SerialLinkError` with
        ``what(waited_s, resends, discards, stale)``. ``stale(msg)``: a valid message that
        is not the answer but shows the line alive with an old reply (counted, ignored).
        """
        cfg = self.config
        t_first = time.monotonic()
        deadline = t_first + timeout_s
        last_early = -math.inf
        resends = 0
        discards0, stale0 = self.stats.discards_total, self.stats.stale
        while True:
            t_sent = time.monotonic()
            self.write(line)
            first_discard: pr.Reject | None = None
            saw_stale = early = False
            for item in self._read_until(min(t_sent + cfg.read_timeout_s, deadline)):
                if isinstance(item, pr.Reject):
                    first_discard = first_discard or item
                    if cfg.resend_on_discard \
                            and time.monotonic() - last_early >= cfg.read_timeout_s:
                        early = True
                        break
                elif answers(item):
                    now = time.monotonic()
                    self._accepted(now, now - t_first)
                    return item, now - t_sent
                elif isinstance(item, pr.Err):
                    self._on_err(item)
                elif stale(item):
                    self.stats.stale += 1
                    saw_stale = True
            now = time.monotonic()
            self.stats.gap(pr.gap_reason(first_discard, saw_stale))
            if early:
                last_early = now
            else:
                self.stats.timeouts += 1
            if now >= deadline:
                break
            self.stats.resends += 1
            resends += 1
            log.info("serial port %s: no answer to %r after %.3f s; resend %d", self.url,
                     line.strip(), now - t_first, resends)
        waited = now - t_first
        self.stats.waited(waited)
        self.level()
        raise SerialLinkError(self.url, what(waited, resends,
                                             self.stats.discards_total - discards0,
                                             self.stats.stale - stale0))

    def hello(self) -> pr.HelloReply:
        """HELLO handshake (resent every read timeout, for ``hello_timeout_s``); requires
        protocol version 1."""
        timeout_s = self.config.hello_timeout_s

        def what(waited_s: float, resends: int, discards: int, stale: int) -> str:
            return (f"no HELLO answer within {waited_s:.3f} s (hello_timeout_s="
                    f"{timeout_s:g}); HELLO resent {resends} times; meanwhile {discards} "
                    f"lines discarded; LEVEL sent")

        def is_reply(m: pr.Message) -> TypeGuard[pr.HelloReply]:
            return isinstance(m, pr.HelloReply)

        msg, _ = self._request(pr.HELLO_LINE, is_reply, lambda m: False, timeout_s, what)
        if msg.version != pr.PROTOCOL_VERSION:
            raise SerialLinkError(self.url, f"plate speaks protocol {msg.version}, not "
                                            f"{pr.PROTOCOL_VERSION}")
        return msg

    def exchange(self, seq: int, line: bytes) -> tuple[pr.Pos, float]:
        """Send CMD ``line`` with ``seq``; return (the POS acking it, round-trip s).

        The first POS with ``ack == seq``; in streaming then the newest buffered one. Resent
        until ``link_timeout_s`` (:meth:`_request`); then LEVEL and :class:`SerialLinkError`.
        """
        cfg = self.config

        def what(waited_s: float, resends: int, discards: int, stale: int) -> str:
            return (f"no valid POS with ack={seq} (the answer to CMD seq {seq}) for "
                    f"{waited_s:.3f} s (link_timeout_s={cfg.link_timeout_s:g}); CMD resent "
                    f"{resends} times (read_timeout_s={cfg.read_timeout_s:g}); meanwhile "
                    f"{discards} lines discarded, {stale} stale POS; LEVEL sent")

        def is_ack(m: pr.Message) -> TypeGuard[pr.Pos]:
            return isinstance(m, pr.Pos) and m.ack == seq

        pos, rtt = self._request(line, is_ack, lambda m: isinstance(m, pr.Pos),
                                 cfg.link_timeout_s, what)
        if cfg.timing == "streaming":
            pos = self._newest(seq, pos)
        self.stats.add_rtt(rtt)
        return pos, rtt

    def _newest(self, seq: int, pos: pr.Pos) -> pr.Pos:
        """The newest already buffered POS acking ``seq`` (``pos`` if none)."""
        for msg in self._drain():
            if isinstance(msg, pr.Pos) and msg.ack == seq:
                pos = msg
            elif isinstance(msg, pr.Err):
                self._on_err(msg)
        return pos

    def sample(self, seq: int, line: bytes, wait_s: float) -> tuple[pr.Pos | None, float]:
        """Streaming: send CMD ``line`` once and wait up to ``wait_s`` for a sample acking
        ``seq``; returns (the newest such POS, round-trip s) or (None, seconds waited) for a
        gap (counted by reason). A gap that leaves the link ``link_timeout_s`` without an
        accepted sample is a dead link: LEVEL and :class:`SerialLinkError`."""
        cfg = self.config
        t_sent = time.monotonic()
        self.write(line)
        got: pr.Pos | None = None
        first_discard: pr.Reject | None = None
        saw_stale = False
        for item in self._read_until(t_sent + wait_s):
            if isinstance(item, pr.Reject):
                first_discard = first_discard or item
            elif isinstance(item, pr.Pos):
                if item.ack == seq:
                    got = item
                    break
                self.stats.stale += 1
                saw_stale = True
            elif isinstance(item, pr.Err):
                self._on_err(item)
        now = time.monotonic()
        last = self.last_valid_s if self.last_valid_s is not None else t_sent
        if got is not None:
            got = self._newest(seq, got)
            self._accepted(now, now - last)
            self.stats.add_rtt(now - t_sent)
            return got, now - t_sent
        self.stats.gap(pr.gap_reason(first_discard, saw_stale))
        silent_s = now - last
        if silent_s >= cfg.link_timeout_s:
            self.stats.waited(silent_s)
            self.level()
            raise SerialLinkError(
                self.url, f"no valid POS acking the CMDs sent (streaming; the last sent was "
                          f"seq {seq}) for {silent_s:.3f} s (link_timeout_s="
                          f"{cfg.link_timeout_s:g}); {self.stats.predicted_steps} steps "
                          f"predicted through the gaps so far; LEVEL sent")
        return None, now - t_sent

    def close(self) -> None:
        """LEVEL, then close the port (idempotent, never raises)."""
        if self.closed:
            return
        self.level()
        try:
            self.port.close()
        except Exception as err:
            log.warning("serial port %s: close failed: %s", self.url, err)
        self.closed = True


