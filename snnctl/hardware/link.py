"""The host's end of the plate's serial protocol (``docs/reference/protocol.md``, revision 1.1):
:class:`PlateLink` exchanges CMD / POS / LEVEL / HELLO lines on an open port, resends until
the link timeout with resends paced by the measured round trip (:class:`ResendTimer`, RFC
6298), counts every discarded line and gap; :class:`SerialLinkError` when the link is dead.
:class:`snnctl.hardware.serial_env.SerialPlateEnv` runs episodes over it.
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
from snnctl.hardware.urlhandlers import HANDLER_PACKAGE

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
_MAX_BACKOFF_EXPONENT = 64
"""Backoff exponents above this are not computed (the cap bounds the factor long before; this
keeps ``rto_backoff ** n`` finite however many timeouts)."""


STOP_COMPLETED = "completed"
"""Stop reason: the control loop ended normally (the session says so)."""
STOP_LINK_TIMEOUT = "link_timeout"
"""Stop reason: no valid answer within the link timeout (or the HELLO timeout)."""
STOP_LINK_LOST = "link_lost"
"""Stop reason: the port cannot be opened or failed (a read or write error: unplugged, the
other end closed), or the plate answered the handshake with another protocol version."""
STOP_PLATE_ERROR = "plate_error"
"""Stop reason: the plate reported ``ERR``."""
STOP_NO_BALL = "no_ball"
"""Stop reason: at reset, no ball came on the touch screen within ``reset_wait_s``."""
STOP_INTERRUPTED = "interrupted"
"""Stop reason: Ctrl-C (``KeyboardInterrupt``) or a stop signal."""
STOP_ERROR = "error"
"""Stop reason: any other error (a non-finite action, a bug)."""
STOP_CLOSED = "closed"
"""Stop reason: the env was closed without any other reason given."""
STOP_REASONS = (STOP_COMPLETED, STOP_LINK_TIMEOUT, STOP_LINK_LOST, STOP_PLATE_ERROR,
                STOP_NO_BALL, STOP_INTERRUPTED, STOP_ERROR, STOP_CLOSED)
"""Every ``stop_reason`` of :meth:`SerialPlateEnv.link_stats
<snnctl.hardware.serial_env.SerialPlateEnv.link_stats>`."""


class SerialLinkError(RuntimeError):
    """The link to the plate failed; the message names the port and what was missing,
    ``reason`` the stop reason (:data:`STOP_REASONS`)."""

    def __init__(self, port: str, message: str, reason: str = STOP_LINK_LOST):
        super().__init__(f"serial port {port}: {message}")
        self.port = port
        self.reason = reason


class PortOpenError(ValueError):
    """The serial port cannot be opened (no such device, no permission, a bad URL): the run
    cannot start. A ``ValueError``, as every input that stops a run before it starts."""

    def __init__(self, port: str, message: str):
        super().__init__(f"serial port {port}: {message}")
        self.port = port
        self.reason = STOP_LINK_LOST
        """The stop reason (:data:`STOP_REASONS`)."""


class PlateFaultError(SerialLinkError):
    """The plate reported ``ERR``."""

    def __init__(self, port: str, message: str):
        super().__init__(port, message, STOP_PLATE_ERROR)


class ResendTimer:
    """The resend timeout (RTO) of a link, from its measured round trips (RFC 6298).

    Before the first round trip the RTO is ``read_timeout_s``. The first round trip R sets
    SRTT = R, RTTVAR = R / 2; each later one R' sets RTTVAR = (1 - beta) RTTVAR +
    beta |SRTT - R'|, then SRTT = (1 - alpha) SRTT + alpha R'; then RTO = SRTT + K RTTVAR,
    clamped to ``rto_min_s`` .. ``rto_max_s`` (alpha, beta, K: ``rtt_alpha``, ``rtt_beta``,
    ``rto_k``). Karn's rule is the caller's: only the round trip of a request answered without
    a resend is a sample (which send a resent request's answer belongs to is unknown). The
    wait after a send that follows ``n`` successive timeouts of one request is
    ``RTO * rto_backoff ** n``, at most ``rto_backoff_cap`` times the RTO and at most
    ``rto_max_s`` (:meth:`wait_s`).
    """

    def __init__(self, config: SerialConfig):
        self.config = config
        self.srtt_s: float | None = None
        """Smoothed round trip, s (None before the first sample)."""
        self.rttvar_s: float | None = None
        """Round-trip variation, s (None before the first sample)."""
        self.rto_s = float(config.read_timeout_s)
        """The resend timeout in force, s."""

    def sample(self, rtt_s: float) -> None:
        """Take one round trip (s) of a request that was answered without a resend."""
        cfg, r = self.config, max(float(rtt_s), 0.0)
        if self.srtt_s is None or self.rttvar_s is None:
            self.srtt_s, self.rttvar_s = r, r / 2.0
        else:
            self.rttvar_s = ((1.0 - cfg.rtt_beta) * self.rttvar_s
                             + cfg.rtt_beta * abs(self.srtt_s - r))
            self.srtt_s = (1.0 - cfg.rtt_alpha) * self.srtt_s + cfg.rtt_alpha * r
        rto = self.srtt_s + cfg.rto_k * self.rttvar_s
        self.rto_s = min(max(rto, cfg.rto_min_s), cfg.rto_max_s)

    def wait_s(self, timeouts: int) -> float:
        """How long a send waits for its answer after ``timeouts`` successive timeouts of its
        request (s)."""
        cfg = self.config
        factor = min(cfg.rto_backoff ** min(timeouts, _MAX_BACKOFF_EXPONENT),
                     cfg.rto_backoff_cap)
        return min(self.rto_s * factor, cfg.rto_max_s)


def register_url_handlers() -> None:
    """Make pyserial find snnctl's own URL handlers (``hil://``,
    :mod:`snnctl.hardware.urlhandlers`): append their package to
    ``serial.protocol_handler_packages`` (once)."""
    if HANDLER_PACKAGE not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(HANDLER_PACKAGE)


def _open_port(config: SerialConfig):
    """Open ``config.url`` (snnctl's URL handlers registered first); :class:`PortOpenError`
    when it cannot be opened (a ``hil://`` port whose ELF or harness is missing among them)."""
    register_url_handlers()
    try:
        port = serial.serial_for_url(config.url, baudrate=config.baudrate,
                                     timeout=config.read_timeout_s,
                                     write_timeout=WRITE_TIMEOUT_S)
    except (serial.SerialException, OSError, ValueError) as err:
        raise PortOpenError(config.url, f"cannot open: {err}") from err
    return port


def port_time(port: Any, clock: Callable[[], float] | None = None,
              sleep: Callable[[float], None] | None = None
              ) -> tuple[Callable[[], float], Callable[[float], None]]:
    """The clock (monotonic s) and the sleep a link over ``port`` uses: those given, else the
    port's own ``clock`` / ``sleep`` when it offers them (a co-simulated port such as
    ``hil://`` keeps simulated time, so that every deadline of the link is simulated time and
    a run is a function of its seed), else :func:`time.monotonic` / :func:`time.sleep`."""
    clock = clock if clock is not None else getattr(port, "clock", None)
    sleep = sleep if sleep is not None else getattr(port, "sleep", None)
    return (clock if callable(clock) else time.monotonic,
            sleep if callable(sleep) else time.sleep)


class PlateLink:
    """Protocol v1 endpoint on an open pyserial-like port (``read``, ``write``,
    ``in_waiting``, ``timeout``, ``reset_input_buffer``, ``close``).

    ``clock`` (monotonic seconds) and ``sleep`` are :func:`time.monotonic` and
    :func:`time.sleep` unless given (tests pass a fake clock with a fake port). Resends are
    paced by :attr:`timer` (:class:`ResendTimer`); its state is copied into :attr:`stats`.
    """

    def __init__(self, port: Any, url: str, config: SerialConfig,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.port = port
        self.url = url
        self.config = config
        self._clock = clock
        self._sleep = sleep
        self.stats = pr.LinkStats()
        self.timer = ResendTimer(config)
        self.stats.rto_s = self.timer.rto_s
        self.splitter = pr.LineSplitter()
        self._pending: collections.deque[bytes | pr.Reject] = collections.deque()
        """Lines read from the port, not yet handed out (see :meth:`_read_until`)."""
        self._timeout = getattr(port, "timeout", None)
        self.closed = False
        self.is_level = False
        """LEVEL was the last line sent (a second LEVEL would add nothing)."""
        self.last_valid_s: float | None = None
        """Monotonic time of the last accepted answer (None before the first)."""
        self.silence_since_s: float | None = None
        """Streaming: where the link timeout's silence clock started (the last accepted
        answer); None: it starts at the next CMD sent (:meth:`defer_silence_clock`)."""
        self.last_send_s: float | None = None
        """Monotonic time of the last line written (None before the first)."""

    # --- raw I/O ---------------------------------------------------------------------
    def _fail(self, what: str, err: BaseException) -> SerialLinkError:
        return SerialLinkError(self.url, f"{what}: {type(err).__name__}: {err}")

    def write(self, line: bytes) -> None:
        try:
            self.port.write(line)
        except Exception as err:  # pyserial raises SerialException / OSError / timeouts
            raise self._fail(f"write of {line.strip()!r} failed (link lost?)", err) from err
        self.stats.frames_sent += 1
        self.last_send_s = self._clock()
        self.is_level = False

    def level(self) -> bool:
        """Send LEVEL unless it was the last line sent; True when LEVEL is the last line the
        plate was sent, False when it could not be sent (the port is gone or closed before a
        LEVEL). Never raises; each LEVEL written is counted (``levels_sent``)."""
        if self.is_level:
            return True
        if self.closed:
            return False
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
        deadline = self._clock() + timeout_s
        while getattr(self.port, "out_waiting", 0) and self._clock() < deadline:
            self._sleep(LEVEL_DRAIN_POLL_S)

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
            remaining = deadline - self._clock()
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
            for item in self._read_until(self._clock() + DRAIN_WAIT_S):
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
        self.silence_since_s = now
        self.stats.waited(silent_s)

    def _round_trip(self, rtt_s: float) -> None:
        """A round trip (s) of a request answered without a resend: a sample of the timer."""
        self.timer.sample(rtt_s)
        self.stats.set_rto(self.timer.srtt_s, self.timer.rttvar_s, self.timer.rto_s)

    def defer_silence_clock(self) -> None:
        """Streaming: start the link timeout's silence clock at the next CMD sent rather than
        at the last accepted answer (after a reset, whose zero-tilt CMD left the plate level:
        the time until the episode's first step is the host's, not the link's)."""
        self.silence_since_s = None

    # --- exchanges -------------------------------------------------------------------
    def _request(self, line: bytes, answers: Callable[[pr.Message], TypeGuard[Answer]],
                 stale: Callable[[pr.Message], bool], timeout_s: float,
                 what: Callable[[float, int, int, int], str],
                 min_wait_s: float = 0.0) -> tuple[Answer, float]:
        """Send ``line`` until an answer arrives (protocol revision 1.1); returns (the answer,
        seconds since the last send).

        Each send waits :meth:`ResendTimer.wait_s` (the RTO, backed off after each timeout of
        this request), at least ``min_wait_s``, for the answer, then the line is sent again;
        a discarded line ends the wait at once (``resend_on_discard``, at most once per
        wait). Only an answer to a
        request sent once is a round-trip sample (Karn's rule). After ``timeout_s`` without
        an answer: LEVEL and :class:`SerialLinkError` (``link_timeout``) with
        ``what(waited_s, resends, discards, stale)``. ``stale(msg)``: a valid message that
        is not the answer but shows the line alive with an old reply (counted, ignored).
        """
        cfg, clock = self.config, self._clock
        t_first = clock()
        deadline = t_first + timeout_s
        last_early = -math.inf
        resends = timeouts = 0
        discards0, stale0 = self.stats.discards_total, self.stats.stale
        while True:
            wait_s = max(self.timer.wait_s(timeouts), min_wait_s)
            t_sent = clock()
            self.write(line)
            first_discard: pr.Reject | None = None
            saw_stale = early = False
            for item in self._read_until(min(t_sent + wait_s, deadline)):
                if isinstance(item, pr.Reject):
                    first_discard = first_discard or item
                    if cfg.resend_on_discard and clock() - last_early >= wait_s:
                        early = True
                        break
                elif answers(item):
                    now = clock()
                    self._accepted(now, now - t_first)
                    if resends == 0:
                        self._round_trip(now - t_sent)
                    self.stats.request_done(resends)
                    return item, now - t_sent
                elif isinstance(item, pr.Err):
                    self._on_err(item)
                elif stale(item):
                    self.stats.stale += 1
                    saw_stale = True
            now = clock()
            self.stats.gap(pr.gap_reason(first_discard, saw_stale))
            if early:
                last_early = now
            else:
                self.stats.timeouts += 1
                timeouts += 1
            if now >= deadline:
                break
            self.stats.resends += 1
            resends += 1
            log.info("serial port %s: no answer to %r after %.3f s; resend %d (wait %.1f ms)",
                     self.url, line.strip(), now - t_first, resends,
                     max(self.timer.wait_s(timeouts), min_wait_s) * 1e3)
        waited = now - t_first
        self.stats.waited(waited)
        self.stats.request_done(resends)
        self.level()
        raise SerialLinkError(self.url, what(waited, resends,
                                             self.stats.discards_total - discards0,
                                             self.stats.stale - stale0), STOP_LINK_TIMEOUT)

    def _pacing(self) -> str:
        """The resend pacing in force, for error messages."""
        cfg = self.config
        return (f"resend timeout {self.timer.rto_s * 1e3:.1f} ms, backed off x"
                f"{cfg.rto_backoff:g} up to x{cfg.rto_backoff_cap:g} and {cfg.rto_max_s:g} s")

    def hello(self) -> pr.HelloReply:
        """HELLO handshake (resent, paced as CMDs, for ``hello_timeout_s``); requires protocol
        version 1."""
        timeout_s = self.config.hello_timeout_s

        def what(waited_s: float, resends: int, discards: int, stale: int) -> str:
            return (f"no HELLO answer within {waited_s:.3f} s (hello_timeout_s="
                    f"{timeout_s:g}); HELLO resent {resends} times ({self._pacing()}); "
                    f"meanwhile {discards} lines discarded; LEVEL sent")

        def is_reply(m: pr.Message) -> TypeGuard[pr.HelloReply]:
            return isinstance(m, pr.HelloReply)

        msg, _ = self._request(pr.HELLO_LINE, is_reply, lambda m: False, timeout_s, what)
        if msg.version != pr.PROTOCOL_VERSION:
            raise SerialLinkError(self.url, f"plate speaks protocol {msg.version}, not "
                                            f"{pr.PROTOCOL_VERSION}")
        return msg

    def exchange(self, seq: int, line: bytes, min_wait_s: float = 0.0) -> tuple[pr.Pos, float]:
        """Send CMD ``line`` with ``seq``; return (the POS acking it, round-trip s).

        The first POS with ``ack == seq``; in streaming then the newest buffered one. Resent
        until ``link_timeout_s`` (:meth:`_request`), each send waiting at least ``min_wait_s``
        (streaming: the plate answers a CMD only with its next sample); then LEVEL and
        :class:`SerialLinkError`.
        """
        cfg = self.config

        def what(waited_s: float, resends: int, discards: int, stale: int) -> str:
            return (f"no valid POS with ack={seq} (the answer to CMD seq {seq}) for "
                    f"{waited_s:.3f} s (link_timeout_s={cfg.link_timeout_s:g}); CMD resent "
                    f"{resends} times ({self._pacing()}); meanwhile {discards} lines "
                    f"discarded, {stale} stale POS; LEVEL sent")

        def is_ack(m: pr.Message) -> TypeGuard[pr.Pos]:
            return isinstance(m, pr.Pos) and m.ack == seq

        pos, rtt = self._request(line, is_ack, lambda m: isinstance(m, pr.Pos),
                                 cfg.link_timeout_s, what, min_wait_s)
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
        gap (counted by reason).

        The link is dead once ``link_timeout_s`` has passed since the last accepted sample
        (:attr:`silence_since_s`), whoever was silent: the wait ends at that moment, and a
        step that starts after it (the host paused for that long) sends no CMD; either way
        LEVEL and :class:`SerialLinkError` (``link_timeout``)."""
        cfg = self.config
        t_sent = self._clock()
        since = self.silence_since_s if self.silence_since_s is not None else t_sent
        link_deadline = since + cfg.link_timeout_s
        if t_sent >= link_deadline:
            paused = t_sent - (self.last_send_s if self.last_send_s is not None else since)
            self._dead_stream((seq - 1) % pr.SEQ_MODULO, t_sent - since,
                              f"; the host itself sent no CMD for the last {paused:.3f} s (a "
                              f"pause on the host: the plate's watchdog has levelled it), so "
                              f"CMD seq {seq} was not sent")
        self.write(line)
        got: pr.Pos | None = None
        first_discard: pr.Reject | None = None
        saw_stale = False
        for item in self._read_until(min(t_sent + wait_s, link_deadline)):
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
        now = self._clock()
        if got is not None:
            got = self._newest(seq, got)
            self._accepted(now, now - since)
            self._round_trip(now - t_sent)
            self.stats.request_done(0)
            self.stats.add_rtt(now - t_sent)
            return got, now - t_sent
        self.stats.gap(pr.gap_reason(first_discard, saw_stale))
        if now >= link_deadline:
            self._dead_stream(seq, now - since, "")
        return None, now - t_sent

    def _dead_stream(self, seq: int, silent_s: float, detail: str) -> None:
        """Streaming: the link is dead after ``silent_s`` without an accepted sample (``seq``:
        the last CMD sent, ``detail``: appended to the message): LEVEL and
        :class:`SerialLinkError`."""
        self.stats.waited(silent_s)
        self.level()
        limit_s = self.config.link_timeout_s
        raise SerialLinkError(
            self.url, f"no valid POS acking the CMDs sent (streaming; the last sent was seq "
                      f"{seq}) for {silent_s:.3f} s (link_timeout_s={limit_s:g}); "
                      f"{self.stats.predicted_steps} steps predicted through the gaps so far"
                      f"{detail}; LEVEL sent", STOP_LINK_TIMEOUT)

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
