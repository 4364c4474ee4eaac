"""The serial env: isomorphic to the simulated env, fault handling, and end to end over a real
pseudo-terminal with the emulator as a subprocess."""

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from snnctl.controllers import RegionPolicyController
from snnctl.envs import BallOnPlateEnv, DecisionParams, PlantParams
from snnctl.hardware import (RigCalibration, SerialConfig, SerialLinkError, SerialPlateEnv,
                             protocol as pr)
from snnctl.hardware.emulator import EmulatorConfig, InProcessPort, PlateEmulator
from snnctl.hardware.serial_env import PlateFaultError

PLANT = PlantParams()
DEC = DecisionParams()
SUBPROCESS_TIMEOUT_S = 60


def in_process(plant=PLANT, config=SerialConfig(), **emu_kw):
    events = []
    emu = PlateEmulator(plant, EmulatorConfig(**emu_kw), events.append)
    port = InProcessPort(emu)
    env = SerialPlateEnv(config, params=PLANT, decision=DEC, port=port)
    return env, emu, port, events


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


def test_no_answer_resends_once_then_levels_and_names_the_port(tmp_path):
    """Over loop:// nobody answers (the host reads its own CMD back: unknown type)."""
    record = tmp_path / "record.json"
    config = SerialConfig(url="loop://", handshake=False, read_timeout_s=0.02,
                          record_path=str(record))
    env = SerialPlateEnv(config, params=PLANT, decision=DEC)
    t0 = time.monotonic()
    with pytest.raises(SerialLinkError, match=r"serial port loop://: no valid POS with "
                                              r"ack=0 .*within 0.02 s, twice") as err:
        env.reset(seed=0)
    assert time.monotonic() - t0 < 1.0
    assert err.value.port == "loop://"
    stats = env.link_stats()
    assert stats["resends"] == 1 and stats["timeouts"] == 2
    assert stats["discards"]["unknown_type"] == 2  # the two CMD lines echoed back
    assert stats["levels_sent"] == 1
    assert env.link.port.read(100) == pr.LEVEL_LINE  # LEVEL was the last thing sent
    assert json.loads(record.read_text())["link"]["resends"] == 1
    env.close()


def test_handshake_failure_names_the_port():
    config = SerialConfig(url="loop://", hello_timeout_s=0.02)
    env = SerialPlateEnv(config, params=PLANT, decision=DEC)
    with pytest.raises(SerialLinkError, match="loop://: no HELLO answer"):
        env.reset()


# --- over a real pseudo-terminal, emulator as a subprocess ----------------------------------
class Emulator:
    """The emulator as a subprocess; always killed on exit."""

    def __init__(self, tmp_path: Path, *flags: str):
        self.log_path = tmp_path / f"emu_{time.monotonic_ns()}.jsonl"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "snnctl.hardware.emulator", "--log", str(self.log_path),
             "--exit-after-s", str(SUBPROCESS_TIMEOUT_S), *flags],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.path = self.proc.stdout.readline().strip()
        if not self.path.startswith("/dev/"):
            self.kill()
            raise RuntimeError(f"emulator did not start: {self.proc.stderr.read()}")

    def events(self, kind=None):
        if not self.log_path.exists():
            return []
        out = [json.loads(line) for line in self.log_path.read_text().splitlines() if line]
        return [e for e in out if kind is None or e["ev"] == kind]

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


def test_pty_faults_counted_exactly_and_tilt_never_outside_limits(tmp_path):
    config_limit = 0.012  # below the decoder's far tilt (0.015): clipping must bite
    flags = ("--seed", "5", "--corrupt-rate", "0.05", "--drop-rate", "0.02")
    with Emulator(tmp_path, *flags) as emu:
        ctl = RegionPolicyController(PLANT, DEC)
        config = SerialConfig(url=emu.path, read_timeout_s=0.04, max_tilt_rad=config_limit)
        with SerialPlateEnv(config, params=PLANT, decision=DEC) as env:
            infos, failed = run(env, ctl, 1000)
            stats = env.link_stats()
        assert not failed and len(infos) == 1001
        assert emu.wait_for("level")
        faults = emu.events("fault")
        corrupt = {}
        for f in faults:
            if f["kind"] == "corrupt":
                corrupt[f["reason"]] = corrupt.get(f["reason"], 0) + 1
        drops = sum(f["kind"] == "drop" for f in faults)
        assert sum(corrupt.values()) > 20 and drops > 5  # the rates did inject
        expected = {r.value: corrupt.get(r.value, 0) for r in pr.Reject}
        assert stats["discards"] == expected
        # Every fault costs one resend; so does a reply later than the timeout, which then
        # also arrives twice (the second copy is stale). Nothing else does.
        assert stats["resends"] == drops + sum(corrupt.values()) + stats["stale"]
        assert stats["resends"] == len(emu.events("resend_answered"))
        cmds = emu.events("cmd")
        wire = np.array([[c["tx_urad"], c["ty_urad"]] for c in cmds])
        assert np.abs(wire).max() == round(config_limit * 1e6)  # reached, never exceeded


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
        with pytest.raises(SerialLinkError, match=f"{emu.path}: no valid POS with ack=20"):
            for _ in range(50):
                env.step(np.zeros(2))
        assert emu.wait_for("level")
        env.close()


HOST_SCRIPT = textwrap.dedent("""
    import faulthandler
    import signal
    import sys
    # Ctrl-C raises KeyboardInterrupt even when this process was started with SIGINT
    # ignored (a background job of a non-interactive shell inherits that).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    import numpy as np
    from snnctl.envs import PlantParams, DecisionParams
    from snnctl.controllers import RegionPolicyController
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
        assert not failed and stats["resends"] == 0
        assert [i["seq"] for i in infos] == list(range(61))
        # The plate streamed at its own rate: each step waited for the next sample (at least
        # one period), and a host that keeps up does not fall far behind.
        periods = infos[-1]["t_s"] / PLANT.control_period_s
        assert 0.9 * 60 <= periods <= 5 * 60


# --- the emulator's own behaviour ------------------------------------------------------------
def test_emulator_lockstep_resend_is_answered_without_advancing():
    emu = PlateEmulator(PLANT, EmulatorConfig())
    first = emu.receive(pr.encode_cmd(0, 1000, 0), now=0.0)
    again = emu.receive(pr.encode_cmd(0, 1000, 0), now=0.01)
    assert first == again and emu.frames == 1  # the same POS, one period of physics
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
    from snnctl.hardware.emulator import build_parser, plant_from_args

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
    in 36 %, leaves the plate in 20 % — issue 3's learning figures set these rates.)"""
    from snnctl.controllers.snn import BDMSNNController
    from snnctl.snn.config import BDMSNNConfig

    far = PLANT.replace(init_pos_min_m=0.05)
    sim = BallOnPlateEnv(params=far, decision=DEC)
    trained = BDMSNNController(far, DEC, BDMSNNConfig(), seed=2)
    obs, info = sim.reset(seed=2)
    trained.reset(1, seed=2)
    episode_steps = 0
    for _ in range(10_000):
        obs, r, term, trunc, info = sim.step(trained.predict(obs)[0])
        trained.observe(info["axis_reward"][None], info, np.array([term]))
        episode_steps += 1
        if term or trunc or episode_steps == 250:
            obs, info = sim.reset()
            trained.reset(1)
            episode_steps = 0
    trained.save(tmp_path / "snn.pt")
    ctl = BDMSNNController.load(tmp_path / "snn.pt")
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
                ctl.observe(info["axis_reward"][None], info, np.array([term]))
                steps += 1
                entered |= bool(info["in_target"])
                if term:
                    break
            stats = env.link_stats()
        assert emu.wait_for("level")
        cmds = emu.events("cmd")
        assert len(cmds) >= steps
        assert max(max(abs(c["tx_urad"]), abs(c["ty_urad"])) for c in cmds) <= limit * 1e6
    assert np.max(start_m) >= 0.05 - 0.005, f"the emulated ball started near the target: {start_m}"
    assert entered, f"the ball never entered the target region in {steps} steps"
    assert stats["discards_total"] == 0 and stats["resends"] == 0
    after = ctl.weights()
    assert not np.array_equal(after["StrD1"], before["StrD1"]), "R-STDP went on over the wire"


def test_level_does_not_wait_for_ever_on_a_stalled_port():
    """LEVEL is written and its drain bounded: a port whose output never empties (a pty
    whose reader stalled) does not hold the host — e.g. a Ctrl-C'd one — for ever."""
    from snnctl.hardware.serial_env import LEVEL_DRAIN_S, PlateLink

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
    from snnctl.hardware import protocol as pr
    assert port.written[-1] == pr.LEVEL_LINE
    assert LEVEL_DRAIN_S <= waited < LEVEL_DRAIN_S + 5.0     # bounded, not a speed figure
