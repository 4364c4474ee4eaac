"""A Gymnasium environment over a serial link to a plate (hardware or the emulator).

The paper's "isomorphic I/O": the same observation and action spaces as
:class:`snnctl.envs.BallOnPlateEnv`, the same velocity observer
(:mod:`snnctl.envs.observer`) and the same decision problem and reward
(:mod:`snnctl.envs.decision`), so any controller runs unchanged. The port is opened with
``serial.serial_for_url(url)``: a device path, ``loop://``, ``socket://host:port`` or a
pseudo-terminal. Faults are handled as ``shared/spec/protocol.md`` says:

* a malformed line is discarded and counted per reason (:class:`~.protocol.LinkStats`);
* no valid POS within ``read_timeout_s``: the CMD is sent once more; if again nothing, LEVEL
  is sent, the record is saved (``record_path``) and :class:`SerialLinkError` names the port,
  what was missing and after how long;
* touch = 0 for longer than ``touch_lost_s`` (plate clock): the episode ends as a failure
  (``terminated``, penalty_fail, LEVEL sent);
* ``ERR`` from the plate: LEVEL, record saved, :class:`PlateFaultError`;
* LEVEL and the port closed on every exit: :meth:`close`, the context manager, and any
  exception (including ``KeyboardInterrupt``) raised inside :meth:`reset` / :meth:`step`;
* the wire tilt never leaves ``[-limit, limit]`` (:meth:`RigCalibration.wire_tilt_urad`).

On hardware the true state is unknown, so ``info["pos_m"]`` is the measured position,
``info["vel_m_s"]`` the observer's estimate and ``info["tilt_rad"]`` the commanded tilt.
While touch = 0 the last measured position and the velocity estimate are held (the observer
is not updated) and ``info["in_target"]`` is False.

Timing: in lock-step each step sends one CMD and waits for the POS acking it. In streaming
the plate sends POS at its own rate; a step sends its CMD, waits for the first POS acking it
and then takes the newest buffered one; the observer assumes one control period per step.
"""

from __future__ import annotations

import logging
import time
from typing import Any, Dict, List, Optional, Tuple

import gymnasium as gym
import numpy as np

from ..envs import decision as dp
from ..envs.ball_on_plate import OBS_POS_BOUND_FACTOR, OBS_VEL_BOUND_M_S, _spaces, make_params
from ..envs.observer import ObserverState, observer_init, observer_update
from ..envs.params import PlantParams
from ..io import atomic_write_json
from . import protocol as pr
from .config import SerialConfig

log = logging.getLogger(__name__)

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
RECORD_FIELDS = ("episode", "step", "seq", "ack", "t_us", "touch", "x_m", "y_m", "vx_m_s", "vy_m_s",
                 "cmd_x_rad", "cmd_y_rad", "wire_x_urad", "wire_y_urad", "rtt_s",
                 "reward_x", "reward_y")
"""Columns of the step record (one row per step)."""


class SerialLinkError(RuntimeError):
    """The link to the plate failed; the message names the port and what was missing."""

    def __init__(self, port: str, message: str):
        super().__init__(f"serial port {port}: {message}")
        self.port = port


class PlateFaultError(SerialLinkError):
    """The plate reported ``ERR``."""


def _open_port(config: SerialConfig):
    import serial

    try:
        port = serial.serial_for_url(config.url, baudrate=config.baudrate,
                                     timeout=config.read_timeout_s,
                                     write_timeout=WRITE_TIMEOUT_S)
    except (serial.SerialException, OSError, ValueError) as err:
        raise SerialLinkError(config.url, f"cannot open: {err}") from err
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
        self._timeout = getattr(port, "timeout", None)
        self.closed = False
        self.is_level = False
        """LEVEL was the last line sent (a second LEVEL would add nothing)."""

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

    def _read_until(self, deadline: float):
        """Yield valid messages (plate -> host) until ``deadline`` (monotonic s)."""
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            if self._timeout is None or abs(self._timeout - remaining) > TIMEOUT_RESOLUTION_S:
                self.port.timeout = remaining
                self._timeout = remaining
            try:
                waiting = self.port.in_waiting
                data = self.port.read(waiting if waiting > 0 else 1)
            except Exception as err:
                raise self._fail("link lost while reading", err) from err
            if not data:
                continue
            for item in self.splitter.feed(data):
                if isinstance(item, pr.Reject):
                    self._discard(item, b"")
                    continue
                msg, reason = pr.try_parse(item, pr.TO_HOST)
                if msg is None:
                    self._discard(reason, item)
                    continue
                self.stats.frames_received += 1
                yield msg

    def _discard(self, reason: pr.Reject, line: bytes) -> None:
        self.stats.discard(reason)
        log.info("serial port %s: discarded line (%s): %r", self.url, reason.value, line)

    def _drain(self) -> List[pr.Message]:
        """Messages already buffered, without waiting."""
        out = []
        try:
            waiting = self.port.in_waiting
        except Exception as err:
            raise self._fail("link lost while reading", err) from err
        if waiting:
            for msg in self._read_until(time.monotonic() + DRAIN_WAIT_S):
                out.append(msg)
                if not self.port.in_waiting:
                    break
        return out

    def _on_err(self, msg: pr.Err) -> None:
        self.stats.errors_from_plate += 1
        self.level()
        raise PlateFaultError(self.url, f"plate reported ERR {msg.code}: {msg.text}")

    # --- exchanges -------------------------------------------------------------------
    def hello(self) -> pr.HelloReply:
        """HELLO handshake (one resend); requires protocol version 1."""
        for attempt in range(2):
            self.write(pr.HELLO_LINE)
            deadline = time.monotonic() + self.config.hello_timeout_s
            for msg in self._read_until(deadline):
                if isinstance(msg, pr.HelloReply):
                    if msg.version != pr.PROTOCOL_VERSION:
                        raise SerialLinkError(self.url, f"plate speaks protocol "
                                                        f"{msg.version}, not "
                                                        f"{pr.PROTOCOL_VERSION}")
                    return msg
                if isinstance(msg, pr.Err):
                    self._on_err(msg)
            self.stats.timeouts += 1
            if attempt == 0:
                self.stats.resends += 1
        self.level()
        raise SerialLinkError(self.url, f"no HELLO answer within {self.config.hello_timeout_s}"
                                        " s, after one resend")

    def exchange(self, seq: int, line: bytes) -> Tuple[pr.Pos, float]:
        """Send CMD ``line`` with ``seq``; return (the POS acking it, round-trip s).

        Lock-step: the first POS with ``ack == seq``. Streaming: the newest buffered one.
        One resend on timeout; then LEVEL and :class:`SerialLinkError`.
        """
        streaming = self.config.timing == "streaming"
        t_start = time.monotonic()
        for attempt in range(2):
            t_sent = time.monotonic()
            self.write(line)
            got: Optional[pr.Pos] = None
            for msg in self._read_until(t_sent + self.config.read_timeout_s):
                if isinstance(msg, pr.Pos):
                    if msg.ack == seq:
                        got = msg
                        break
                    self.stats.stale += 1
                elif isinstance(msg, pr.Err):
                    self._on_err(msg)
            if got is not None:
                rtt = time.monotonic() - t_sent
                if streaming:
                    for msg in self._drain():
                        if isinstance(msg, pr.Pos) and msg.ack == seq:
                            got = msg
                        elif isinstance(msg, pr.Err):
                            self._on_err(msg)
                self.stats.add_rtt(rtt)
                return got, rtt
            self.stats.timeouts += 1
            if attempt == 0:
                self.stats.resends += 1
                log.warning("serial port %s: no POS ack=%d within %.3f s; resending", self.url,
                            seq, self.config.read_timeout_s)
        waited = time.monotonic() - t_start
        self.level()
        raise SerialLinkError(
            self.url, f"no valid POS with ack={seq} (answer to CMD seq {seq}) within "
                      f"{self.config.read_timeout_s:g} s, twice (CMD resent once); "
                      f"{waited:.3f} s without an answer; LEVEL sent")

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


class SerialPlateEnv(gym.Env):
    """A real (or emulated) ball-on-plate behind a serial port, as a Gymnasium env.

    Args:
        config: the link (:class:`SerialConfig`).
        params: the host's nominal plant parameters: the observer's model, ``max_tilt_rad``
            (actions are fractions of it), ``control_period_s``, ``half_width_m``, ``target_m``.
        decision: the decision problem (regions and rewards).
        port: an already open pyserial-like port (tests); default: ``serial_for_url(url)``
            opened at the first :meth:`reset`.
        **kwargs: ``PlantParams`` / ``DecisionParams`` fields, as for ``BallOnPlateEnv``.

    Observation, action, reward, ``terminated`` / ``truncated`` as ``BallOnPlateEnv``.
    ``info`` has ``pos_m`` (measured), ``vel_m_s`` (observed), ``tilt_rad`` and ``cmd_rad``
    (the tilt sent, plate axes), ``t_s`` (plate clock since the episode start), ``state``,
    ``axis_reward``, ``in_target`` (measured position), plus ``touch``, ``seq``, ``rtt_s``.
    """

    metadata = {"render_modes": [], "render_fps": 50}

    def __init__(self, config: SerialConfig = SerialConfig(),
                 params: Optional[PlantParams] = None,
                 decision: Optional[dp.DecisionParams] = None, port: Any = None,
                 **kwargs: Any):
        self.config = config
        self.params, self.decision = make_params(kwargs, params, decision)
        self.calibration = config.calibration
        self.observation_space, self.action_space = _spaces(self.params)
        self.target = np.asarray(self.params.target_m, dtype=np.float64)
        self._given_port = port
        self.link: Optional[PlateLink] = None
        self.hello_reply: Optional[pr.HelloReply] = None
        self.seq = pr.ACK_NONE  # the next CMD is seq 0
        self.records: List[Tuple] = []
        self.episode = -1
        self._reset_state()

    # --- state -------------------------------------------------------------------------
    def _reset_state(self) -> None:
        self.obs_state: ObserverState = observer_init(self.params, 1)
        self.pos_meas = np.zeros(2)
        self.prev_error = np.zeros(2)
        self.last_cmd = np.zeros(2)
        self.steps = 0
        self.t0_us = 0
        self.t_us = 0
        self.touch = True
        self.lost_since_us: Optional[int] = None
        self.done = True

    @property
    def url(self) -> str:
        return self.config.url

    def link_stats(self) -> Dict[str, object]:
        """Link statistics (frames, discards by reason, resends, round-trip p50/p99 ms)."""
        return (self.link.stats if self.link else pr.LinkStats()).as_dict()

    def _ensure_open(self) -> PlateLink:
        if self.link is not None and not self.link.closed:
            return self.link
        port = self._given_port if self._given_port is not None else _open_port(self.config)
        self.link = PlateLink(port, self.config.url, self.config)
        try:
            reset_input = getattr(port, "reset_input_buffer", None)
            if reset_input is not None:
                reset_input()
            if self.config.handshake:
                self.hello_reply = self.link.hello()
        except BaseException:
            self._abort()
            raise
        return self.link

    # --- one exchange ----------------------------------------------------------------
    def _send(self, tilt_rad: np.ndarray) -> Tuple[pr.Pos, float, np.ndarray, np.ndarray]:
        link = self._ensure_open()
        wire, applied = self.calibration.wire_tilt_urad(tilt_rad, self.config.max_tilt_rad)
        self.seq = (self.seq + 1) % pr.SEQ_MODULO
        line = pr.encode_cmd(self.seq, int(wire[0]), int(wire[1]))
        pos, rtt = link.exchange(self.seq, line)
        return pos, rtt, wire, applied

    def _take(self, pos: pr.Pos, cmd_rad: np.ndarray) -> None:
        """Take a POS: measured position, observer, touch-lost clock."""
        self.t_us = pos.t_us
        self.touch = bool(pos.touch)
        if pos.touch:
            self.pos_meas = self.calibration.position_m(pos.x_um, pos.y_um)
            self.obs_state = observer_update(self.obs_state, self.pos_meas[None],
                                             cmd_rad[None], self.params)
            self.lost_since_us = None
        elif self.lost_since_us is None:
            self.lost_since_us = pos.t_us

    def _lost_s(self) -> float:
        if self.lost_since_us is None:
            return 0.0
        return ((self.t_us - self.lost_since_us) % pr.T_US_MODULO) / US_PER_S

    def _abort(self) -> None:
        """LEVEL and save what was recorded (on any error); the episode is over."""
        self.done = True
        if self.link is not None:
            self.link.level()
        self._save_if_configured()

    # --- gym API -----------------------------------------------------------------------
    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        """Start an episode: zero-tilt CMDs until the ball is on the screen.

        Raises :class:`SerialLinkError` when the ball is not on the screen within
        ``reset_wait_s`` (plate clock) or the link fails.
        """
        super().reset(seed=seed)
        try:
            self._reset_state()
            self.episode += 1
            zero = np.zeros(2)
            pos, rtt, wire, applied = self._send(zero)
            start_us = pos.t_us
            while not pos.touch:
                waited = ((pos.t_us - start_us) % pr.T_US_MODULO) / US_PER_S
                if waited > self.config.reset_wait_s:
                    raise SerialLinkError(self.url, f"no ball on the touch screen (touch=0) "
                                                    f"for {waited:.2f} s at reset")
                pos, rtt, wire, applied = self._send(zero)
            self.t0_us = pos.t_us
            self._take(pos, applied)
            self.prev_error = self.pos_meas - self.target
            self.last_cmd = applied
            self.done = False
            self._record(pos, wire, rtt, np.zeros(2))
        except BaseException:
            self._abort()
            raise
        return self._observation(), self._info(np.zeros(2), rtt)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(a)):
            self._abort()
            raise ValueError(f"action={action!r} must be finite")
        if self.done:
            raise RuntimeError("step() called before reset() or after the episode ended")
        try:
            cmd = np.clip(a, -1.0, 1.0) * self.params.max_tilt_rad
            pos, rtt, wire, applied = self._send(cmd)
            self._take(pos, applied)
            self.last_cmd = applied
            self.steps += 1
            failed = self._lost_s() > self.config.touch_lost_s
            error = self.pos_meas - self.target
            axis_reward = dp.axis_reward(self.prev_error, error, np.array(failed),
                                         self.decision)
            self.prev_error = error
            truncated = (self.steps >= self.config.max_episode_steps) and not failed
            if failed:
                log.warning("serial port %s: touch lost for %.3f s > touch_lost_s=%g: the "
                            "ball left the plate; episode ends", self.url, self._lost_s(),
                            self.config.touch_lost_s)
            if failed or truncated:
                self.done = True
                self.link.level()
            self._record(pos, wire, rtt, axis_reward)
        except BaseException:
            self._abort()
            raise
        return (self._observation(), float(axis_reward.sum()), bool(failed), bool(truncated),
                self._info(axis_reward, rtt))

    def _observation(self) -> np.ndarray:
        bound = OBS_POS_BOUND_FACTOR * self.params.half_width_m
        pos = np.clip(self.pos_meas, -bound, bound)
        vel = np.clip(self.obs_state.est[0, :, 1], -OBS_VEL_BOUND_M_S, OBS_VEL_BOUND_M_S)
        return np.concatenate([pos, vel]).astype(np.float32)

    def _info(self, axis_reward: np.ndarray, rtt: float) -> Dict[str, Any]:
        error = self.pos_meas - self.target
        vel = self.obs_state.est[0, :, 1].copy()
        return {
            "pos_m": self.pos_meas.copy(),
            "vel_m_s": vel,
            "tilt_rad": self.last_cmd.copy(),
            "cmd_rad": self.last_cmd.copy(),
            "t_s": ((self.t_us - self.t0_us) % pr.T_US_MODULO) / US_PER_S,
            "state": dp.discretise(error, vel, self.decision),
            "axis_reward": np.asarray(axis_reward, dtype=np.float64),
            "in_target": bool(self.touch and np.all(np.abs(error) <= self.decision.d_target_m)),
            "touch": self.touch,
            "seq": self.seq,
            "rtt_s": rtt,
        }

    # --- record ----------------------------------------------------------------------
    def _record(self, pos: pr.Pos, wire: np.ndarray, rtt: float, reward: np.ndarray) -> None:
        vel = self.obs_state.est[0, :, 1]
        self.records.append((self.episode, self.steps, self.seq, pos.ack, pos.t_us, pos.touch,
                             float(self.pos_meas[0]), float(self.pos_meas[1]), float(vel[0]),
                             float(vel[1]), float(self.last_cmd[0]), float(self.last_cmd[1]),
                             int(wire[0]), int(wire[1]), rtt, float(reward[0]),
                             float(reward[1])))

    def record_dict(self) -> Dict[str, Any]:
        """Everything recorded so far: columns of :data:`RECORD_FIELDS` and the link stats."""
        cols = list(zip(*self.records)) if self.records else [[] for _ in RECORD_FIELDS]
        return {"url": self.url, "timing": self.config.timing, "rig": self.config.rig,
                "link": self.link_stats(),
                "steps": {name: list(col) for name, col in zip(RECORD_FIELDS, cols)}}

    def save_record(self, path: str) -> None:
        """Write :meth:`record_dict` as JSON (atomically)."""
        atomic_write_json(path, self.record_dict())

    def _save_if_configured(self) -> None:
        if self.config.record_path:
            try:
                self.save_record(self.config.record_path)
            except OSError as err:
                log.error("could not save the serial record to %s: %s",
                          self.config.record_path, err)

    # --- exit paths ------------------------------------------------------------------
    def close(self) -> None:
        """LEVEL, save the record (``record_path``), close the port. Idempotent."""
        if self.link is not None and not self.link.closed:
            self.link.close()
            self._save_if_configured()
        self.done = True

    def __enter__(self) -> "SerialPlateEnv":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()
