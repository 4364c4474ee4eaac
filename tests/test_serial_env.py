"""The serial env: isomorphic to the simulated env, fault handling, and end to end over a real
pseudo-terminal with the emulator as a subprocess."""

import json
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import register_kind, restored
from hypothesis import given, settings
from hypothesis import strategies as st

from snnctl import protocol as pr
from snnctl.controllers.region_policy import RegionPolicyController
from snnctl.envs import BallOnPlateEnv, DecisionParams, PlantParams
from snnctl.hardware import RigCalibration, SerialConfig, SerialLinkError, SerialPlateEnv
from snnctl.hardware.emulator import EmulatorConfig, InProcessPort, PlateEmulator
from snnctl.hardware.serial_env import PlateFaultError
from snnctl.plants.plate import SERIAL_RECORD_FILE

PLANT = PlantParams()
DEC = DecisionParams()
SUBPROCESS_TIMEOUT_S = 60


def in_process(plant=PLANT, config=None, **emu_kw):
    config = SerialConfig() if config is None else config
    events = []
    emu = PlateEmulator(plant, EmulatorConfig(**emu_kw), events.append)
    port = InProcessPort(emu)
    env = SerialPlateEnv(config, params=PLANT, decision=DEC, port=port)
    return env, emu, port, events


class FakeClock:
    """A monotonic clock (s) that moves only when the code under test sleeps (or the test
    does): a run over it is deterministic and takes no wall time."""

    def __init__(self, start_s=100.0):
        self.now_s = start_s

    def __call__(self):
        return self.now_s

    def sleep(self, seconds):
        self.now_s += max(float(seconds), 0.0)


TRANSIT_S = 0.001
"""The round trip of :class:`TransitPort`: a pseudo-terminal's, about 1 ms."""


class TransitPort(InProcessPort):
    """The in-process port on a fake clock whose every write takes ``transit_s`` before the
    plate has it (its answer is then there at once): a round trip of ``transit_s``."""

    def __init__(self, emulator, clock, transit_s=TRANSIT_S):
        super().__init__(emulator, clock=clock, sleep=clock.sleep)
        self.transit_s = transit_s
        self.sent = []
        """(clock s, line) of every write."""

    def write(self, data):
        self.sent.append((self._clock(), bytes(data)))
        self._sleep(self.transit_s)
        return super().write(data)


def fake_time(plant=PLANT, config=None, transit_s=TRANSIT_S, **emu_kw):
    """(env, emulator, port, events, clock): the serial env and the emulator in process on a
    fake clock (deterministic, no wall time)."""
    config = SerialConfig() if config is None else config
    clock = FakeClock()
    events = []
    emu = PlateEmulator(plant, EmulatorConfig(**emu_kw), events.append)
    port = TransitPort(emu, clock, transit_s)
    env = SerialPlateEnv(config, params=PLANT, decision=DEC, port=port, clock=clock,
                         sleep=clock.sleep)
    return env, emu, port, events, clock


def run(env, ctl, steps):
    obs, info = env.reset(seed=0)
    infos = [info]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(ctl.predict(obs)[0])
        infos.append(info)
        if term or trunc:
            return infos, term
    return infos, False


# --- in process ---------------------------------------------------------------------------
def test_same_spaces_and_same_observations_as_the_simulated_env():
    """Isomorphic I/O: with the emulator's plant equal to the simulator's, the serial env
    sees the same observations and rewards as BallOnPlateEnv, step for step."""
    plant = PLANT.replace(pos_noise_std_m=0.0, pos_quant_m=1e-6, init_pos_m=(0.06, -0.03))
    sim = BallOnPlateEnv(params=plant, decision=DEC)
    emu = PlateEmulator(plant, EmulatorConfig())
    env = SerialPlateEnv(SerialConfig(), params=plant, decision=DEC, port=InProcessPort(emu))
    assert env.observation_space == sim.observation_space
    assert env.action_space == sim.action_space
    ctl = RegionPolicyController(plant, DEC)
    o_sim, i_sim = sim.reset(seed=0)
    o_ser, i_ser = env.reset(seed=0)
    np.testing.assert_allclose(o_ser, o_sim, atol=1e-7)
    assert set(i_sim) <= set(i_ser)
    for _ in range(300):
        a = ctl.predict(o_sim)[0]
        o_sim, r_sim, *_ , i_sim = sim.step(a)
        o_ser, r_ser, *_, i_ser = env.step(a)
        np.testing.assert_allclose(o_ser, o_sim, atol=1e-6)
        assert r_ser == pytest.approx(r_sim)
        np.testing.assert_array_equal(i_ser["state"], i_sim["state"])
    env.close()


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=2, max_size=2),
       st.floats(1e-3, 0.2), st.floats(1e-3, 0.2), st.floats(-9e-4, 9e-4))
def test_wire_tilt_never_exceeds_the_limits(tilt, host_limit, servo_limit, trim):
    cal = RigCalibration(servo_limit_rad=(servo_limit, 0.1), tilt_trim_rad=(trim, 0.0),
                         tilt_sign=(-1, 1))
    wire, _ = cal.wire_tilt_urad(np.array(tilt), host_limit)
    limit_urad = np.minimum(host_limit, [servo_limit, 0.1]) * 1e6
    assert np.all(np.abs(wire) <= limit_urad)


def test_controller_output_is_clipped_before_it_leaves_the_host():
    config = SerialConfig(max_tilt_rad=0.02)
    env, emu, port, events = in_process(config=config)
    env.reset(seed=0)
    for a in ([1.0, -1.0], [5.0, -7.0], [0.1, 0.3]):
        env.step(np.array(a))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    cmds = [e for e in events if e["ev"] == "cmd"]
    assert [(c["tx_urad"], c["ty_urad"]) for c in cmds[1:]] == [
        (20000, -20000), (20000, -20000), (10000, 20000)]
    assert events[-1]["ev"] == "level"  # the bad action sent LEVEL


def test_rig_calibration_maps_raw_touch_units_to_metres():
    cal = RigCalibration(touch_m_per_unit=(0.001, 0.002), touch_centre=(400, 240),
                         touch_sign=(1, -1))
    np.testing.assert_allclose(cal.position_m(410, 230), [0.01, 0.02])
    with pytest.raises(ValueError, match="touch_sign"):
        RigCalibration(touch_sign=(1, 0.5))
    with pytest.raises(ValueError, match="rig="):
        SerialConfig(rig="nope")
    with pytest.raises(ValueError, match="timing="):
        SerialConfig(timing="sometimes")


def test_touch_lost_longer_than_the_limit_ends_the_episode_as_a_failure():
    config = SerialConfig(touch_lost_s=0.5)
    ctl = RegionPolicyController(PLANT, DEC)
    # A short loss (10 frames = 0.2 s) is ridden out.
    env, *_ = in_process(config=config, touch_loss_after=50, touch_loss_frames=10)
    infos, failed = run(env, ctl, 200)
    assert not failed and len(infos) == 201
    assert sum(not i["touch"] for i in infos) == 10
    # A long one (0.5 s) ends the episode, with penalty_fail on both axes and LEVEL sent.
    env, emu, port, events = in_process(config=config, touch_loss_after=50,
                                        touch_loss_frames=100)
    infos, failed = run(env, ctl, 200)
    assert failed
    lost_steps = sum(not i["touch"] for i in infos)
    assert lost_steps == 27  # first lost frame + 0.5 s (25 periods) + one beyond
    np.testing.assert_array_equal(infos[-1]["axis_reward"], [-DEC.penalty_fail] * 2)
    assert events[-1]["ev"] == "level"
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))


def test_ball_leaving_the_plate_is_a_failure_not_a_crash():
    plant = PLANT.replace(init_pos_m=(0.09, 0.0))
    env, emu, port, events = in_process(plant=plant)
    env.reset(seed=0)
    for _ in range(500):
        obs, r, term, trunc, info = env.step(np.array([1.0, 0.0]))  # push it off
        if term:
            break
    assert term and not info["touch"] and emu.state.failed[0]


def test_plate_error_goes_safe_and_raises(tmp_path):
    config = SerialConfig(record_path=str(tmp_path / "rec.json"))
    env, emu, port, events = in_process(config=config)
    env.reset(seed=0)
    env.step(np.zeros(2))
    port.inject(pr.encode(pr.Err(7, "servo x stalled")))
    with pytest.raises(PlateFaultError, match="ERR 7: servo x stalled"):
        env.step(np.zeros(2))
    assert events[-1]["ev"] == "level"
    assert len(json.loads((tmp_path / "rec.json").read_text())["steps"]["seq"]) == 2


def test_echoing_line_resends_until_the_link_timeout_without_a_storm(tmp_path):
    """Over loop:// nobody answers: the host reads its own CMD back (unknown type), a
    discarded line. Each one could trigger an at-once resend; at most one per wait does, so
    the echo cannot start a resend storm (no round trip is ever measured: the waits start
    at read_timeout_s and back off). After link_timeout_s: LEVEL, the record saved, and an
    error naming the port, the seq, how long and how many resends."""
    record = tmp_path / "record.json"
    config = SerialConfig(url="loop://", handshake=False, read_timeout_s=0.02,
                          link_timeout_s=0.1, record_path=str(record))
    env = SerialPlateEnv(config, params=PLANT, decision=DEC)
    t0 = time.monotonic()
    with pytest.raises(SerialLinkError, match=r"serial port loop://: no valid POS with "
                                              r"ack=0 \(the answer to CMD seq 0\) for "
                                              r"0\.1\d\d s \(link_timeout_s=0\.1\); CMD "
                                              r"resent (\d+) times") as err:
        env.reset(seed=0)
    assert time.monotonic() - t0 < 1.0  # (LEVEL waits up to 0.5 s for loop:// to drain)
    assert err.value.port == "loop://"
    stats = env.link_stats()
    resends = int(re.search(r"resent (\d+) times", str(err.value)).group(1))
    assert stats["resends"] == resends
    # The timed sends after 0, 0.02, 0.06 s (waits 20, 40, 80 ms), at most one early resend
    # besides each: 3 to 6 sends.
    assert 3 <= resends + 1 <= 6
    assert stats["discards"]["unknown_type"] == resends + 1  # every CMD line echoed back
    assert stats["gaps"]["unknown_type"] == resends + 1 == stats["gaps_total"]
    assert stats["levels_sent"] == 1
    assert env.link.port.read(100) == pr.LEVEL_LINE  # LEVEL was the last thing sent
    assert json.loads(record.read_text())["link"]["resends"] == resends
    env.close()


def test_silent_plate_resends_paced_by_the_rto_until_the_link_timeout(tmp_path):
    """No answer -> the same CMD again, paced by the measured round trip: on a 1 ms round
    trip the RTO is its floor (5 ms), backed off x2 per timeout up to x4: sends after 0, 5,
    15, 35, 55, ... 495 ms. The error comes after link_timeout_s, not after one resend, and
    says what was missing. (A fake clock: exact and no wall time.)"""
    record = tmp_path / "record.json"
    config = SerialConfig(record_path=str(record))
    env, emu, port, events, clock = fake_time(config=config, stall_after=6, stall_s=60.0)
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(2))
    t0 = clock()
    with pytest.raises(SerialLinkError, match=r"no valid POS with ack=6 .* for 0\.500 s "
                                              r"\(link_timeout_s=0\.5\); CMD resent 26 "
                                              r"times \(resend timeout 5\.0 ms, backed off "
                                              r"x2 up to x4 and 0\.1 s\); meanwhile 0 lines "
                                              r"discarded, 0 stale POS; LEVEL sent"):
        env.step(np.zeros(2))
    assert clock() - t0 == pytest.approx(config.link_timeout_s + TRANSIT_S)  # (+ the LEVEL)
    cmds = [e for e in events if e["ev"] == "cmd"]
    sent6 = [c for c in cmds if c["seq"] == 6]
    stats = env.link_stats()
    assert len(sent6) == 27 == stats["resends"] + 1 == stats["max_consecutive_resends"] + 1
    assert len({(c["tx_urad"], c["ty_urad"]) for c in sent6}) == 1
    sends_s = [t for t, line in port.sent if line.startswith(b"$CMD,6,")]
    np.testing.assert_allclose(np.diff(sends_s) * 1e3, [5, 10] + [20] * 24, atol=1e-6)
    assert stats["gaps"]["silent"] == len(sent6) and stats["longest_gap_s"] >= 0.5
    assert stats["rto_s"] == config.rto_min_s and stats["srtt_s"] == pytest.approx(TRANSIT_S)
    assert stats["stop_reason"] == "link_timeout" and stats["levels_sent"] == 1
    assert events[-1]["ev"] == "level"
    saved = json.loads(record.read_text())
    assert saved["steps"]["seq"] == list(range(6))  # every step up to the last valid POS
    assert saved["link"]["resends"] == stats["resends"]


def test_lines_read_with_the_answer_are_kept_for_the_next_exchange():
    """The answer, a late copy of it and the first half of another line arrive in one read:
    the host takes the answer, and the rest is neither lost nor miscounted — the copy is
    counted stale at the next exchange and the half line joins its second half."""
    class Chunky(InProcessPort):
        def write(self, data):
            seq = pr.parse_line(data, pr.TO_PLATE).seq if data.startswith(b"$CMD") else None
            if seq == 3:
                self._out += late[half:]
            n = super().write(data)
            if seq == 2:
                self._out += self._out + late[:half]  # the answer twice, half a third line
            return n

    late = pr.encode_pos(2, 0, 0, 0, 1)
    half = len(late) // 2
    emu = PlateEmulator(PLANT, EmulatorConfig())
    env = SerialPlateEnv(SerialConfig(), params=PLANT, decision=DEC, port=Chunky(emu))
    env.reset(seed=0)
    for _ in range(4):
        env.step(np.zeros(2))
    stats = env.link_stats()
    assert stats["stale"] == 2 and stats["discards_total"] == 0 and stats["resends"] == 0
    assert env.record_dict()["steps"]["ack"] == [0, 1, 2, 3, 4]


def test_handshake_failure_names_the_port():
    config = SerialConfig(url="loop://", hello_timeout_s=0.05, read_timeout_s=0.01)
    env = SerialPlateEnv(config, params=PLANT, decision=DEC)
    with pytest.raises(SerialLinkError, match=r"loop://: no HELLO answer within 0\.0\d\d s "
                                              r"\(hello_timeout_s=0\.05\); HELLO resent"):
        env.reset()
    assert env.link_stats()["resends"] >= 3


def test_serial_config_link_timeouts_are_checked():
    with pytest.raises(ValueError, match=r"link_timeout_s=0\.05 must be >= rto_max_s=0\.1"):
        SerialConfig(link_timeout_s=0.05)
    with pytest.raises(ValueError, match="gap_wait_periods=0.5 must be >= 1"):
        SerialConfig(gap_wait_periods=0.5)
    with pytest.raises(ValueError, match="link_timeout_s=nan"):
        SerialConfig(link_timeout_s=float("nan"))
    with pytest.raises(ValueError, match="resend_on_discard"):
        SerialConfig(resend_on_discard="yes")


@pytest.mark.parametrize("changes, message", [
    (dict(rto_min_s=0.2), r"rto_min_s=0\.2 must be <= rto_max_s=0\.1"),
    (dict(rto_min_s=0.0), r"rto_min_s=0\.0 must be a finite number > 0"),
    (dict(rto_max_s=float("inf")), r"rto_max_s=inf must be a finite number > 0"),
    (dict(read_timeout_s=0.002), r"read_timeout_s=0\.002 must lie within rto_min_s=0\.005 "
                                 r"\.\. rto_max_s=0\.1"),
    (dict(read_timeout_s=0.2), r"read_timeout_s=0\.2 must lie within"),
    (dict(rto_max_s=0.6), r"link_timeout_s=0\.5 must be >= rto_max_s=0\.6"),
    (dict(rtt_alpha=1.5), r"rtt_alpha=1\.5 must be in \(0, 1\]"),
    (dict(rtt_beta=-0.25), r"rtt_beta=-0\.25 must be a finite number > 0"),
    (dict(rto_k="4"), r"rto_k='4' must be a finite number > 0"),
    (dict(rto_backoff=0.5), r"rto_backoff=0\.5 must be >= 1"),
    (dict(rto_backoff_cap=0.9), r"rto_backoff_cap=0\.9 must be >= 1"),
])
def test_serial_config_resend_pacing_is_checked(changes, message):
    with pytest.raises(ValueError, match=message):
        SerialConfig(**changes)


def test_resend_timer_follows_rfc_6298():
    """SRTT, RTTVAR and RTO as RFC 6298 computes them (alpha 1/8, beta 1/4, K 4), clamped to
    rto_min_s .. rto_max_s; the RTO before any sample is read_timeout_s; the backoff doubles
    a request's wait per timeout, at most x4 and at most rto_max_s."""
    from snnctl.hardware.link import ResendTimer

    timer = ResendTimer(SerialConfig())
    assert timer.srtt_s is None and timer.rto_s == 0.1
    assert [timer.wait_s(k) for k in range(3)] == [0.1, 0.1, 0.1]  # already the ceiling
    timer.sample(0.002)
    assert (timer.srtt_s, timer.rttvar_s) == (0.002, 0.001)
    assert timer.rto_s == pytest.approx(0.006)                 # 0.002 + 4 x 0.001
    timer.sample(0.004)
    assert timer.rttvar_s == pytest.approx(0.75 * 0.001 + 0.25 * 0.002)
    assert timer.srtt_s == pytest.approx(0.875 * 0.002 + 0.125 * 0.004)
    assert timer.rto_s == pytest.approx(0.00225 + 4 * 0.00125)
    np.testing.assert_allclose([timer.wait_s(k) for k in range(5)],
                               np.array([1, 2, 4, 4, 4]) * 0.00725)
    assert timer.wait_s(10 ** 6) == pytest.approx(4 * 0.00725)  # no overflow
    for _ in range(100):
        timer.sample(0.0005)
    assert timer.rto_s == 0.005                                 # the floor
    timer.sample(2.0)
    assert timer.rto_s == 0.1                                   # the ceiling
    slow = ResendTimer(SerialConfig(rto_max_s=0.5, link_timeout_s=1.0, rto_backoff_cap=100))
    slow.sample(0.01)
    assert [slow.wait_s(k) for k in range(6)] == pytest.approx(
        [0.03, 0.06, 0.12, 0.24, 0.48, 0.5])


# --- over a real pseudo-terminal, emulator as a subprocess ----------------------------------
class Emulator:
    """The emulator as a subprocess; always killed on exit."""

    def __init__(self, tmp_path: Path, *flags: str):
        self.log_path = tmp_path / f"emu_{time.monotonic_ns()}.jsonl"
        self._offset, self._events = 0, []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "snnctl.cli.emulator", "--log", str(self.log_path),
             "--exit-after-s", str(SUBPROCESS_TIMEOUT_S), *flags],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.path = self.proc.stdout.readline().strip()
        if not self.path.startswith("/dev/"):
            self.kill()
            raise RuntimeError(f"emulator did not start: {self.proc.stderr.read()}")

    def events(self, kind=None):
        """The log's events so far (read incrementally: whole lines only)."""
        if self.log_path.exists():
            with open(self.log_path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
            end = data.rfind(b"\n") + 1
            self._offset += end
            self._events += [json.loads(line) for line in data[:end].splitlines() if line]
        return [e for e in self._events if kind is None or e["ev"] == kind]

    def wait_for(self, kind, after=0, timeout_s=5.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            evs = self.events()
            if any(e["ev"] == kind for e in evs[after:]):
                return True
            time.sleep(0.02)
        return False

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.kill()


def test_pty_1000_lockstep_steps_bring_the_ball_into_the_target(tmp_path):
    with Emulator(tmp_path, "--seed", "3") as emu:
        ctl = RegionPolicyController(PLANT, DEC)
        with SerialPlateEnv(SerialConfig(url=emu.path), params=PLANT, decision=DEC) as env:
            infos, failed = run(env, ctl, 1000)
            assert env.hello_reply.firmware_id == "snnctl-emulator"
        assert not failed and len(infos) == 1001
        assert abs(infos[0]["pos_m"]).max() > DEC.d_target_m  # it did start outside
        assert np.mean([i["in_target"] for i in infos[500:]]) > 0.9
        assert emu.wait_for("level")
        true_end = np.array(emu.events("pos")[-1]["true_pos_m"])
        assert np.all(np.abs(true_end) <= DEC.d_target_m)
        acks = [e["ack"] for e in emu.events("pos")]
        assert acks == list(range(1001))


def fault_counts(emu):
    """(corruptions by reason, drops) the emulator injected, from its log."""
    corrupt = {r.value: 0 for r in pr.Reject}
    drops = 0
    for f in emu.events("fault"):
        if f["kind"] == "corrupt":
            corrupt[f["reason"]] += 1
        elif f["kind"] == "drop":
            drops += 1
    return corrupt, drops


def fault_runs(events):
    """Runs of consecutive faulted lines the emulator sent, each a list of fault kinds
    (drop or the corruption's reason), from its event log."""
    outcome = []  # per line sent: None (clean) or its fault
    for e in events:
        if e["ev"] in ("pos", "resend_answered"):  # logged before the line goes out
            outcome.append(None)
        elif e["ev"] == "fault" and e["kind"] != "stall":
            outcome[-1] = e.get("reason", e["kind"])
    runs, current = [], []
    for f in outcome + [None]:
        if f is None:
            if current:
                runs.append(current)
            current = []
        else:
            current.append(f)
    return runs


def assert_every_fault_counted(env, emu):
    """The host's link statistics account for every fault the emulator injected."""
    stats = env.link_stats()
    corrupt, drops = fault_counts(emu)
    hello_resends = len(emu.events("hello")) - 1
    # Each line sent (first or resend) got one answer: the accepted one, a faulted one, a
    # stale copy (the answer to a send whose wait had ended before it came) — or one not
    # read when the run ended, which only the last step's resends can leave (a late answer
    # accepted, the resend's copy still coming), or a late HELLO answer's copy (ignored).
    unread_corrupt = sum(corrupt.values()) - stats["discards_total"]
    unread_valid = stats["resends"] - (drops + sum(corrupt.values()) + stats["stale"])
    trailing = env.record_dict()["steps"]["resends"][-1] + hello_resends
    assert unread_corrupt >= 0 and unread_valid >= 0
    assert unread_corrupt + unread_valid <= trailing
    assert all(stats["discards"][r] <= n for r, n in corrupt.items())  # for the reason injected
    # Every wait without an answer was followed by one resend (no run was aborted), which the
    # plate answered as a resend; a wait ended by a discarded line has that line's reason.
    assert stats["resends"] == stats["gaps_total"]
    assert stats["resends"] == len(emu.events("resend_answered")) + hello_resends
    for reason, n in corrupt.items():
        assert stats["gaps"][reason] <= n, reason


@pytest.mark.slow
def test_pty_10000_lockstep_steps_on_a_noisy_line_count_every_fault(tmp_path):
    """A noisy line: 5 % of POS lines corrupted, 2 % lost, independently (runs of faults
    happen). 10,000 lock-step steps finish; every fault is counted by reason; the resends
    never advanced the plate (one POS frame per seq, in order); no tilt outside the limits.
    (A shorter first resend timeout than the default keeps the handshake quick; the rest is
    the default.)"""
    config_limit = 0.012  # below the decoder's far tilt (0.015): clipping must bite
    steps = 10_000
    flags = ("--seed", "5", "--corrupt-rate", "0.05", "--drop-rate", "0.02", "--walls")
    with Emulator(tmp_path, *flags) as emu:
        ctl = RegionPolicyController(PLANT, DEC)
        config = SerialConfig(url=emu.path, read_timeout_s=0.01, max_tilt_rad=config_limit,
                              max_episode_steps=steps)
        with SerialPlateEnv(config, params=PLANT, decision=DEC) as env:
            infos, failed = run(env, ctl, steps)
            stats = env.link_stats()
        assert not failed and len(infos) == steps + 1
        assert emu.wait_for("level")
        corrupt, drops = fault_counts(emu)
        assert sum(corrupt.values()) > 400 and drops > 150  # the rates did inject
        assert_every_fault_counted(env, emu)
        assert [e["ack"] for e in emu.events("pos")] == [k % 65536 for k in range(steps + 1)]
        # Some faults came in a row: at least two waits of at least the RTO's floor.
        assert stats["longest_gap_ms"] >= 2 * config.rto_min_s * 1e3
        assert not any(i["predicted"] for i in infos)  # lock-step never predicts
        cmds = emu.events("cmd")
        wire = np.array([[c["tx_urad"], c["ty_urad"]] for c in cmds])
        assert np.abs(wire).max() == round(config_limit * 1e6)  # reached, never exceeded


def test_pty_bursts_of_4_faults_are_survived(tmp_path):
    """Bursts of 4 consecutive lost or corrupted lines (never more): each costs 4 resends of
    the same CMD, paced by the measured round trip; the fifth answer arrives within the link
    timeout and the run goes on."""
    flags = ("--seed", "2", "--corrupt-rate", "0.015", "--drop-rate", "0.015",
             "--burst-len", "4", "--fault-max-consecutive", "4")
    with Emulator(tmp_path, *flags) as emu:
        ctl = RegionPolicyController(PLANT, DEC)
        config = SerialConfig(url=emu.path)
        with SerialPlateEnv(config, params=PLANT, decision=DEC) as env:
            infos, failed = run(env, ctl, 500)
            stats = env.link_stats()
        assert not failed and len(infos) == 501
        assert emu.wait_for("level")
        # The faults came in bursts of exactly 4 lines, i.e. 4 answers to one CMD.
        bursts = fault_runs(emu.events())
        assert bursts and all(len(r) == 4 and len(set(r)) == 1 for r in bursts[:-1])
        kinds = {r[0] for r in bursts}
        assert "drop" in kinds and len(kinds) >= 2  # bursts of losses and of corruptions
        assert_every_fault_counted(env, emu)
        assert stats["resends"] >= 4 * (len(bursts) - 1)  # (the last may follow the run)
        assert stats["max_consecutive_resends"] >= 4
        # A burst of losses: 4 waits of at least the RTO's floor each.
        assert stats["longest_gap_s"] >= 4 * config.rto_min_s
        assert [e["ack"] for e in emu.events("pos")] == list(range(501))


def test_pty_two_bursts_back_to_back_are_survived(tmp_path):
    """The review's case: two bursts of 4 come back to back (a burst of losses, then one of
    corrupted lines), so 8 answers in a row are missing. With resends every 0.1 s that took
    0.8 s > link_timeout_s; paced by the round trip (RTO 5 ms on a pty, backed off to 20 ms)
    they take about 0.1 s, and the run goes on with every resend counted."""
    first = 150  # an outgoing line of the steady run (line 0 answers HELLO)
    flags = ("--seed", "1", "--fault-at", f"{first}:4:drop",
             "--fault-at", f"{first + 4}:4:bad_checksum")
    with Emulator(tmp_path, *flags) as emu:
        ctl = RegionPolicyController(PLANT, DEC)
        config = SerialConfig(url=emu.path)
        with SerialPlateEnv(config, params=PLANT, decision=DEC) as env:
            infos, failed = run(env, ctl, 300)
            stats = env.link_stats()
        assert not failed and len(infos) == 301
        assert emu.wait_for("level")
        assert fault_runs(emu.events()) == [["drop"] * 4 + ["bad_checksum"] * 4]
        assert_every_fault_counted(env, emu)
        assert stats["discards"]["bad_checksum"] == 4 and stats["discards_total"] == 4
        # All 8 lines answered one CMD's sends (7 of them, should a late answer to the CMD
        # before have been resent on a loaded machine and its copy been the first line lost).
        assert stats["resends"] >= 8 and stats["max_consecutive_resends"] >= 7
        assert stats["longest_gap_s"] < config.link_timeout_s
        assert stats["rto_s"] is not None and config.rto_min_s <= stats["rto_s"] <= 0.1
        assert [e["ack"] for e in emu.events("pos")] == list(range(301))


def test_pty_emulator_killed_mid_run_saves_and_names_the_port(tmp_path):
    record = tmp_path / "record.json"
    with Emulator(tmp_path) as emu:
        config = SerialConfig(url=emu.path, read_timeout_s=0.05, record_path=str(record))
        env = SerialPlateEnv(config, params=PLANT, decision=DEC)
        ctl = RegionPolicyController(PLANT, DEC)
        obs, _ = env.reset(seed=0)
        for _ in range(200):
            obs, *_ = env.step(ctl.predict(obs)[0])
        emu.kill()
        with pytest.raises(SerialLinkError) as err:
            for _ in range(100):
                obs, *_ = env.step(ctl.predict(obs)[0])
        assert emu.path in str(err.value) and err.value.port == emu.path
        saved = json.loads(record.read_text())
        assert len(saved["steps"]["seq"]) >= 201 and saved["url"] == emu.path
        env.close()  # still safe to call


def test_pty_stalled_link_levels_and_reports_what_was_missing(tmp_path):
    with Emulator(tmp_path, "--stall-after", "20", "--stall-s", "2") as emu:
        config = SerialConfig(url=emu.path, read_timeout_s=0.05)
        env = SerialPlateEnv(config, params=PLANT, decision=DEC)
        env.reset(seed=0)
        with pytest.raises(SerialLinkError, match=f"{emu.path}: no valid POS with ack=20 .* "
                                                  r"for 0\.5\d\d s \(link_timeout_s=0\.5\); "
                                                  r"CMD resent \d+ times"):
            for _ in range(50):
                env.step(np.zeros(2))
        assert emu.wait_for("level")
        stats = env.link_stats()
        assert stats["stop_reason"] == "link_timeout" and stats["levels_sent"] == 1
        env.close()
        assert env.link_stats()["stop_reason"] == "link_timeout"  # close() keeps the reason


def test_pty_stall_shorter_than_the_link_timeout_is_ridden_out(tmp_path):
    """0.3 s of silence (< link_timeout_s = 0.5 s): the CMD is resent, paced by the RTO,
    until the plate answers again; the run goes on, the plate has not skipped a step."""
    with Emulator(tmp_path, "--stall-after", "30", "--stall-s", "0.3") as emu:
        ctl = RegionPolicyController(PLANT, DEC)
        config = SerialConfig(url=emu.path)
        with SerialPlateEnv(config, params=PLANT, decision=DEC) as env:
            infos, failed = run(env, ctl, 60)
            stats = env.link_stats()
        assert not failed and len(infos) == 61
        # Resent after 5, 10, 20, 20, ... ms (fewer on a loaded machine) until it answers.
        assert 4 <= stats["max_consecutive_resends"] <= 0.3 / config.rto_min_s
        assert stats["gaps"]["silent"] == stats["resends"]
        assert 300 <= stats["longest_gap_ms"] < 500
        assert emu.wait_for("level")
        assert [e["ack"] for e in emu.events("pos")] == list(range(61))


HOST_SCRIPT = textwrap.dedent("""
    import faulthandler
    import signal
    import sys
    # Ctrl-C raises KeyboardInterrupt even when this process was started with SIGINT
    # ignored (a background job of a non-interactive shell inherits that).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    import numpy as np
    from snnctl.envs import PlantParams, DecisionParams
    from snnctl.controllers.region_policy import RegionPolicyController
    from snnctl.hardware import SerialConfig, SerialPlateEnv
    plant, dec = PlantParams(), DecisionParams()
    ctl = RegionPolicyController(plant, dec)
    # The emulator has walls and the episode no time limit: the loop runs until the signal,
    # however late it comes on a loaded machine.
    config = SerialConfig(url=sys.argv[1], max_episode_steps=10**9)
    with SerialPlateEnv(config, params=plant, decision=dec) as env:
        obs, _ = env.reset(seed=0)
        k = 0
        while True:
            obs, *_ = env.step(ctl.predict(obs)[0])
            k += 1
            if k == 100:
                print("running", flush=True)
                # Should the host hang after the signal, its stacks go to stderr.
                faulthandler.dump_traceback_later(15, exit=True)
""")


def test_pty_ctrl_c_on_the_host_sends_level(tmp_path):
    with Emulator(tmp_path, "--walls") as emu:
        host = subprocess.Popen([sys.executable, "-c", HOST_SCRIPT, emu.path],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert host.stdout.readline().strip() == "running"
            n_before = len(emu.events())
            host.send_signal(signal.SIGINT)
            try:
                _, err = host.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                host.kill()
                _, err = host.communicate()
                pytest.fail(f"the host did not exit within 20 s of SIGINT; its stacks:\n{err}")
            assert "KeyboardInterrupt" in err and host.returncode != 0, err
            assert emu.wait_for("level", after=n_before)
            events = emu.events()
            last_cmd = max(i for i, e in enumerate(events) if e["ev"] == "cmd")
            assert any(e["ev"] == "level" for e in events[last_cmd:])
        finally:
            if host.poll() is None:
                host.kill()
            host.wait(timeout=10)


def test_pty_streaming_against_the_real_time_emulator(tmp_path):
    with Emulator(tmp_path, "--mode", "realtime") as emu:
        config = SerialConfig(url=emu.path, timing="streaming")
        ctl = RegionPolicyController(PLANT, DEC)
        with SerialPlateEnv(config, params=PLANT, decision=DEC) as env:
            infos, failed = run(env, ctl, 60)
            stats = env.link_stats()
        # Steps never resend in streaming (only a reset may, waiting for a real sample).
        assert not failed and stats["resends"] == env.record_dict()["steps"]["resends"][0]
        assert [i["seq"] for i in infos] == list(range(61))
        # The plate streamed at its own rate: each step waited for the next sample (at least
        # one period), and a host that keeps up does not fall far behind.
        periods = infos[-1]["t_s"] / PLANT.control_period_s
        assert 0.9 * 60 <= periods <= 5 * 60


# --- the emulator's own behaviour ------------------------------------------------------------
def test_emulator_lockstep_resend_is_answered_without_advancing():
    emu = PlateEmulator(PLANT.replace(init_vel_m_s=(0.05, -0.02)), EmulatorConfig())
    first = emu.receive(pr.encode_cmd(0, 1000, 0), now=0.0)
    after_first = emu.state
    for k in range(5):  # however often, and after a LEVEL: no step, the tilt applied again
        if k == 3:
            emu.receive(pr.LEVEL_LINE, now=0.005)
            assert not emu.cmd_rad.any()
        again = emu.receive(pr.encode_cmd(0, 1000, 0), now=0.01 + k)
        assert again == first and emu.frames == 1  # the same POS, one period of physics
        assert emu.cmd_rad.tolist() == [[0.001, 0.0]]
        for field_name in after_first._fields:
            np.testing.assert_array_equal(getattr(emu.state, field_name),
                                          getattr(after_first, field_name))
        assert emu.clock_s == PLANT.control_period_s
    nxt = emu.receive(pr.encode_cmd(1, 1000, 0), now=0.02)
    pos = pr.parse_line(nxt[0][0], pr.TO_HOST)
    assert pos.ack == 1 and pos.t_us == 2 * round(PLANT.control_period_s * 1e6)
    assert emu.receive(pr.LEVEL_LINE, now=0.03) == []  # LEVEL gets no answer
    assert not emu.cmd_rad.any()
    hello = pr.parse_line(emu.receive(pr.HELLO_LINE, now=0.04)[0][0], pr.TO_HOST)
    assert hello == pr.HelloReply(1, "snnctl-emulator")


def test_emulator_watchdog_levels_after_half_a_second_without_cmd():
    events = []
    emu = PlateEmulator(PLANT, EmulatorConfig(mode="realtime"), events.append)
    emu.receive(pr.encode_cmd(0, 5000, -5000), now=10.0)
    emu.check_watchdog(10.49)
    assert emu.cmd_rad.tolist() == [[0.005, -0.005]]
    emu.check_watchdog(10.5)
    assert not emu.cmd_rad.any() and events[-1]["ev"] == "watchdog"
    # Real time: every tick streams one POS with the ack of the last CMD.
    pos = pr.parse_line(emu.tick(10.6)[0][0], pr.TO_HOST)
    assert pos.ack == 0


def test_emulator_latency_jitter_and_disconnect_flags():
    emu = PlateEmulator(PLANT, EmulatorConfig(latency_s=0.01, jitter_s=0.005,
                                              disconnect_after=3))
    delays = []
    for seq in range(3):
        assert not emu.disconnect
        (line, delay), = emu.receive(pr.encode_cmd(seq, 0, 0), now=float(seq))
        delays.append(delay)
    assert all(0.01 <= d <= 0.015 for d in delays) and len(set(delays)) == 3
    assert emu.disconnect


def test_emulator_reality_gap_flags_set_its_own_plant():
    from snnctl.cli.emulator import build_parser, plant_from_args

    args = build_parser().parse_args(["--delay-steps", "2", "--friction-scale", "2",
                                      "--noise-scale", "3", "--plant", "servo_tau_s=0.05",
                                      "--plant", "level_offset_rad=0.001,-0.002"])
    plant = plant_from_args(args)
    assert plant.delay_steps == 2 and plant.servo_tau_s == 0.05
    assert plant.viscous_friction == pytest.approx(2 * PLANT.viscous_friction)
    assert plant.rolling_resistance == pytest.approx(2 * PLANT.rolling_resistance)
    assert plant.pos_noise_std_m == pytest.approx(3 * PLANT.pos_noise_std_m)
    assert plant.level_offset_rad == (0.001, -0.002)


def test_pty_disconnect_after_n_frames_names_the_port(tmp_path):
    with Emulator(tmp_path, "--disconnect-after", "30") as emu:
        env = SerialPlateEnv(SerialConfig(url=emu.path, read_timeout_s=0.05), params=PLANT,
                             decision=DEC)
        env.reset(seed=0)
        with pytest.raises(SerialLinkError) as err:
            for _ in range(100):
                env.step(np.zeros(2))
        assert err.value.port == emu.path and env.steps == 29
        assert emu.proc.wait(timeout=10) == 3
        env.close()


def test_pty_sim_trained_snn_brings_the_emulated_ball_into_the_target(tmp_path):
    """The paper's transfer over the real wire: the BDM-SNN learns online in simulation from
    fresh weights (10,000 steps in 5 s episodes from far starts), its checkpoint is loaded on
    the host, and over 1,000 lock-step steps on the emulated plate (its own seed, a far
    start) with R-STDP still on it brings the ball into the target region; its weights keep
    changing, every command it sent is within the limits, and every exit levels the plate.
    (Measured over 50 training x start seeds in simulation with this recipe: the ball enters
    the target region in 98 % (the previous one-step reward baseline: 10 %), holds it for 1 s
    in 36 %, leaves the plate in 20 %; the learning figures of docs/results set these rates.)"""
    from snnctl.controllers.bdm_snn import BDMSNNController
    from snnctl.snn.config import BDMSNNConfig

    far = PLANT.replace(init_pos_min_m=0.05)
    sim = BallOnPlateEnv(params=far, decision=DEC)
    trained = BDMSNNController(far, DEC, BDMSNNConfig(), seed=2)
    obs, info = sim.reset(seed=2)
    trained.reset(1, seed=2)
    episode_steps = 0
    for _ in range(10_000):
        obs, r, term, trunc, info = sim.step(trained.predict(obs)[0])
        trained.observe(obs[None], info["axis_reward"][None], info, np.array([term]))
        episode_steps += 1
        if term or trunc or episode_steps == 250:
            obs, info = sim.reset()
            trained.reset(1)
            episode_steps = 0
    ctl = restored(trained)
    before = {k: v.copy() for k, v in ctl.weights().items()}
    np.testing.assert_array_equal(before["StrD1"], trained.weights()["StrD1"])
    limit = 0.012
    with Emulator(tmp_path, "--seed", "3", "--plant", "init_pos_min_m=0.05") as emu:
        config = SerialConfig(url=emu.path, max_tilt_rad=limit)
        with SerialPlateEnv(config, params=PLANT, decision=DEC) as env:
            obs, info = env.reset(seed=0)
            start_m = np.abs(obs[:2] - np.asarray(PLANT.target_m))
            ctl.reset(1)
            steps, entered = 0, False
            for _ in range(1000):
                obs, r, term, trunc, info = env.step(ctl.predict(obs)[0])
                ctl.observe(obs[None], info["axis_reward"][None], info, np.array([term]))
                steps += 1
                entered |= bool(info["in_target"])
                if term:
                    break
            stats = env.link_stats()
        assert emu.wait_for("level")
        # A clean line: nothing discarded, and the plate stepped once per step (a resend, an
        # answer later than the RTO on a loaded machine, is answered without a step).
        assert [e["ack"] for e in emu.events("pos")] == list(range(steps + 1))
        cmds = emu.events("cmd")
        assert len(cmds) >= steps
        assert max(max(abs(c["tx_urad"]), abs(c["ty_urad"])) for c in cmds) <= limit * 1e6
    assert np.max(start_m) >= 0.05 - 0.005, f"the emulated ball started near the target: {start_m}"
    assert entered, f"the ball never entered the target region in {steps} steps"
    assert stats["discards_total"] == 0 and stats["gaps"]["silent"] == stats["resends"]
    after = ctl.weights()
    assert not np.array_equal(after["StrD1"], before["StrD1"]), "R-STDP went on over the wire"


def test_level_does_not_wait_for_ever_on_a_stalled_port():
    """LEVEL is written and its drain bounded: a port whose output never empties (a pty
    whose reader stalled) does not hold the host — e.g. a Ctrl-C'd one — for ever."""
    from snnctl.hardware.link import LEVEL_DRAIN_S, PlateLink

    class Stalled:
        timeout = 0.1
        in_waiting = 0
        out_waiting = 12                      # never drains

        def __init__(self):
            self.written = []

        def write(self, data):
            self.written.append(bytes(data))
            return len(data)

        def close(self):
            pass

    port = Stalled()
    link = PlateLink(port, "stalled://", SerialConfig(url="loop://"))
    t0 = time.monotonic()
    assert link.level() is True
    waited = time.monotonic() - t0
    from snnctl import protocol as pr
    assert port.written[-1] == pr.LEVEL_LINE
    assert LEVEL_DRAIN_S <= waited < LEVEL_DRAIN_S + 5.0     # bounded, not a speed figure


# --- protocol revision 1.1: resends, bursts, gaps ----------------------------------------------
def test_emulator_bursts_repeat_one_fault_for_burst_len_lines():
    def runs_of(config, lines=1500):
        events = []
        emu = PlateEmulator(PLANT, config, events.append)
        for seq in range(lines):
            out = emu.receive(pr.encode_cmd(seq % 65536, 0, 0), now=float(seq))
            dropped = events[-1]["ev"] == "fault" and events[-1]["kind"] == "drop"
            assert (out == []) == dropped
        return fault_runs(events)

    capped = runs_of(EmulatorConfig(corrupt_rate=0.03, drop_rate=0.02, burst_len=4,
                                       fault_max_consecutive=4))
    # (The last burst may be cut off by the end of the lines.)
    assert len(capped) > 20 and all(len(r) == 4 and len(set(r)) == 1 for r in capped[:-1])
    assert {r[0] for r in capped} >= {"drop", "bad_checksum", "no_dollar"}
    # Without a cap bursts may follow each other: runs are whole bursts.
    free = runs_of(EmulatorConfig(corrupt_rate=0.1, drop_rate=0.1, burst_len=3))
    assert all(len(r) % 3 == 0 for r in free[:-1]) and max(len(r) for r in free) > 3
    with pytest.raises(ValueError, match="burst_len=5 exceeds fault_max_consecutive=4"):
        EmulatorConfig(burst_len=5, fault_max_consecutive=4)
    with pytest.raises(ValueError, match="burst_len=0"):
        EmulatorConfig(burst_len=0)


def test_noisy_line_gives_the_clean_lines_trajectory_bit_for_bit():
    """Resends never advance the plate: over a line with 5 % corrupted and 2 % lost answers
    in bursts of 3, host and plate count the same steps, so the run is the clean line's
    exactly (the faults draw from their own random stream)."""
    ctl = RegionPolicyController(PLANT, DEC)
    runs = {}
    for name, faults in (("clean", {}), ("noisy", dict(corrupt_rate=0.05, drop_rate=0.02,
                                                       burst_len=3))):
        env, emu, port, events, clock = fake_time(seed=4, **faults)
        infos, failed = run(env, ctl, 400)
        assert not failed
        runs[name] = (infos, env.link_stats(), emu)
    (clean, clean_stats, clean_emu), (noisy, noisy_stats, noisy_emu) = runs.values()
    assert clean_stats["resends"] == 0 and noisy_stats["resends"] > 40
    assert noisy_emu.frames == clean_emu.frames == 401
    for a, b in zip(clean, noisy):
        for key in ("pos_m", "vel_m_s", "cmd_rad", "t_s"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    np.testing.assert_array_equal(clean_emu.state.pos_m, noisy_emu.state.pos_m)


def test_pty_silent_plate_through_the_runner_is_detected_in_time_and_keeps_every_row(
        tmp_path, monkeypatch):
    """The plate dies mid-run (goes silent): the runner's error comes within
    link_timeout_s + 0.1 s of the last valid frame; the run folder keeps every trajectory row
    up to that frame, the serial record every exchange, metrics.json and TensorBoard the
    link statistics (resends, gaps by reason, the longest gap)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from snnctl.metrics import MetricsParams
    from snnctl.runfiles import read_trajectory_csv
    from snnctl.runs import session as runner

    decided_at, failed_at = [], []
    step = SerialPlateEnv.step

    def timed_step(self, action):
        try:
            return step(self, action)
        except SerialLinkError:
            failed_at.append(time.monotonic())
            raise

    monkeypatch.setattr(SerialPlateEnv, "step", timed_step)

    class Timed(RegionPolicyController):
        def predict(self, obs):  # called right after the previous step's valid POS
            decided_at.append(time.monotonic())
            return super().predict(obs)

    register_kind("timed_region", lambda spec: Timed(spec.plant, spec.task),
                  plants=("plate",))
    last_frame = 300
    with Emulator(tmp_path, "--stall-after", str(last_frame), "--stall-s", "30") as emu:
        serial = SerialConfig(url=emu.path)
        spec = runner.RunSpec(mode="serial", steps=1000, plant=PLANT, task=DEC,
                              controller="timed_region", metrics=MetricsParams(nperseg=128),
                              serial=serial, progress="none", plots=False, checkpoint_every=0,
                              tb_every=0, tb_scalar_every=0)
        run_dir = tmp_path / "run"
        with pytest.raises(SerialLinkError, match=f"{emu.path}: no valid POS with ack=300"):
            runner.run(spec, run_dir)
        assert emu.wait_for("level")
    latency_s = failed_at[0] - decided_at[-1]
    assert serial.link_timeout_s <= latency_s <= serial.link_timeout_s + 0.1
    traj = read_trajectory_csv(run_dir / "trajectory.csv")
    np.testing.assert_array_equal(traj["step"], np.arange(last_frame - 1))
    record = json.loads((run_dir / SERIAL_RECORD_FILE).read_text())
    assert record["steps"]["ack"] == list(range(last_frame))  # reset + every answered step
    np.testing.assert_allclose(record["steps"]["x_m"][1:], traj["true_x_m"])
    metrics = json.loads((run_dir / "metrics.json").read_text())
    link = metrics["link"]
    assert metrics["completed"] is False
    assert link["resends"] >= 3 and link["gaps"]["silent"] == link["resends"] + 1
    assert link["longest_gap_ms"] >= 500
    acc = EventAccumulator(str(run_dir / "tb"))
    acc.Reload()
    for tag in ("metrics/link/resends", "metrics/link/gaps/silent", "metrics/link/gaps_total",
                "metrics/link/longest_gap_ms"):
        assert tag in acc.Tags()["scalars"], tag


def test_pty_streaming_gaps_are_predicted_counted_and_marked(tmp_path):
    """Streaming over a line that loses or corrupts 15 % of the samples: no error; a step
    without its sample is a gap: counted, its observation the observer's prediction (from
    the commands sent), marked ``info["predicted"]``; the real samples go on afterwards."""
    flags = ("--mode", "realtime", "--seed", "1", "--drop-rate", "0.1", "--corrupt-rate",
             "0.05", "--plant", "init_vel_m_s=0.06,-0.08")
    with Emulator(tmp_path, *flags) as emu:
        ctl = RegionPolicyController(PLANT, DEC)
        config = SerialConfig(url=emu.path, timing="streaming")
        with SerialPlateEnv(config, params=PLANT, decision=DEC) as env:
            infos, failed = run(env, ctl, 150)
            stats = env.link_stats()
            record = env.record_dict()["steps"]
    assert not failed and len(infos) == 151
    predicted = np.array([i["predicted"] for i in infos])
    corrupt, drops = fault_counts(emu)
    assert not predicted[0]  # reset waits for a real sample
    assert predicted.sum() == stats["predicted_steps"] >= 5
    assert stats["predicted_steps"] >= 0.5 * (drops + sum(corrupt.values()))
    # Every step sends its own new CMD; only the reset, which waits for a real sample,
    # resends (after a gap of its own).
    assert record["resends"][1:] == [0] * 150
    assert stats["gaps_total"] == stats["predicted_steps"] + record["resends"][0]
    assert record["predicted"] == predicted.astype(int).tolist()
    assert all(a == -1 for a, p in zip(record["ack"], predicted) if p)
    # A prediction carries the ball on: against the plate's true position at the time of the
    # missing sample (the emulator's log) it is much closer than holding the last sample.
    true_at = {e["t_us"]: np.array(e["true_pos_m"]) for e in emu.events("pos")}
    pred_err, hold_err = [], []
    for k in range(20, 151):  # once the observer has converged
        if predicted[k] and not predicted[k - 1]:
            assert infos[k]["t_s"] == pytest.approx(infos[k - 1]["t_s"]
                                                    + PLANT.control_period_s)
            true = true_at[record["t_us"][k - 1] + round(PLANT.control_period_s * 1e6)]
            pred_err.append(np.abs(infos[k]["pos_m"] - true).max())
            hold_err.append(np.abs(infos[k - 1]["pos_m"] - true).max())
    assert len(pred_err) >= 3
    assert np.mean(pred_err) < 0.5 * np.mean(hold_err) and np.mean(pred_err) < 1.5e-3


def test_pty_streaming_silent_plate_is_a_dead_link_after_the_link_timeout(tmp_path):
    """Streaming: gaps are predicted through until link_timeout_s without a sample; then
    LEVEL and the error, at the link timeout (within 0.1 s) after the last sample."""
    # The plate streams from its start and stalls after 40 samples (0.8 s): the host's
    # first-call costs are paid before it starts.
    SerialPlateEnv(SerialConfig(), params=PLANT, decision=DEC).warm_up()
    with Emulator(tmp_path, "--mode", "realtime", "--stall-after", "40",
                  "--stall-s", "30") as emu:
        config = SerialConfig(url=emu.path, timing="streaming")
        env = SerialPlateEnv(config, params=PLANT, decision=DEC)
        env.reset(seed=0)
        last_sample = time.monotonic()
        with pytest.raises(SerialLinkError, match=f"{emu.path}: no valid POS acking the CMDs "
                                                  r"sent .* for 0\.5\d\d s"):
            for _ in range(200):
                obs, r, term, trunc, info = env.step(np.zeros(2))
                if not info["predicted"]:
                    last_sample = time.monotonic()
        failed_at = time.monotonic()
        assert emu.wait_for("level")
        stats = env.link_stats()
        # The link's clock starts when the last sample is accepted, inside its step (before
        # this test's stamp after the step), and the wait ends at the link timeout.
        assert stats["longest_gap_s"] >= config.link_timeout_s
        assert config.link_timeout_s - 0.05 <= failed_at - last_sample \
            <= config.link_timeout_s + 0.1
        periods = config.link_timeout_s / PLANT.control_period_s / config.gap_wait_periods
        assert 0.5 * periods <= stats["predicted_steps"] <= periods + 1
        env.close()


# --- resend pacing: the RTO from the measured round trip ----------------------------------
CHAIN_SEQ = 100
"""The CMD whose answers the chained bursts take (fake-clock tests; the reset's is seq 0)."""
CHAIN_FIRST_LINE = 1 + CHAIN_SEQ
"""Its answer's outgoing line: line 0 answers HELLO, then one line a CMD."""
MOST_LOST = 26
"""Answers in a row that the link timeout holds with the default pacing on a 1 ms round trip:
the resends follow their sends after 5, 10, 20, 20, ... ms, and 5 + 10 + 24 x 20 = 495 ms <
500 ms, while a 27th loss would need 515 ms."""


def chained_bursts(lost, burst=4, kinds=("drop",)):
    """A fault schedule of bursts of ``burst`` lines back to back (kinds in turn) from the
    answer to CMD :data:`CHAIN_SEQ` on, ``lost`` lines in all."""
    return tuple((CHAIN_FIRST_LINE + k, min(burst, lost - k), kinds[(k // burst) % len(kinds)])
                 for k in range(0, lost, burst))


def test_bursts_chained_back_to_back_just_under_the_link_timeout_are_survived():
    """Bursts of 4 lost answers chained back to back, as many as fit into the link timeout
    (26 answers in a row: MOST_LOST): the run goes on, every resend is counted, the plate has
    not skipped a step, and the trajectory is the clean line's bit for bit. (A fake clock
    and a 1 ms round trip: exact, deterministic, no wall time.)"""
    ctl = RegionPolicyController(PLANT, DEC)
    runs = {}
    for name, schedule in (("clean", ()), ("chained", chained_bursts(MOST_LOST))):
        env, emu, port, events, clock = fake_time(seed=2, fault_schedule=schedule)
        infos, failed = run(env, ctl, 200)
        assert not failed and len(infos) == 201
        runs[name] = (infos, env.link_stats(), emu, events)
    (clean, clean_stats, clean_emu, _), (chained, stats, emu, events) = runs.values()
    assert fault_runs(events) == [["drop"] * MOST_LOST]
    assert stats["resends"] == stats["max_consecutive_resends"] == MOST_LOST
    assert stats["gaps"]["silent"] == stats["timeouts"] == MOST_LOST
    assert env.record_dict()["steps"]["resends"][CHAIN_SEQ] == MOST_LOST
    # The longest time without a valid answer: 495 ms of waits and the 1 ms round trip.
    assert stats["longest_gap_s"] == pytest.approx(0.495 + TRANSIT_S)
    assert stats["longest_gap_s"] < SerialConfig().link_timeout_s
    # Karn's rule: the resent exchange gave no round-trip sample.
    assert stats["srtt_s"] == clean_stats["srtt_s"] == pytest.approx(TRANSIT_S)
    assert stats["rto_s"] == SerialConfig().rto_min_s
    assert clean_stats["resends"] == 0 and emu.frames == clean_emu.frames == 201
    for a, b in zip(clean, chained):
        for key in ("pos_m", "vel_m_s", "cmd_rad", "t_s"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    np.testing.assert_array_equal(clean_emu.state.pos_m, emu.state.pos_m)


def test_chained_damaged_answers_are_resent_at_once():
    """Bursts of damaged answers (corrupted, not lost) chained with bursts of losses: a
    damaged answer ends its wait at once (one early resend per wait), so such a chain costs
    less than the same number of losses: 32 lines in a row fit, more than MOST_LOST."""
    lost = 32
    schedule = chained_bursts(lost, kinds=("bad_checksum", "drop"))
    env, emu, port, events, clock = fake_time(seed=2, fault_schedule=schedule)
    infos, failed = run(env, RegionPolicyController(PLANT, DEC), 200)
    stats = env.link_stats()
    assert not failed and stats["max_consecutive_resends"] == lost > MOST_LOST
    assert stats["discards"]["bad_checksum"] == stats["discards_total"] == lost // 2
    assert stats["gaps"]["bad_checksum"] == lost // 2 and stats["gaps"]["silent"] == lost // 2
    assert stats["timeouts"] < lost and stats["longest_gap_s"] < SerialConfig().link_timeout_s


def test_a_loss_longer_than_the_link_timeout_ends_the_run_with_level(tmp_path):
    """One answer more than the link timeout holds: after link_timeout_s the link is dead:
    LEVEL (the plate's last line received), the record saved, SerialLinkError, and
    stop_reason says why."""
    record = tmp_path / "record.json"
    config = SerialConfig(record_path=str(record))
    env, emu, port, events, clock = fake_time(config=config, seed=2,
                                              fault_schedule=chained_bursts(MOST_LOST + 1))
    ctl = RegionPolicyController(PLANT, DEC)
    with pytest.raises(SerialLinkError, match=rf"no valid POS with ack={CHAIN_SEQ} .* for "
                                              rf"0\.500 s .* CMD resent {MOST_LOST} times"):
        run(env, ctl, 200)
    stats = env.link_stats()
    assert events[-1]["ev"] == "level" and stats["levels_sent"] == 1
    assert stats["stop_reason"] == "link_timeout" and stats["longest_gap_s"] >= 0.5
    saved = json.loads(record.read_text())
    assert saved["link"]["stop_reason"] == "link_timeout"
    assert saved["steps"]["seq"] == list(range(CHAIN_SEQ))


def test_emulator_fault_schedule_faults_exactly_its_lines():
    """``fault_schedule`` drops or corrupts exactly the outgoing lines it names (counting
    the answers to resends too), on top of the random faults, which stay where they were."""
    def faults_of(config):
        events = []
        emu = PlateEmulator(PLANT, config, events.append)
        outcome = []
        for seq in range(300):
            for _ in range(2 if seq % 50 == 0 else 1):  # every 50th CMD is also resent
                out = emu.receive(pr.encode_cmd(seq, 0, 0), now=float(seq))
                outcome.append(None if out and events[-1]["ev"] != "fault"
                               else events[-1].get("reason", "drop"))
        return outcome

    random = dict(corrupt_rate=0.02, drop_rate=0.02)
    schedule = ((10, 3, "drop"), (13, 2, "too_long"), (150, 1, "not_integer"))
    base = faults_of(EmulatorConfig(**random))
    scheduled = faults_of(EmulatorConfig(**random, fault_schedule=schedule))
    for k, (a, b) in enumerate(zip(base, scheduled)):
        expected = {10: "drop", 11: "drop", 12: "drop", 13: "too_long", 14: "too_long",
                    150: "not_integer"}.get(k, a)
        assert b == expected, k
    assert sum(f is not None for f in base) > 5  # the random faults did fire
    with pytest.raises(ValueError, match=r"kind 'lost' is unknown; allowed: \('drop', "):
        EmulatorConfig(fault_schedule=((1, 2, "lost"),))
    with pytest.raises(ValueError, match=r"count an integer >= 1"):
        EmulatorConfig(fault_schedule=((1, 0, "drop"),))
    from snnctl.cli.emulator import build_parser, config_from_args

    args = build_parser().parse_args(["--fault-at", "5:4", "--fault-at", "9:4:bad_checksum"])
    assert config_from_args(args).fault_schedule == ((5, 4, "drop"), (9, 4, "bad_checksum"))


# --- streaming: the link timeout holds, whoever is silent -----------------------------------
def streaming_fake(plant=PLANT, **emu_kw):
    config = SerialConfig(timing="streaming")
    return fake_time(plant=plant, config=config, mode="realtime", **emu_kw)


def test_streaming_host_pause_longer_than_the_link_timeout_ends_the_run():
    """A pause on the host mid-episode longer than link_timeout_s (the plate's watchdog has
    levelled the plate meanwhile) ends the run: no CMD, LEVEL, SerialLinkError saying the
    host was silent, stop_reason link_timeout. A shorter pause is ridden out, and the wait
    between a reset and the first step does not count (the reset left the plate level)."""
    env, emu, port, events, clock = streaming_fake(PLANT.replace(walls=True))
    env.reset(seed=0)
    clock.sleep(1.0)  # e.g. the caller's set-up after the reset
    for _ in range(50):
        obs, r, term, trunc, info = env.step(np.zeros(2))
    clock.sleep(0.3)  # shorter than the link timeout
    for _ in range(10):
        env.step(np.full(2, 0.1))
    stats = env.link_stats()
    assert 0.3 <= stats["longest_gap_s"] < 0.5 and stats["resends"] == 0
    cmds = len([e for e in events if e["ev"] == "cmd"])
    clock.sleep(1.1)  # the review's 1.1 s gap
    with pytest.raises(SerialLinkError, match=r"streaming; the last sent was seq 60\) for "
                                              r"1\.1\d\d s \(link_timeout_s=0\.5\).* the host "
                                              r"itself sent no CMD for the last 1\.1\d\d s .* "
                                              r"CMD seq 61 was not sent; LEVEL sent"):
        env.step(np.full(2, 0.1))
    assert len([e for e in events if e["ev"] == "cmd"]) == cmds  # no CMD went out
    assert any(e["ev"] == "watchdog" for e in events)
    assert events[-1]["ev"] == "level"
    stats = env.link_stats()
    assert stats["stop_reason"] == "link_timeout" and stats["levels_sent"] == 1
    assert stats["longest_gap_s"] == pytest.approx(1.1)


def test_streaming_silent_plate_ends_the_run_at_the_link_timeout():
    """The plate goes silent: the steps are predicted through the gaps, and exactly
    link_timeout_s after the last sample (not at the end of a later gap's wait) LEVEL goes
    out and SerialLinkError ends the run."""
    env, emu, port, events, clock = streaming_fake(stall_after=40, stall_s=60.0)
    env.reset(seed=0)
    last_sample = None
    with pytest.raises(SerialLinkError, match=r"no valid POS acking the CMDs sent "
                                              r"\(streaming; .*\) for 0\.500 s"):
        for _ in range(200):
            obs, r, term, trunc, info = env.step(np.zeros(2))
            if not info["predicted"]:
                last_sample = clock()
    assert clock() - last_sample == pytest.approx(0.5 + TRANSIT_S)  # (+ the LEVEL's write)
    stats = env.link_stats()
    wait_s = SerialConfig().gap_wait_periods * PLANT.control_period_s
    assert stats["predicted_steps"] == int(0.5 / wait_s)  # then the last wait is cut short
    assert events[-1]["ev"] == "level" and stats["stop_reason"] == "link_timeout"
    assert stats["longest_gap_s"] == pytest.approx(0.5)


# --- the session's LEVEL and why the env stopped --------------------------------------------
def test_level_is_idempotent_counted_and_records_the_stop_reason():
    env, emu, port, events, clock = fake_time()
    assert env.level("interrupted") is False  # no port opened yet: nothing to level
    assert env.link_stats()["stop_reason"] == "interrupted"
    env.reset(seed=0)
    assert env.link_stats()["stop_reason"] is None  # a reset runs again
    for _ in range(5):
        env.step(np.zeros(2))
    assert env.level() is True and env.level("error") is True
    stats = env.link_stats()
    assert stats["levels_sent"] == 1 and stats["stop_reason"] == "completed"
    assert [e["ev"] for e in events].count("level") == 1 and events[-1]["ev"] == "level"
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))  # the episode is over
    env.close()
    assert env.level() is True  # LEVEL was the last line; the port is closed
    assert env.link_stats()["levels_sent"] == 1
    assert env.link_stats()["stop_reason"] == "completed"
    with pytest.raises(ValueError, match=r"reason='done' is unknown; allowed: \('completed'"):
        env.level("done")


@pytest.mark.parametrize("fault, reason", [
    ("interrupt", "interrupted"), ("err", "plate_error"), ("nan", "error"),
    ("gone", "link_lost")])
def test_the_env_records_why_it_stopped(fault, reason):
    """An exit inside step() sets the stop reason (the env's wins over the caller's later
    one) and LEVEL goes out."""
    class Faulty(TransitPort):
        armed = False

        def write(self, data):
            if self.armed and data.startswith(b"$CMD"):
                if fault == "interrupt":
                    raise KeyboardInterrupt
                raise OSError("device unplugged")
            return super().write(data)

    clock = FakeClock()
    events = []
    emu = PlateEmulator(PLANT, EmulatorConfig(), events.append)
    port = Faulty(emu, clock)
    env = SerialPlateEnv(SerialConfig(), params=PLANT, decision=DEC, port=port, clock=clock,
                         sleep=clock.sleep)
    env.reset(seed=0)
    env.step(np.zeros(2))
    expected = {"interrupt": KeyboardInterrupt, "err": PlateFaultError, "nan": ValueError,
                "gone": SerialLinkError}[fault]
    with pytest.raises(expected):
        if fault == "err":
            port.inject(pr.encode(pr.Err(3, "servo")))
        elif fault == "nan":
            env.step(np.array([np.nan, 0.0]))
        port.armed = fault in ("interrupt", "gone")
        env.step(np.zeros(2))
    env.level("completed")
    stats = env.link_stats()
    assert stats["stop_reason"] == reason and stats["levels_sent"] == 1
    assert events[-1]["ev"] == "level"


def test_a_port_that_cannot_open_is_a_lost_link_with_nothing_to_level(tmp_path):
    from snnctl.hardware import PortOpenError

    env = SerialPlateEnv(SerialConfig(url=str(tmp_path / "no-such-tty")), params=PLANT,
                         decision=DEC)
    with pytest.raises(PortOpenError):
        env.reset(seed=0)
    assert env.link_stats()["stop_reason"] == "link_lost"
    assert env.level() is False and env.link_stats()["levels_sent"] == 0


def test_pty_a_finished_run_levels_the_plate_before_it_writes_anything(tmp_path, monkeypatch):
    """On a normal end, LEVEL reaches the plate before the first output is written (within
    the plate's watchdog, long before the figures), it is counted in metrics.json, and both
    the run and the link say why the run stopped."""
    from snnctl.metrics import MetricsParams
    from snnctl.runs import session as runner

    seen_level: list[bool] = []
    write = runner.write_trajectory_csv

    with Emulator(tmp_path, "--seed", "2") as emu:
        def first_write(*args, **kwargs):
            seen_level.append(emu.wait_for("level", timeout_s=0.4))
            return write(*args, **kwargs)

        monkeypatch.setattr(runner, "write_trajectory_csv", first_write)
        spec = runner.RunSpec(mode="serial", steps=300, plant=PLANT, task=DEC,
                              controller="lqr", metrics=MetricsParams(nperseg=64),
                              serial=SerialConfig(url=emu.path), progress="none",
                              plots=False, checkpoint_every=0, tb_every=0, tb_scalar_every=0)
        metrics = runner.run(spec, tmp_path / "run")
    assert seen_level[0] is True
    assert metrics["link"]["levels_sent"] >= 1
    assert metrics["stop_reason"] == "completed" and metrics["link"]["stop_reason"] == "completed"
