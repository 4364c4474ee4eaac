"""A Gymnasium environment over a serial link to a plate (hardware or the emulator).

The paper's "isomorphic I/O": the same observation and action spaces as
:class:`snnctl.envs.BallOnPlateEnv`, the same velocity observer
(:mod:`snnctl.physics.observer`) and the same decision problem and reward
(:mod:`snnctl.physics.decision`), so any controller runs unchanged. The port is opened with
``serial.serial_for_url(url)``: a device path, ``loop://``, ``socket://host:port`` or a
pseudo-terminal. Faults are handled as ``docs/reference/protocol.md`` (revision 1.1) says:

* a malformed line is discarded and counted per reason (:class:`~.protocol.LinkStats`);
* lock-step: no valid POS within the resend timeout (RTO, from the measured round trips:
  ``rto_min_s`` .. ``rto_max_s``, ``read_timeout_s`` before the first): the CMD is sent again
  with the same seq (the plate answers a resend without advancing), again after every wait
  (backed off per timeout), and at once when the answer arrived damaged
  (``resend_on_discard``, at most once per wait). Only after ``link_timeout_s`` without a
  valid POS is the link dead: LEVEL is sent, the record is saved (``record_path``) and
  :class:`SerialLinkError` names the port, what was missing, for how long and after how many
  resends;
* streaming: a sample that does not come within ``gap_wait_periods`` control periods of the
  step's CMD is a gap: the observer predicts the step's observation from the commands sent
  (:func:`~snnctl.physics.observer.observer_predict`), ``info["predicted"]`` is True (learners
  skip such steps) and the gap is counted; ``link_timeout_s`` without an accepted sample is
  a dead link, as in lock-step, whether the plate or the host (a pause between steps) was
  silent; the wait between a reset and the episode's first step does not count;
* touch = 0 for longer than ``touch_lost_s`` (plate clock): the episode ends as a failure
  (``terminated``, penalty_fail, LEVEL sent);
* ``ERR`` from the plate: LEVEL, record saved, :class:`PlateFaultError`;
* LEVEL and the port closed on every exit: :meth:`close`, the context manager, and any
  exception (including ``KeyboardInterrupt``) raised inside :meth:`reset` / :meth:`step`;
  :meth:`level` for the caller's own exits (the end of its control loop);
* the wire tilt never leaves ``[-limit, limit]`` (:meth:`RigCalibration.wire_tilt_urad`).

Resends (paced by the measured round trip, :class:`~snnctl.hardware.link.ResendTimer`), gaps
by reason, the longest gap, the resend timer's state, LEVELs sent and why the env stopped are
link statistics (:meth:`link_stats`; the runner writes them into ``metrics.json`` under
``link``).

On hardware the true state is unknown, so ``info["pos_m"]`` is the measured position (on a
predicted step the prediction), ``info["vel_m_s"]`` the observer's estimate and
``info["tilt_rad"]`` the commanded tilt. While touch = 0 the last measured position and the
velocity estimate are held (the observer is not updated) and ``info["in_target"]`` is False.

Timing: in lock-step each step sends one CMD and waits for the POS acking it (resending as
above). In streaming the plate sends POS at its own rate; a step sends its CMD (a new seq),
waits up to ``gap_wait_periods`` control periods for the first POS acking it and then takes
the newest buffered one, or predicts (a gap); the observer assumes one control period per
step. A reset waits for a real sample in both timings (resending as in lock-step; in
streaming each send waits at least ``gap_wait_periods`` control periods, the plate's next
sample). The first reset pays the first-call costs of a step (:meth:`SerialPlateEnv.warm_up`)
before it opens the port, so that they never fall between two CMDs.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any, Literal, overload

import gymnasium as gym
import numpy as np

from snnctl import protocol as pr
from snnctl.common.io import atomic_write_json
from snnctl.envs.ball_on_plate import make_params
from snnctl.hardware.config import SerialConfig
from snnctl.hardware.link import (
    NO_SAMPLE,
    RECORD_FIELDS,
    STOP_CLOSED,
    STOP_COMPLETED,
    STOP_ERROR,
    STOP_INTERRUPTED,
    STOP_NO_BALL,
    STOP_REASONS,
    US_PER_S,
    PlateFaultError,  # noqa: F401 (re-exported: the env's fault error, caught by callers)
    PlateLink,
    PortOpenError,
    SerialLinkError,
    _open_port,
    port_time,
)
from snnctl.physics import decision as dp
from snnctl.physics.batch import OBS_POS_BOUND_FACTOR, OBS_VEL_BOUND_M_S, spaces_of
from snnctl.physics.observer import ObserverState, observer_init, observer_predict, observer_update
from snnctl.physics.params import PlantParams

log = logging.getLogger(__name__)


def _stop_reason_of(err: BaseException) -> str:
    """The stop reason (:data:`~snnctl.hardware.link.STOP_REASONS`) of an error raised inside
    :meth:`SerialPlateEnv.reset` / :meth:`SerialPlateEnv.step`."""
    if isinstance(err, (SerialLinkError, PortOpenError)):
        return err.reason
    if isinstance(err, (KeyboardInterrupt, SystemExit)):
        return STOP_INTERRUPTED
    return STOP_ERROR


class SerialPlateEnv(gym.Env):
    """A real (or emulated) ball-on-plate behind a serial port, as a Gymnasium env.

    Args:
        config: the link (:class:`SerialConfig`).
        params: the host's nominal plant parameters: the observer's model, ``max_tilt_rad``
            (actions are fractions of it), ``control_period_s``, ``half_width_m``, ``target_m``.
        decision: the decision problem (regions and rewards).
        port: an already open pyserial-like port (tests); default: ``serial_for_url(url)``
            opened at the first :meth:`reset`.
        clock: monotonic clock in s for the link's timeouts. Default: the port's own
            ``clock`` when it offers one (a co-simulated port such as ``hil://``, whose time
            is simulated: the run is then a function of the seed), else
            :func:`time.monotonic`; tests pass a fake one together with a fake ``port``.
        sleep: how the link sleeps, s. Default: the port's ``sleep`` when it offers one,
            else :func:`time.sleep`; a fake clock's own.
        **kwargs: ``PlantParams`` / ``DecisionParams`` fields, as for ``BallOnPlateEnv``.

    Ending a run: :meth:`level` sends LEVEL (unless LEVEL was the last line sent) and
    records why the run stopped; it never raises and may be called any number of times, so
    the caller calls it the moment its control loop ends, on a normal end
    (``level("completed")``), an error (``level("error")``) or Ctrl-C
    (``level("interrupted")``). :meth:`close` (also the context manager's exit) sends LEVEL
    too, saves the record and closes the port. Every LEVEL written is counted
    (``link_stats()["levels_sent"]``).

    ``link_stats()["stop_reason"]`` says why the env stopped (:data:`~.link.STOP_REASONS`):
    None while it runs (each :meth:`reset` clears it); set by the env itself when it aborts
    (``"link_timeout"``: no valid answer within the link timeout; ``"link_lost"``: the port
    cannot be opened or failed, or the plate speaks another protocol version;
    ``"plate_error"``: ``ERR`` from the plate; ``"no_ball"``: no ball on the screen at reset;
    ``"interrupted"``: Ctrl-C inside :meth:`reset` / :meth:`step`; ``"error"``: anything else
    raised there, e.g. a non-finite action), else by the first :meth:`level` call's
    ``reason`` (``"completed"``, ``"interrupted"``, ``"error"``, ...), else ``"closed"`` by
    :meth:`close`. The env's own reason wins over a later caller's.

    Observation, action, reward, ``terminated`` / ``truncated`` as ``BallOnPlateEnv``.
    ``info`` has ``pos_m`` (measured), ``vel_m_s`` (observed), ``tilt_rad`` and ``cmd_rad``
    (the tilt sent, plate axes), ``t_s`` (plate clock since the episode start), ``state``,
    ``axis_reward``, ``in_target`` (measured position), plus ``touch``, ``seq``, ``rtt_s``
    and ``predicted`` (bool: no sample came this step, the observation is the observer's
    prediction; streaming only — a learner should not learn from such a step).
    """

    metadata = {"render_modes": [], "render_fps": 50}

    def __init__(self, config: SerialConfig | None = None,
                 params: PlantParams | None = None,
                 decision: dp.DecisionParams | None = None, port: Any = None,
                 clock: Callable[[], float] | None = None,
                 sleep: Callable[[float], None] | None = None, **kwargs: Any):
        config = SerialConfig() if config is None else config
        self.config = config
        self.params, self.decision = make_params(kwargs, params, decision)
        self.calibration = config.calibration
        self.observation_space, self.action_space = spaces_of(self.params)
        self.target = np.asarray(self.params.target_m, dtype=np.float64)
        self.gap_wait_s = config.gap_wait_periods * self.params.control_period_s
        """Streaming: how long a step waits for its sample before predicting."""
        self._given_port = port
        self._clock, self._sleep = clock, sleep
        self._warm = False
        """The first-call costs of a step were paid (:meth:`warm_up`)."""
        self.stop_reason: str | None = None
        """Why the env stopped (see the class docstring); None while it runs."""
        self.link: PlateLink | None = None
        self.hello_reply: pr.HelloReply | None = None
        self.seq = pr.ACK_NONE  # the next CMD is seq 0
        self.records: list[tuple] = []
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
        self.lost_since_us: int | None = None
        self.predicted = False
        self.predicted_run = 0
        """Predicted steps since the last sample (streaming gaps)."""
        self.done = True

    @property
    def url(self) -> str:
        return self.config.url

    def link_stats(self) -> dict[str, object]:
        """Link statistics (:meth:`~snnctl.protocol.LinkStats.as_dict`: frames, discards and
        gaps by reason, resends and the most of one request, the longest gap, predicted
        steps, round-trip p50/p99 ms, the resend timer's ``srtt_s``, ``rttvar_s``, ``rto_s``,
        ``levels_sent``) and ``stop_reason`` (class docstring)."""
        stats = (self.link.stats if self.link else pr.LinkStats()).as_dict()
        return {**stats, "stop_reason": self.stop_reason}

    def level(self, reason: str = STOP_COMPLETED) -> bool:
        """Send LEVEL now, unless LEVEL was the last line sent, and record ``reason``
        (:data:`~.link.STOP_REASONS`) as the stop reason unless one is recorded already.

        For the caller the moment its control loop ends (normal end, error or Ctrl-C): it
        never raises for the link (a port that is gone is logged) and may be called again.
        The episode is over (a next step needs a :meth:`reset`). Returns True when LEVEL is
        the last line the plate was sent; False when no port was ever opened or LEVEL could
        not be written. Raises ``ValueError`` for an unknown ``reason``."""
        if reason not in STOP_REASONS:
            raise ValueError(f"reason={reason!r} is unknown; allowed: {STOP_REASONS}")
        if self.stop_reason is None:
            self.stop_reason = reason
        self.done = True
        return self.link.level() if self.link is not None else False

    def warm_up(self) -> None:
        """Pay the first-call costs of a step now: the observer's compiled kernels loaded,
        its Kalman model built for these parameters, SciPy imported (about 1 s in a fresh
        process, nothing after). The first :meth:`reset` does it before it opens the port, so
        that these costs never fall between the first CMD and the next, where they stalled
        the plate; call it earlier to have them before anything else starts."""
        if self._warm:
            return
        zero = np.zeros((1, 2))
        state = observer_update(observer_init(self.params, 1), zero, zero, self.params)
        observer_predict(state, zero, self.params)
        error = np.zeros(2)
        dp.axis_reward(error, error, np.array(False), self.decision)
        dp.discretise(error, error, self.decision)
        self._warm = True

    def _ensure_open(self) -> PlateLink:
        if self.link is not None and not self.link.closed:
            return self.link
        self.warm_up()
        port = self._given_port if self._given_port is not None else _open_port(self.config)
        clock, sleep = port_time(port, self._clock, self._sleep)
        self.link = PlateLink(port, self.config.url, self.config, clock, sleep)
        try:
            reset_input = getattr(port, "reset_input_buffer", None)
            if reset_input is not None:
                reset_input()
            if self.config.handshake:
                self.hello_reply = self.link.hello()
        except BaseException as err:
            self._abort(err)
            raise
        return self.link

    def _open_link(self) -> PlateLink:
        """The link opened by the exchange in progress (none is a bug of the caller)."""
        if self.link is None:
            raise SerialLinkError(self.url, "the link is not open (no exchange was made)")
        return self.link

    # --- one exchange ----------------------------------------------------------------
    @overload
    def _send(self, tilt_rad: np.ndarray, may_gap: Literal[False] = False
              ) -> tuple[pr.Pos, float, np.ndarray, np.ndarray]: ...

    @overload
    def _send(self, tilt_rad: np.ndarray, may_gap: bool
              ) -> tuple[pr.Pos | None, float, np.ndarray, np.ndarray]: ...

    def _send(self, tilt_rad: np.ndarray, may_gap: bool = False
              ) -> tuple[pr.Pos | None, float, np.ndarray, np.ndarray]:
        """Send the tilt as a new CMD; returns (its POS, rtt s, wire tilt, applied tilt).
        ``may_gap`` (streaming steps): the POS is None when no sample came (a gap)."""
        link = self._ensure_open()
        wire, applied = self.calibration.wire_tilt_urad(tilt_rad, self.config.max_tilt_rad)
        self.seq = (self.seq + 1) % pr.SEQ_MODULO
        line = pr.encode_cmd(self.seq, int(wire[0]), int(wire[1]))
        if may_gap:
            pos, rtt = link.sample(self.seq, line, self.gap_wait_s)
        else:
            streaming = self.config.timing == "streaming"
            pos, rtt = link.exchange(self.seq, line, self.gap_wait_s if streaming else 0.0)
        return pos, rtt, wire, applied

    def _take(self, pos: pr.Pos | None, cmd_rad: np.ndarray) -> None:
        """Take a POS (measured position, observer, touch-lost clock), or for None (a gap)
        the observer's prediction from the command sent."""
        self.predicted = pos is None
        if pos is None:
            self.predicted_run += 1
            self._open_link().stats.predicted_steps += 1
            if self.touch:
                self.obs_state = observer_predict(self.obs_state, cmd_rad[None], self.params)
                self.pos_meas = self.obs_state.est[0, :, 0].copy()
            return
        self.predicted_run = 0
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

    def _abort(self, err: BaseException) -> None:
        """LEVEL and save what was recorded (on any error ``err``, which sets the stop
        reason); the episode is over. A port that never opened has recorded nothing: nothing
        is saved."""
        self.done = True
        if self.stop_reason is None:
            self.stop_reason = _stop_reason_of(err)
        if self.link is None:
            return
        self.link.level()
        self._save_if_configured()

    def _resends(self) -> int:
        return self.link.stats.resends if self.link is not None else 0

    # --- gym API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode: zero-tilt CMDs until the ball is on the screen.

        Raises :class:`SerialLinkError` when the ball is not on the screen within
        ``reset_wait_s`` (plate clock) or the link fails.
        """
        super().reset(seed=seed)
        self.stop_reason = None
        try:
            self._reset_state()
            self.episode += 1
            resends0 = self._resends()
            zero = np.zeros(2)
            pos, rtt, wire, applied = self._send(zero)
            start_us = pos.t_us
            while not pos.touch:
                waited = ((pos.t_us - start_us) % pr.T_US_MODULO) / US_PER_S
                if waited > self.config.reset_wait_s:
                    raise SerialLinkError(self.url, f"no ball on the touch screen (touch=0) "
                                                    f"for {waited:.2f} s at reset",
                                          STOP_NO_BALL)
                pos, rtt, wire, applied = self._send(zero)
            self.t0_us = pos.t_us
            self._take(pos, applied)
            self.prev_error = self.pos_meas - self.target
            self.last_cmd = applied
            self.done = False
            self._record(pos, wire, rtt, np.zeros(2), self._resends() - resends0)
            # The reset's zero-tilt CMD left the plate level: until the first step the
            # silence is the host's, not the link's (streaming's link timeout).
            self._open_link().defer_silence_clock()
        except BaseException as err:
            self._abort(err)
            raise
        return self._observation(), self._info(np.zeros(2), rtt)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(a)):
            err = ValueError(f"action={action!r} must be finite")
            self._abort(err)
            raise err
        if self.done:
            raise RuntimeError("step() called before reset() or after the episode ended")
        try:
            resends0 = self._resends()
            cmd = np.clip(a, -1.0, 1.0) * self.params.max_tilt_rad
            streaming = self.config.timing == "streaming"
            pos, rtt, wire, applied = self._send(cmd, may_gap=streaming)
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
                self._open_link().level()
            self._record(pos, wire, rtt, axis_reward, self._resends() - resends0)
        except BaseException as err:
            self._abort(err)
            raise
        return (self._observation(), float(axis_reward.sum()), bool(failed), bool(truncated),
                self._info(axis_reward, rtt))

    def _observation(self) -> np.ndarray:
        bound = OBS_POS_BOUND_FACTOR * self.params.half_width_m
        pos = np.clip(self.pos_meas, -bound, bound)
        vel = np.clip(self.obs_state.est[0, :, 1], -OBS_VEL_BOUND_M_S, OBS_VEL_BOUND_M_S)
        return np.concatenate([pos, vel]).astype(np.float32)

    def _info(self, axis_reward: np.ndarray, rtt: float) -> dict[str, Any]:
        error = self.pos_meas - self.target
        vel = self.obs_state.est[0, :, 1].copy()
        plate_s = ((self.t_us - self.t0_us) % pr.T_US_MODULO) / US_PER_S
        return {
            "pos_m": self.pos_meas.copy(),
            "vel_m_s": vel,
            "tilt_rad": self.last_cmd.copy(),
            "cmd_rad": self.last_cmd.copy(),
            "t_s": plate_s + self.predicted_run * self.params.control_period_s,
            "state": dp.discretise(error, vel, self.decision),
            "axis_reward": np.asarray(axis_reward, dtype=np.float64),
            "in_target": bool(self.touch and np.all(np.abs(error) <= self.decision.d_target_m)),
            "touch": self.touch,
            "seq": self.seq,
            "rtt_s": rtt,
            "predicted": self.predicted,
        }

    # --- record ----------------------------------------------------------------------
    def _record(self, pos: pr.Pos | None, wire: np.ndarray, rtt: float, reward: np.ndarray,
                resends: int) -> None:
        vel = self.obs_state.est[0, :, 1]
        ack, t_us = (NO_SAMPLE, NO_SAMPLE) if pos is None else (pos.ack, pos.t_us)
        self.records.append((self.episode, self.steps, self.seq, ack, t_us, int(self.touch),
                             float(self.pos_meas[0]), float(self.pos_meas[1]), float(vel[0]),
                             float(vel[1]), float(self.last_cmd[0]), float(self.last_cmd[1]),
                             int(wire[0]), int(wire[1]), rtt, float(reward[0]),
                             float(reward[1]), int(resends), int(pos is None)))

    def record_dict(self) -> dict[str, Any]:
        """Everything recorded so far: columns of :data:`RECORD_FIELDS` and the link stats."""
        cols: Sequence[Sequence[Any]] = (list(zip(*self.records)) if self.records
                                         else [[] for _ in RECORD_FIELDS])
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
        """LEVEL, save the record (``record_path``), close the port; the stop reason is
        ``"closed"`` unless one was recorded. Idempotent, never raises for the link."""
        if self.stop_reason is None:
            self.stop_reason = STOP_CLOSED
        if self.link is not None and not self.link.closed:
            self.link.close()
            self._save_if_configured()
        self.done = True

    def __enter__(self) -> SerialPlateEnv:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()
