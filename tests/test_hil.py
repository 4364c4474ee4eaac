"""Hardware in the loop: the reference firmware (``firmware/``) under simavr behind ``hil://``.

The module builds the firmware and the harness first (``make -C firmware``, ``make -C
firmware/hil``; nothing to do when they are up to date). Without the tools that is a failure
naming the Debian packages to install, not a skip: set ``SNNCTL_SKIP_HIL=1`` to skip these
tests on purpose.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from snnctl import protocol as pr
from snnctl.hardware.link import PortOpenError, register_url_handlers
from snnctl.hardware.urlhandlers import protocol_hil as hil

REPO = Path(__file__).resolve().parents[1]
FIRMWARE = REPO / "firmware"
BUILD = FIRMWARE / "build"
ELF = {"lockstep": BUILD / "snnctl_plate_lockstep.elf",
       "streaming": BUILD / "snnctl_plate_streaming.elf"}
ELF_LOCKSTEP, ELF_STREAMING = ELF["lockstep"], ELF["streaming"]
HARNESS = FIRMWARE / "hil" / "build" / "plate_hil"
HEADER = FIRMWARE / "snnctl_plate" / "plate_config.h"
SKIP_ENV = "SNNCTL_SKIP_HIL"
APT_PACKAGES = "gcc-avr avr-libc binutils-avr simavr libsimavr-dev libelf-dev pkg-config"
F = 16_000_000
"""The simulated ATmega328P's clock, Hz."""
CYCLES_PER_TICK = 8
"""Timer1 runs at F_CPU / 8: one 0.5 us tick is 8 cycles."""
EDGE_SLACK_CYCLES = 3
"""simavr delivers a pin edge at the next instruction boundary: up to 3 cycles late."""
FRAME_CYCLES = 320_000
"""One 20 ms servo frame."""
TWO_BYTE_TIMES_TICKS = 340
"""Two 10-bit bytes at the firmware's 117647 baud (115200 with U2X, UBRR 16) in Timer1 ticks:
the longest the firmware may leave its 2-byte receive FIFO unread."""
RAM_BYTES = 2048
FLASH_BYTES = 32768 - 512
"""The Uno's RAM, and its flash without the bootloader."""
ENV = {**os.environ, "HYDRA_FULL_ERROR": "0", "PYTHONUNBUFFERED": "1"}


def header() -> dict[str, float]:
    """The numeric #defines of plate_config.h."""
    out = {}
    for name, value in re.findall(r"^#define\s+(\w+)\s+\(?([-+]?[0-9.]+)[UL]*\)?",
                                  HEADER.read_text(), flags=re.M):
        out[name] = float(value)
    return out


H = header()


def _missing_tools() -> list[str]:
    missing = [t for t in ("make", "avr-g++", "avr-size", "gcc", "pkg-config")
               if shutil.which(t) is None]
    if not missing and subprocess.run(["pkg-config", "--exists", "simavr"]).returncode != 0:
        missing.append("simavr's pkg-config file (libsimavr-dev)")
    return missing


@pytest.fixture(scope="module", autouse=True)
def built():
    """The firmware and the harness, built (make: nothing when up to date)."""
    if os.environ.get(SKIP_ENV) == "1":
        pytest.skip(f"{SKIP_ENV}=1: the hardware-in-the-loop tests are skipped on purpose")
    missing = _missing_tools()
    if missing:
        pytest.fail(f"the HIL tests need {', '.join(missing)}: apt-get install -y "
                    f"--no-install-recommends {APT_PACKAGES} (or set {SKIP_ENV}=1 to skip "
                    "them)")
    for folder in (FIRMWARE, FIRMWARE / "hil"):
        proc = subprocess.run(["make", "-C", str(folder)], capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.fail(f"make -C {folder} failed:\n{proc.stdout}\n{proc.stderr}")
    register_url_handlers()


def make_sim(elf: Path = ELF_LOCKSTEP, **query) -> hil.HilSimulation:
    q = "&".join(f"{k}={v}" for k, v in query.items())
    return hil.HilSimulation(hil.HilOptions.from_url(f"hil://{elf}?{q}"))


def send(sim: hil.HilSimulation, body: bytes) -> None:
    sim.write(pr.frame(body))


def next_line(sim: hil.HilSimulation, timeout_s: float = 0.1) -> pr.Message | None:
    """The next line from the plate, parsed (None: none within timeout_s)."""
    limit = sim.cycle + int(timeout_s * F)
    if not sim.run_until(lambda: b"\n" in sim.rx, limit):
        return None
    nl = sim.rx.index(b"\n")
    line = bytes(sim.rx[:nl + 1])
    del sim.rx[:nl + 1]
    return pr.parse_line(line, pr.TO_HOST)


def next_pos(sim: hil.HilSimulation, timeout_s: float = 0.1) -> pr.Pos | None:
    while True:
        msg = next_line(sim, timeout_s)
        if msg is None or isinstance(msg, pr.Pos):
            return msg


def expected_ticks(tilt_urad: int, axis: int) -> int:
    """The firmware's pulse (Timer1 ticks) for a wire tilt: clamp, sign, Q20 gain, centre."""
    lim = int(H["TILT_X_LIMIT_URAD" if axis == 0 else "TILT_Y_LIMIT_URAD"])
    t = max(-lim, min(lim, tilt_urad))
    sign = int(H["SERVO_X_SIGN" if axis == 0 else "SERVO_Y_SIGN"])
    tpu = int(H["SERVO_TICKS_PER_US"])
    gain = int(H["LINKAGE_RATIO"] * H["SERVO_US_PER_RAD"] * tpu * 2 ** 20 / 1e6 + 0.5)
    centre = int(H["SERVO_X_CENTRE_US" if axis == 0 else "SERVO_Y_CENTRE_US"] * tpu + 0.5)
    ticks = centre + ((sign * t * gain + 2 ** 19) >> 20)
    return max(int(H["SERVO_PULSE_MIN_US"]) * tpu, min(int(H["SERVO_PULSE_MAX_US"]) * tpu, ticks))


def ideal_us(tilt_urad: int, axis: int) -> float:
    """The same pulse without fixed point (float), in microseconds."""
    lim = H["TILT_X_LIMIT_URAD" if axis == 0 else "TILT_Y_LIMIT_URAD"]
    t = max(-lim, min(lim, tilt_urad)) / 1e6
    sign = H["SERVO_X_SIGN" if axis == 0 else "SERVO_Y_SIGN"]
    centre = H["SERVO_X_CENTRE_US" if axis == 0 else "SERVO_Y_CENTRE_US"]
    return centre + sign * t * H["LINKAGE_RATIO"] * H["SERVO_US_PER_RAD"]


def pulses_after(sim, cycle: int, ch: int) -> list[tuple[int, int]]:
    return [(rise, w) for c, rise, w in sim.pulses if c == ch and rise > cycle]


def ticks_of(width_cycles: int) -> int:
    """A measured width in Timer1 ticks; asserts it is within the edge slack of a whole tick."""
    ticks = round(width_cycles / CYCLES_PER_TICK)
    assert abs(width_cycles - ticks * CYCLES_PER_TICK) <= EDGE_SLACK_CYCLES, width_cycles
    return ticks


def hil_url(timing: str, **query) -> str:
    q = "&".join(f"{k}={v}" for k, v in query.items())
    return f"hil://{ELF[timing]}" + (f"?{q}" if q else "")


def snnctl(args, cwd: Path, timeout: float = 600, check: bool = True):
    proc = subprocess.run([sys.executable, "-m", "snnctl.cli", *args], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"snnctl {args} failed ({proc.returncode}):\n{proc.stdout}\n"
                             f"{proc.stderr}")
    return proc


LOCKSTEP_RTO_MIN_S = 0.025
"""The lock-step build answers a CMD when the next 20 ms servo frame starts, so its round
trip is spread over a frame; a resend timeout below a frame (the link's 5 ms floor) resends
about 1 CMD in 400 early (7 in 3000 measured). One frame plus the line's byte times."""


def serial_run(cwd: Path, name: str, url: str, timing: str, *extra: str) -> Path:
    """``snnctl mode=serial`` against ``url`` into ``cwd/name``; returns the run folder."""
    snnctl(["mode=serial", f"serial.url='{url}'", f"serial.timing={timing}", "progress=none",
            "plots=false", f"hydra.run.dir={name}", *extra], cwd)
    return cwd / name


def trajectory_text(run: Path) -> list[list[str]]:
    """trajectory.csv's cells as text, without ``decision_us`` (the controller's wall-clock
    compute time: a measurement of the host machine, not of the run)."""
    with open(run / "trajectory.csv", newline="") as f:
        rows = list(csv.reader(f))
    drop = rows[0].index("decision_us")
    return [r[:drop] + r[drop + 1:] for r in rows]


# --- the build ----------------------------------------------------------------------------
def test_make_prints_flash_and_ram_and_fits_an_uno_with_half_to_spare():
    proc = subprocess.run(["make", "-C", str(FIRMWARE), "-B"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    sizes = re.findall(r"(\w+): flash (\d+) bytes \(budget (\d+)\), RAM (\d+) bytes static "
                       r"\(budget (\d+)\)", proc.stdout)
    print("\n".join(proc.stdout.splitlines()[-12:]))
    assert {s[0] for s in sizes} == {"snnctl_plate", "snnctl_plate_streaming",
                                     "snnctl_plate_lockstep"}
    for _, flash, flash_budget, ram, ram_budget in sizes:
        assert int(flash) <= int(flash_budget) == FLASH_BYTES // 2
        assert int(ram) <= int(ram_budget) == RAM_BYTES // 2


def test_static_ram_and_the_measured_stack_peak_leave_half_the_ram_free():
    """The harness paints the free RAM before reset; after a run with every kind of line,
    the stack's high-water mark plus the static RAM stay within half of the 2 kB."""
    sim = make_sim(ELF_STREAMING)
    try:
        send(sim, b"HELLO")
        for seq in range(20):
            send(sim, b"CMD,%d,%d,%d" % (seq, 1000 * seq, -2000 * seq))
            next_pos(sim)
        send(sim, pr.frame(b"CMD,2,1000,1000")[:-4] + b"00")
        send(sim, b"LEVEL")
        sim.fault("x_open", True)
        sim.run_for(0.3)
        peak, static = sim.stack_peak_bytes()
        print(f"RAM: {static} bytes static + {peak} bytes of stack at most = {static + peak} "
              f"of {RAM_BYTES}")
        assert 0 < peak and static + peak <= RAM_BYTES // 2
        assert sim.diag()["err_sent"] >= 1
    finally:
        sim.close()


# --- identity and calibration ---------------------------------------------------------------
def test_handler_rig_defaults_are_the_firmware_header():
    rig = hil.RIG_DEFAULTS
    assert rig["servo_centre_us"] == (H["SERVO_X_CENTRE_US"], H["SERVO_Y_CENTRE_US"])
    assert rig["servo_us_per_rad"] == H["SERVO_US_PER_RAD"]
    assert rig["servo_sign"] == (H["SERVO_X_SIGN"], H["SERVO_Y_SIGN"])
    assert rig["linkage_ratio"] == H["LINKAGE_RATIO"]


@pytest.mark.parametrize("timing,name", [("lockstep", "lockstep"),
                                         ("streaming", "streaming-50Hz")])
def test_hello_reports_protocol_version_and_firmware_id(timing, name):
    sim = make_sim(ELF[timing])
    try:
        send(sim, b"HELLO")
        msg = next_line(sim)
        while isinstance(msg, pr.Pos):        # streaming: samples come before the answer
            msg = next_line(sim)
        version = re.search(r'PLATE_FIRMWARE_VERSION "([^"]+)"', HEADER.read_text())[1]
        assert msg == pr.HelloReply(pr.PROTOCOL_VERSION, f"snnctl-plate-{version}-{name}")
        assert int(H["PLATE_PROTOCOL_VERSION"]) == pr.PROTOCOL_VERSION
    finally:
        sim.close()


# --- servos -----------------------------------------------------------------------------------
def test_commanded_tilts_give_the_expected_pulses_and_a_new_command_changes_them():
    """simavr 1.6's Timer1 mode 14 patched by the harness: every command's pulses are the ones
    computed from the calibration, to the timer tick; distinct commands give distinct pulses
    (unpatched, simavr keeps the first width); every frame is 20 ms exactly."""
    sim = make_sim()
    commands = [(0, 0), (50000, -20000), (-30000, 80000), (99000, 99000), (-1000, 1000), (0, 0)]
    measured = []
    try:
        for seq, (tx, ty) in enumerate(commands):
            send(sim, b"CMD,%d,%d,%d" % (seq, tx, ty))
            pos = next_pos(sim)
            assert pos is not None and pos.ack == seq
            applied = sim.cycle
            sim.run_for(0.05)
            got = []
            for axis in (0, 1):
                (rise, width), *_ = pulses_after(sim, applied, axis)
                ticks = ticks_of(width)
                assert ticks == expected_ticks(tx if axis == 0 else ty, axis)
                assert abs(ticks / 2 - ideal_us(tx if axis == 0 else ty, axis)) <= 0.5
                got.append(ticks)
            measured.append(tuple(got))
        print("commanded -> measured ticks:", list(zip(commands, measured)))
        assert len(set(measured[:-1])) == len(commands) - 1     # every change changed them
        assert measured[0] == measured[-1]
        for ch in (0, 1):
            rises = [r for c, r, _ in sim.pulses if c == ch]
            periods = np.diff(rises)
            assert np.all(np.abs(periods - FRAME_CYCLES) <= EDGE_SLACK_CYCLES), periods
    finally:
        sim.close()


def test_out_of_range_tilts_are_clamped_to_the_configured_limits():
    """The pulses measured for out-of-range commands are those of the limits; beyond the
    protocol's range the line is discarded (counted) and the pulses stay."""
    sim = make_sim()
    try:
        send(sim, b"CMD,1,250000,-1000000")
        assert next_pos(sim).ack == 1
        applied = sim.cycle
        sim.run_for(0.05)
        for axis, tilt in ((0, int(H["TILT_X_LIMIT_URAD"])), (1, -int(H["TILT_Y_LIMIT_URAD"]))):
            (_, width), *_ = pulses_after(sim, applied, axis)
            assert ticks_of(width) == expected_ticks(tilt, axis)
            assert abs(ticks_of(width) / 2 - ideal_us(tilt, axis)) <= 0.5
        assert sim.diag()["clamped"] == 2
        send(sim, b"CMD,2,2000000000,0")          # |tilt| > 1e9: not a valid line at all
        assert next_pos(sim, 0.06) is None
        d = sim.diag()
        assert d["discard_out_of_range"] == 1 and d["clamped"] == 2
        assert d["pulse_ticks_x"] == expected_ticks(int(H["TILT_X_LIMIT_URAD"]), 0)
    finally:
        sim.close()


def test_watchdog_levels_the_plate_within_half_a_second_of_the_last_cmd():
    sim = make_sim(ELF_STREAMING)
    try:
        send(sim, b"CMD,7,60000,-60000")
        sim.deliver_output()
        last_cmd = sim.cycle                      # the CMD's last byte is on the wire
        sim.run_for(0.7)
        centre = expected_ticks(0, 0)
        after = pulses_after(sim, last_cmd, 0)
        tilted = [r for r, w in after if ticks_of(w) == expected_ticks(60000, 0)]
        level = [r for r, w in after if ticks_of(w) == centre]
        assert tilted and level
        first_level = min(level)
        print(f"watchdog: last tilted pulse {(max(tilted) - last_cmd) / F:.3f} s, first level "
              f"pulse {(first_level - last_cmd) / F:.3f} s after the last CMD")
        assert first_level - last_cmd <= H["PLATE_WATCHDOG_US"] * 1e-6 * F
        assert max(tilted) - last_cmd >= 0.4 * F   # and not long before
        assert all(r < first_level for r in tilted)
        assert sim.diag()["watchdog_trips"] == 1
    finally:
        sim.close()


def test_level_levels_at_the_next_servo_frame():
    sim = make_sim(ELF_STREAMING)
    try:
        send(sim, b"CMD,1,-70000,40000")
        sim.run_for(0.1)
        send(sim, b"LEVEL")
        sim.deliver_output()
        sent = sim.cycle
        sim.run_for(0.05)
        for ch in (0, 1):
            (rise, width), *_ = pulses_after(sim, sent, ch)
            assert rise - sent <= FRAME_CYCLES
            assert ticks_of(width) == expected_ticks(0, ch)
        assert sim.diag()["levels"] == 1
    finally:
        sim.close()


# --- the protocol --------------------------------------------------------------------------
BAD_LINES = [
    pr.frame(b"CMD,2,1000,1000")[:-4] + b"00\n",             # corrupted: bad checksum
    b"$CMD,2,100",                                            # truncated (then '\n')
    pr.frame(b"CMD,2,100")[:12] + b"\n",                      # truncated after the '*'
    b"CMD,2,1000,1000*00\n",                                  # no '$'
    pr.frame(b"CMD,2,1000"),                                  # field count
    pr.frame(b"CMD,2,10x0,1000"),                             # not an integer
    pr.frame(b"CMD,2,+1000,1000"),                            # '+' is not allowed
    pr.frame(b"CMD,70000,1,1"),                               # seq out of range
    pr.frame(b"MOVE,2,1,1"),                                  # unknown type
    pr.frame(b"cmd,2,1,1"),                                   # types are upper case
    pr.frame(b"CMD,2," + b"0" * 70 + b"1,1"),                 # too long
    b"$" + b"9" * 100 + b"\n",                                # too long, no frame at all
    pr.frame("CMD,2,1,1\u00e9".encode("latin-1")),            # non-ASCII body
    pr.frame(b"CMD,2,1,1").lower(),                           # lower-case hex and type
    b"\n",                                                    # empty line
]


def test_corrupted_or_truncated_cmds_are_discarded_and_counted_by_the_firmware():
    """Each bad line is discarded by the firmware and counted (its counters, read from its
    RAM) under the reason the host's parser gives it; the plate neither answers nor moves."""
    sim = make_sim()
    try:
        send(sim, b"CMD,1,20000,20000")
        assert next_pos(sim).ack == 1
        before = sim.diag()
        expected = {r.value: 0 for r in pr.Reject}
        for line in BAD_LINES:
            data = line if line.endswith(b"\n") else line + b"\n"
            msg, reason = pr.try_parse(data, pr.TO_PLATE) if len(data) <= pr.MAX_LINE_BYTES \
                else (None, pr.Reject.TOO_LONG)
            assert msg is None, data
            expected[reason.value] += 1
            sim.write(data)
            assert next_line(sim, 0.025) is None, data      # no answer (one frame + a line)
        d = sim.diag()
        got = {r.value: d[f"discard_{r.value}"] - before[f"discard_{r.value}"] for r in pr.Reject}
        print("discards by reason:", got)
        assert got == expected
        assert d["lines_ok"] == before["lines_ok"] and d["cmds"] == before["cmds"]
        applied = sim.cycle
        sim.run_for(0.03)
        (_, w), *_ = pulses_after(sim, applied, 0)
        assert ticks_of(w) == expected_ticks(20000, 0)       # still the last valid command
        assert d["watchdog_trips"] == 0                      # (within 0.5 s of it)
        sim.write(pr.frame(b"CMD,2,0,0")[:-1] + b"\r\n")   # '\r' before '\n' is fine
        assert next_pos(sim).ack == 2
    finally:
        sim.close()


def test_lockstep_one_pos_per_cmd_and_a_resend_does_not_advance():
    sim = make_sim()
    try:
        send(sim, b"CMD,10,0,0")
        first = next_pos(sim)
        send(sim, b"CMD,11,0,0")
        second = next_pos(sim)
        period_us = second.t_us - first.t_us
        assert second.ack == 11 and 15_000 <= period_us <= 25_000    # one control period
        t_before = sim.cycle
        send(sim, b"CMD,11,0,0")                                     # a resend
        again = next_pos(sim)
        assert again.ack == 11
        assert sim.cycle - t_before < 0.01 * F                       # answered at once
        assert next_pos(sim, 0.05) is None                           # and only once
        d = sim.diag()
        assert d["resends"] == 1 and d["pos_sent"] == 3
    finally:
        sim.close()


def test_lockstep_answers_every_cmd_at_the_frame_that_applies_it():
    """200 CMDs, each sent as soon as the previous one was answered: every answer comes at
    the next servo frame (one frame per CMD, none skipped, whichever part of the main loop
    counted the frame), so the host's round trip is one control period and it never resends
    (a lost frame start once made 1 answer in 15 come a frame late)."""
    sim = make_sim()
    try:
        send(sim, b"CMD,0,0,0")
        next_pos(sim)
        answered = []
        for seq in range(1, 201):
            send(sim, b"CMD,%d,%d,%d" % (seq, 137 * seq % 9000, -71 * seq % 7000))
            start = sim.cycle
            assert next_pos(sim).ack == seq
            answered.append(sim.cycle - start)
        print(f"round trip: {min(answered) / F * 1e3:.2f} .. {max(answered) / F * 1e3:.2f} ms")
        assert max(answered) < FRAME_CYCLES + F * 0.002
        assert sim.diag()["resends"] == 0
    finally:
        sim.close()


def test_streaming_sends_pos_at_the_configured_rate_acking_the_last_cmd():
    sim = make_sim(ELF_STREAMING)
    try:
        first = next_pos(sim)
        assert first.ack == pr.ACK_NONE
        send(sim, b"CMD,3,0,0")
        seen = [next_pos(sim) for _ in range(20)]
        assert seen[-1].ack == 3
        dt = np.diff([p.t_us for p in seen[5:]])
        assert abs(np.mean(dt) - 1e6 / H["PLATE_STREAM_RATE_HZ"]) < 1e3
    finally:
        sim.close()


# --- the screen ------------------------------------------------------------------------------
def test_touch_is_zero_without_a_ball_and_the_position_is_calibrated():
    sim = make_sim(ELF_STREAMING)
    try:
        sim.set_screen_ball((0.0, 0.0, 0))
        next_pos(sim)
        pos = [next_pos(sim) for _ in range(5)]
        assert all(p.touch == 0 and p.x_um == 0 and p.y_um == 0 for p in pos)
        errors = []
        for x, y in ((0.03, -0.04), (-0.09, 0.08), (0.0, 0.0), (0.1, 0.1)):
            sim.set_screen_ball((x, y, 1))
            next_pos(sim)
            p = next_pos(sim)
            assert p.touch == 1
            errors.append(max(abs(p.x_um - x * 1e6), abs(p.y_um - y * 1e6)))
        print("position error um:", errors)
        assert max(errors) <= 300          # about one ADC count (220 mm / 864 counts)
    finally:
        sim.close()


def test_a_light_touch_is_below_the_pressure_threshold():
    sim = make_sim(ELF_STREAMING, touch_ohm=100000)
    try:
        sim.set_screen_ball((0.02, 0.02, 1))
        next_pos(sim)
        assert next_pos(sim).touch == 0
    finally:
        sim.close()


def test_an_open_screen_layer_is_reported_as_err_and_the_plate_levels():
    sim = make_sim(ELF_STREAMING)
    try:
        send(sim, b"CMD,1,50000,0")
        sim.run_for(0.1)
        sim.fault("x_open", True)
        errs = []
        for _ in range(40):
            msg = next_line(sim)
            if isinstance(msg, pr.Err):
                errs.append(msg)
                break
        assert errs and errs[0].code == int(H["PLATE_ERR_TOUCH_X_OPEN"]), errs
        cut = sim.cycle
        sim.run_for(0.05)
        (_, w), *_ = pulses_after(sim, cut, 0)
        assert ticks_of(w) == expected_ticks(0, 0)
        assert next_pos(sim).touch == 0
        sim.fault("x_open", False)
        sim.run_for(0.1)
        assert sim.diag()["sensor_fault"] == 0
    finally:
        sim.close()


def test_true_rig_constants_of_the_url_drive_the_servo_model():
    """A longer true linkage gives a smaller plate tilt for the same pulse, a centre offset a
    tilt at a level command."""
    sim = make_sim(linkage_ratio=3.3, servo_centre_us="1510,1500")
    try:
        send(sim, b"CMD,1,50000,0")
        next_pos(sim)
        sim.run_for(0.05)
        tilt = sim.servo_tilt_rad()
        us = expected_ticks(50000, 0) / 2
        slack = EDGE_SLACK_CYCLES / 16 / (H["SERVO_US_PER_RAD"] * 3.3)   # edge jitter, rad
        assert tilt[0] == pytest.approx((us - 1510) / (H["SERVO_US_PER_RAD"] * 3.3), abs=slack)
        assert tilt[0] < 0.05 * 3.0 / 3.3
        assert tilt[1] == pytest.approx(0.0, abs=slack)
    finally:
        sim.close()


# --- the port, its errors -----------------------------------------------------------------
def test_missing_elf_or_harness_is_one_line_naming_it_and_how_to_build_it(tmp_path):
    from snnctl.hardware.config import SerialConfig
    from snnctl.hardware.link import _open_port

    with pytest.raises(PortOpenError, match=r"firmware ELF '/nonexistent/x\.elf' does not "
                                            r"exist \(build it with `make -C firmware`\)"):
        _open_port(SerialConfig(url="hil:///nonexistent/x.elf"))
    lone = tmp_path / "fw" / "build" / "x.elf"
    lone.parent.mkdir(parents=True)
    shutil.copy(ELF_LOCKSTEP, lone)
    with pytest.raises(PortOpenError) as err:
        _open_port(SerialConfig(url=f"hil://{lone}"))
    message = str(err.value)
    assert "\n" not in message and str(tmp_path / "fw" / "hil" / "build" / "plate_hil") \
        in message and "make -C firmware/hil" in message
    with pytest.raises(PortOpenError, match=r"HIL harness '/nonexistent/plate_hil'"):
        _open_port(SerialConfig(url=f"hil://{ELF_LOCKSTEP}?harness=/nonexistent/plate_hil"))
    with pytest.raises(serial.SerialException, match=r"option 'sed' is unknown; allowed"):
        serial.serial_for_url(f"hil://{ELF_LOCKSTEP}?sed=1")
    with pytest.raises(serial.SerialException, match=r"corrupt_to_plate=1.5"):
        serial.serial_for_url(f"hil://{ELF_LOCKSTEP}?corrupt_to_plate=1.5")


def test_the_cli_exits_2_with_one_line_for_a_missing_harness(tmp_path):
    env = {**ENV, hil.HARNESS_ENV: str(tmp_path / "no_harness")}
    proc = subprocess.run([sys.executable, "-m", "snnctl.cli", "mode=serial",
                           f"serial.url=hil://{ELF_LOCKSTEP}", "steps=100", "eval.nperseg=16"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("snnctl: error")]
    assert len(errors) == 1 and "no_harness" in errors[0] and "make -C firmware/hil" \
        in errors[0], proc.stderr
    assert not list(tmp_path.rglob("trajectory.csv"))


def test_relative_path_is_taken_from_the_working_folder(monkeypatch):
    monkeypatch.chdir(FIRMWARE)
    port = serial.serial_for_url("hil://build/snnctl_plate_lockstep.elf")
    try:
        port.write(pr.HELLO_LINE)
        port.timeout = 0.1
        assert port.readline().startswith(b"$HELLO,1,")
        assert 0 < port.clock() < 0.1          # simulated time: the boot and the answer
    finally:
        port.close()


def test_harness_rejects_a_bad_command_with_one_line():
    p = subprocess.run([str(HARNESS), str(ELF_LOCKSTEP)], input="RUN 10 2\n", text=True,
                       capture_output=True, timeout=10)
    assert p.returncode == 2
    assert p.stdout.splitlines()[-1] == "ERROR stop=2 must be 0 or 1"


# --- the project's own host against the firmware ---------------------------------------------
TRAIN_STEPS = 10_000
"""Training budget of the BDM-SNN fixture: the recipe of ``+experiment=train_robust`` with
fewer env steps (its 100,000 took 3 min 10 s of wall time on this shared 2-core machine,
about 1 min of CPU; these 10,000 about 15 s). docs/workflows/firmware.md gives what either
achieves through the firmware."""
BALANCE_STEPS = 3000
"""60 s of simulated plate time at 50 Hz."""
IN_TARGET_MIN = 0.9
"""Required fraction of the last half of a 60 s run with the ball in the target."""


def trace_of(path: Path) -> dict:
    return json.loads(path.read_text())


def hil_speed(trace: dict) -> float:
    """Simulated seconds per wall second of a run (its trace)."""
    return trace["sim_s"] / trace["wall_s"]


def assert_levelled_last(trace: dict) -> None:
    """The firmware's last received line is LEVEL, it counted it, and the servos are level."""
    assert trace["host_lines"][-1][1] == pr.LEVEL_LINE.decode(), trace["host_lines"][-3:]
    assert trace["diag"]["levels"] >= 1
    for axis in (0, 1):
        assert round(trace["last_pulse_us"][axis] * 2) == expected_ticks(0, axis)


@pytest.fixture(scope="module")
def trained_snn(tmp_path_factory) -> Path:
    """A BDM-SNN trained in simulation by the recipe of ``+experiment=train_robust`` (with
    :data:`TRAIN_STEPS` env steps)."""
    cwd = tmp_path_factory.mktemp("train")
    t0 = time.perf_counter()
    snnctl(["+experiment=train_robust", f"steps={TRAIN_STEPS}", "plots=false",
            "checkpoint_every=0", "hydra.run.dir=trained"], cwd)
    print(f"training {TRAIN_STEPS} steps: {time.perf_counter() - t0:.1f} s wall")
    return cwd / "trained"


def test_lqr_balances_the_ball_for_60_simulated_seconds_through_the_firmware(tmp_path):
    trace_path = tmp_path / "trace.json"
    t0 = time.perf_counter()
    run = serial_run(tmp_path, "lqr", hil_url("lockstep", seed=0, trace=trace_path),
                     "lockstep", "controller=lqr", f"steps={BALANCE_STEPS}",
                     f"serial.rto_min_s={LOCKSTEP_RTO_MIN_S}")
    wall = time.perf_counter() - t0
    metrics = json.loads((run / "metrics.json").read_text())
    trace = trace_of(trace_path)
    frac = metrics["time_in_target_frac"]
    print(f"lock-step LQR through the firmware: in target (last half) {frac:.3f}, "
          f"{trace['sim_s']:.1f} simulated s, HIL speed {hil_speed(trace):.2f} simulated s per "
          f"wall s, snnctl {wall:.1f} s wall, stack peak {trace['stack_peak_bytes']} bytes, "
          f"rx gap max {trace['diag']['rx_gap_max_ticks'] / 2:.1f} us")
    assert metrics["completed"] and metrics["steps"] == BALANCE_STEPS
    assert trace["sim_s"] >= BALANCE_STEPS * 0.02
    assert frac >= IN_TARGET_MIN
    assert metrics["link"]["discards_total"] == 0 and metrics["link"]["resends"] == 0
    d = trace["diag"]
    assert d["rx_gap_max_ticks"] < TWO_BYTE_TIMES_TICKS and d["rx_overruns"] == 0
    assert d["watchdog_trips"] == 0 and d["tx_dropped"] == 0
    assert_levelled_last(trace)                       # LEVEL at the normal end


def test_a_bdm_snn_trained_in_simulation_balances_the_ball_through_the_firmware(tmp_path,
                                                                               trained_snn):
    """Streaming at 50 Hz, the trained weights frozen (learning off): the transfer alone."""
    trace_path = tmp_path / "trace.json"
    run = serial_run(tmp_path, "snn", hil_url("streaming", seed=0, trace=trace_path),
                     "streaming", f"checkpoint={trained_snn}", "task=robust",
                     "controller.learn=false", f"steps={BALANCE_STEPS}")
    metrics = json.loads((run / "metrics.json").read_text())
    trace = trace_of(trace_path)
    frac = metrics["time_in_target_frac"]
    print(f"streaming BDM-SNN ({TRAIN_STEPS} training steps) through the firmware: in target "
          f"(last half) {frac:.3f}, predicted steps {metrics['link']['predicted_steps']}, HIL "
          f"speed {hil_speed(trace):.2f} simulated s per wall s")
    assert metrics["completed"] and metrics["steps"] == BALANCE_STEPS
    assert frac >= IN_TARGET_MIN
    assert trace["diag"]["watchdog_trips"] == 0
    assert_levelled_last(trace)


@pytest.mark.parametrize("timing,faults", [("lockstep", {}),
                                           ("streaming", {"corrupt": 0.03, "drop": 0.01})])
def test_one_seed_gives_one_trajectory_bit_for_bit_through_snnctl(tmp_path, timing, faults):
    """Two ``snnctl mode=serial`` runs with one seed write the same trajectory.csv (every cell
    but the controller's wall-clock ``decision_us``): the host's clock is the port's simulated
    one. Streaming with corrupted and dropped lines too (resends, gaps)."""
    runs, traces = [], []
    for k in range(2):
        trace_path = tmp_path / f"trace{k}.json"
        url = hil_url(timing, seed=5, trace=trace_path, **faults)
        runs.append(serial_run(tmp_path, f"run{k}", url, timing, "controller=lqr", "steps=250",
                               "eval.nperseg=64"))
        traces.append(trace_of(trace_path))
    a, b = (trajectory_text(r) for r in runs)
    assert len(a) == 251 and a == b
    link = [json.loads((r / "metrics.json").read_text())["link"] for r in runs]
    assert link[0] == link[1]
    assert traces[0]["host_lines"] == traces[1]["host_lines"]     # same bytes, same cycles
    assert traces[0]["diag"] == traces[1]["diag"]
    if faults:
        assert sum(traces[0]["injected"].values()) > 0 and link[0]["discards_total"] > 0
    assert_levelled_last(traces[0])                   # LEVEL at the normal end


def test_ctrl_c_levels_the_plate(tmp_path):
    trace_path = tmp_path / "trace.json"
    url = hil_url("streaming", seed=0, trace=trace_path)
    proc = subprocess.Popen([sys.executable, "-m", "snnctl.cli", "mode=serial",
                             f"serial.url='{url}'", "serial.timing=streaming", "controller=lqr",
                             "steps=100000", "checkpoint_every=50", "progress=none",
                             "plots=false", "hydra.run.dir=cut"],
                            cwd=tmp_path, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    ckpt = tmp_path / "cut" / "checkpoint.pt"
    deadline = time.time() + 300
    while not ckpt.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (out, err)
    trace = trace_of(trace_path)
    metrics = json.loads((tmp_path / "cut" / "metrics.json").read_text())
    assert metrics["link"]["stop_reason"] == "interrupted"
    assert_levelled_last(trace)


def test_a_dead_link_ends_the_run_with_an_error_and_levels_the_plate(tmp_path):
    """Every answer of the plate lost: the host's link timeout, exit status 1, and LEVEL
    reached the firmware (its counter) and levelled the servos."""
    trace_path = tmp_path / "trace.json"
    url = hil_url("lockstep", seed=0, trace=trace_path, drop_to_host=0.999)
    proc = snnctl(["mode=serial", f"serial.url='{url}'", "controller=lqr", "steps=100",
                   "eval.nperseg=16", "progress=none", "hydra.run.dir=dead"], tmp_path,
                  check=False)
    assert proc.returncode == 1, proc.stderr
    assert "no HELLO answer" in proc.stderr
    assert_levelled_last(trace_of(trace_path))


def run_env(timing: str, steps: int, query: str, action=None):
    """The serial env over ``hil://`` with LQR in process: (infos, link stats, firmware
    counters, the simulation's traces)."""
    from snnctl.baselines.classical import LQRConfig, LQRController
    from snnctl.hardware.config import SerialConfig
    from snnctl.hardware.serial_env import SerialPlateEnv
    from snnctl.physics.decision import DecisionParams
    from snnctl.physics.params import PlantParams

    plant, dec = PlantParams(), DecisionParams()
    cfg = SerialConfig(url=f"hil://{ELF[timing]}?{query}", timing=timing,
                       max_episode_steps=steps)
    env = SerialPlateEnv(cfg, params=plant, decision=dec)
    ctl = LQRController(plant, dec, LQRConfig())
    obs, info = env.reset(seed=0)
    ctl.reset(1)
    infos = [info]
    sim = env.link.port.hil
    try:
        for k in range(steps):
            a = ctl.predict(obs[None])[0] if action is None else action(k, obs)
            obs, _, term, trunc, info = env.step(a)
            infos.append(info)
            if term or trunc:
                break
    finally:
        env.level("completed")
        sim.run_for(0.05)
        result = {"infos": infos, "stats": env.link_stats(), "diag": sim.diag(),
                  "lines": list(sim.lines), "host_lines": list(sim.host_lines),
                  "pulses": list(sim.pulses), "trajectory": np.array(sim.trajectory),
                  "injected": dict(sim.injected), "sim_s": sim.sim_s}
        env.close()
    return result


def in_target_last_half(infos) -> float:
    flags = [i["in_target"] for i in infos[1:]]
    return float(np.mean(flags[len(flags) // 2:]))


def test_resends_keep_a_noisy_line_alive_against_the_real_firmware():
    """The URL's faults: 5 % corrupted and 2 % dropped lines both ways; the firmware discards
    and counts every corrupted CMD, the host resends and the firmware counts the resends, the
    loop goes on."""
    r = run_env("lockstep", 500, "seed=1&corrupt=0.05&drop=0.02")
    inj, d, st = r["injected"], r["diag"], r["stats"]
    to_plate_corrupt = sum(v for k, v in inj.items() if k.startswith("to_plate:")
                           and not k.endswith("drop"))
    firmware_discards = sum(d[f"discard_{x.value}"] for x in pr.Reject)
    print("injected:", inj, "host resends:", st["resends"], "host discards:",
          st["discards_total"], "firmware discards:", firmware_discards, "firmware resends:",
          d["resends"])
    assert len(r["infos"]) - 1 == 500
    assert to_plate_corrupt > 0 and firmware_discards == to_plate_corrupt
    assert st["resends"] > 0 and d["resends"] > 0
    assert st["discards_total"] > 0 and d["watchdog_trips"] == 0
    assert in_target_last_half(r["infos"]) >= 0.8


@pytest.mark.parametrize("fault", ["nan_action", "port_error", "ctrl_c"])
def test_an_error_or_ctrl_c_inside_a_step_levels_the_plate(fault):
    """A non-finite action, a port that fails (a lost device) and Ctrl-C arriving inside a
    step: the env sends LEVEL, the firmware counts it and levels the servos."""
    from snnctl.hardware.config import SerialConfig
    from snnctl.hardware.serial_env import SerialPlateEnv

    env = SerialPlateEnv(SerialConfig(url=hil_url("lockstep", seed=0)))
    env.reset(seed=0)
    port = env.link.port
    sim = port.hil
    for _ in range(10):
        env.step(np.array([0.5, -0.5]))
    raised = {"nan_action": ValueError, "port_error": Exception,
              "ctrl_c": KeyboardInterrupt}[fault]
    action = np.array([np.nan, 0.0]) if fault == "nan_action" else np.array([0.5, -0.5])
    if fault != "nan_action":
        def broken(*args, **kwargs):
            raise OSError("device lost") if fault == "port_error" else KeyboardInterrupt

        port.read = broken                   # the next read fails: a lost device, or ^C
    try:
        with pytest.raises(raised):
            env.step(action)
        sim.run_for(0.05)
        assert sim.host_lines[-1][1] == pr.LEVEL_LINE
        assert sim.diag()["levels"] == 1
        assert [round(u * 2) for u in sim.pulse_us] == [expected_ticks(0, 0),
                                                       expected_ticks(0, 1)]
        assert env.link_stats()["stop_reason"] == {
            "nan_action": "error", "port_error": "link_lost", "ctrl_c": "interrupted"}[fault]
    finally:
        env.close()


# --- snnctl-calibrate against the HIL plate, with a deliberately wrong calibration ------------
TRUE_RIG = {"screen_x_m": 0.23, "screen_y_m": 0.215, "offset_x_m": 0.006, "offset_y_m": -0.004,
            "screen_sign_x": -1, "servo_centre_us": "1512,1490", "servo_sign": "1,1",
            "linkage_ratio": 3.3, "servo_tau_s": 0.05}
"""The simulated rig's true constants, all different from what the firmware's header and the
host's default rig (``emulator``: the identity) assume: a bigger and offset screen with x
reversed, servo centres 12 and -10 us off, the y servo reversed, a longer linkage (the plate
tilts 3.0 / 3.3 of what the firmware means), a slower servo (50 ms, the host assumes 30)."""
TOLERANCE = {"touch_centre_m": 0.0005, "touch_scale": 0.01, "point_error_m": 0.001,
             "tilt_gain": 0.04, "tilt_trim_rad": 0.0005, "servo_tau_s": 0.015,
             "total_delay_s": 0.012}
"""What snnctl-calibrate must find the true constants within (docs/workflows/firmware.md gives
the measured errors): the touch centre (m on the plate) and scale (relative), the largest
position error at the five points, the tilt gain (relative) and trim, the servo lag, and the
sum of the command delay and the servo lag; the signs and the delay in control periods
exactly."""


def true_constants() -> dict[str, tuple[float, float]]:
    """The host-side constants of :data:`TRUE_RIG` (the reference firmware reports um)."""
    width = (H["SCREEN_X_UM"], H["SCREEN_Y_UM"])
    true_width = (TRUE_RIG["screen_x_m"] * 1e6, TRUE_RIG["screen_y_m"] * 1e6)
    screen_sign = (H["SCREEN_X_SIGN"] * TRUE_RIG["screen_sign_x"],
                   H["SCREEN_Y_SIGN"] * H["SCREEN_Y_SIGN"])    # (the harness's default y)
    offset = (TRUE_RIG["offset_x_m"], TRUE_RIG["offset_y_m"])
    centre = [float(c) for c in TRUE_RIG["servo_centre_us"].split(",")]
    servo_sign = [float(c) for c in TRUE_RIG["servo_sign"].split(",")]
    fw_sign = (H["SERVO_X_SIGN"], H["SERVO_Y_SIGN"])
    fw_centre = (H["SERVO_X_CENTRE_US"], H["SERVO_Y_CENTRE_US"])
    us_per_rad = H["SERVO_US_PER_RAD"] * H["LINKAGE_RATIO"]
    out: dict[str, list[float]] = {k: [] for k in ("m_per_unit", "touch_centre", "touch_sign",
                                                   "tilt_sign", "tilt_gain", "tilt_trim_rad")}
    for k in range(2):
        um_per_m = screen_sign[k] * 1e6 * width[k] / true_width[k]    # raw um per m
        out["m_per_unit"].append(1.0 / abs(um_per_m))
        out["touch_centre"].append(-um_per_m * offset[k])
        out["touch_sign"].append(float(np.sign(um_per_m)))
        out["tilt_sign"].append(servo_sign[k] * fw_sign[k])
        out["tilt_gain"].append(H["LINKAGE_RATIO"] / TRUE_RIG["linkage_ratio"])
        out["tilt_trim_rad"].append((centre[k] - fw_centre[k]) * fw_sign[k] / us_per_rad)
    return {k: (v[0], v[1]) for k, v in out.items()}


def command_delay_s() -> float:
    """The true command delay of the lock-step firmware, measured in the HIL: from a CMD's
    first byte (sent as the host sends it, right after the previous answer) to the falling
    edge of the first servo pulse of its new width (when the servo has it), mean of a few."""
    sim = make_sim()
    delays = []
    try:
        send(sim, b"CMD,0,0,0")
        next_pos(sim)
        for seq in range(1, 6):
            sent = sim.cycle
            send(sim, b"CMD,%d,%d,0" % (seq, 20000 * (seq % 2 * 2 - 1)))
            next_pos(sim)
            sim.run_for(0.03)
            (rise, width), *_ = [(r, w) for r, w in pulses_after(sim, sent, 0)
                                 if ticks_of(w) != expected_ticks(20000 * ((seq - 1) % 2 * 2
                                                                           - 1), 0)]
            delays.append((rise + width - sent) / F)
            next_pos(sim, 0.001)
    finally:
        sim.close()
    return float(np.mean(delays))


def test_snnctl_calibrate_finds_the_true_constants_of_a_wrongly_calibrated_plate(tmp_path):
    """snnctl-calibrate against the HIL plate whose true rig differs from every constant the
    firmware and the host assume (:data:`TRUE_RIG`): the ball is placed by the port's hook,
    measured by the firmware. It must find the true constants within :data:`TOLERANCE`, and
    the configs it writes must make ``snnctl mode=serial`` balance the ball on that plate
    (which the uncalibrated host cannot)."""
    from snnctl.cli import calibrate as cli

    url = hil_url("lockstep", seed=0, **TRUE_RIG)
    out = tmp_path / "cal"
    t0 = time.perf_counter()
    assert cli.main(["--url", url, "--out", str(out), "--name", "hilrig",
                     "--header", str(HEADER)]) == 0
    wall = time.perf_counter() - t0
    record = json.loads((out / "calibration.json").read_text())
    truth = true_constants()
    rig, touch, step = record["rig"], record["touch"], record["step"]
    errors = {
        "touch_centre_m": max(abs(rig["touch_centre"][k] - truth["touch_centre"][k])
                              * truth["m_per_unit"][k] for k in range(2)),
        "touch_scale": max(abs(rig["touch_m_per_unit"][k] / truth["m_per_unit"][k] - 1)
                           for k in range(2)),
        "point_error_m": max(touch["errors_m"]),
        "tilt_gain": max(abs(rig["tilt_gain"][k] / truth["tilt_gain"][k] - 1) for k in range(2)),
        "tilt_trim_rad": max(abs(rig["tilt_trim_rad"][k] - truth["tilt_trim_rad"][k])
                             for k in range(2)),
        "servo_tau_s": abs(step["servo_tau_s"] - TRUE_RIG["servo_tau_s"]),
    }
    delay = command_delay_s()
    errors["total_delay_s"] = abs(step["total_s"] - (delay + TRUE_RIG["servo_tau_s"]))
    print(f"snnctl-calibrate: {wall:.1f} s wall; true command delay {delay * 1e3:.1f} ms, found "
          f"{step['delay_steps']} periods + servo lag {step['servo_tau_s'] * 1e3:.0f} ms "
          f"(true {TRUE_RIG['servo_tau_s'] * 1e3:.0f}); errors: "
          + ", ".join(f"{k} {v:.4g} (tolerance {TOLERANCE[k]:g})" for k, v in errors.items()))
    for k in ("touch_sign", "tilt_sign"):
        assert tuple(rig[k]) == truth[k], k
    assert step["delay_steps"] == round(delay / 0.02)
    for k, v in errors.items():
        assert v <= TOLERANCE[k], (k, v)
    assert {"SERVO_X_CENTRE_US", "LINKAGE_RATIO", "SCREEN_Y_ADC_AT_PLUS_EDGE"} \
        <= set(record["header_suggestions"])
    for name in ("rig_hilrig.yaml", "plant/hilrig.yaml", "serial/hilrig.yaml"):
        assert (out / name).is_file(), name

    # The configs it wrote, as a user passes them to mode=serial; and without them.
    common = ["controller=lqr", "steps=1000", "eval.nperseg=128", "progress=none",
              "plots=false"]
    snnctl(["--config-dir", str(out), "mode=serial", "plant=hilrig", "serial=hilrig",
            "hydra.run.dir=calibrated", *common], tmp_path)
    calibrated = json.loads((tmp_path / "calibrated" / "metrics.json").read_text())
    wrong = snnctl(["mode=serial", f"serial.url='{url}'", "hydra.run.dir=uncalibrated",
                    *common], tmp_path, check=False)
    uncal = json.loads((tmp_path / "uncalibrated" / "metrics.json").read_text()) \
        if (tmp_path / "uncalibrated" / "metrics.json").is_file() else {}
    print(f"LQR on the wrongly calibrated plate: in target (last half) "
          f"{calibrated['time_in_target_frac']:.3f} with the calibration, "
          f"{uncal.get('time_in_target_frac')} without (exit {wrong.returncode})")
    assert calibrated["time_in_target_frac"] >= IN_TARGET_MIN
    assert uncal.get("time_in_target_frac", 0.0) < 0.5
