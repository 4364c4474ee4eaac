"""snnctl-calibrate's measurements and fits without a plate (tests/test_hil.py runs it against
the firmware), the rig calibration files and the tilt gain."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from snnctl import protocol as pr
from snnctl.cli import calibrate as cli
from snnctl.hardware import calibrate as cal
from snnctl.hardware.config import (
    RigCalibration,
    SerialConfig,
    load_rig_file,
    write_rig_file,
)
from snnctl.physics.params import PlantParams

PLANT = PlantParams()


def test_roll_acceleration_recovers_the_drive_under_drag_and_noise():
    rng = np.random.default_rng(0)
    t = np.arange(60) * 0.02
    c, a = PLANT.viscous_friction, np.array([0.17, -0.05])
    rise = -np.expm1(-c * t) / c
    v0 = np.array([0.01, 0.0])
    x = 0.01 + v0 * rise[:, None] + a * ((t - rise) / c)[:, None]
    got, n = cal.roll_acceleration(t, x, 0.3, 0.0, c)
    np.testing.assert_allclose(got, a, rtol=1e-9)
    assert n == 45
    noisy, _ = cal.roll_acceleration(t, x + rng.normal(0, 5e-4, x.shape), 0.3, 0.0, c)
    assert np.all(np.abs(noisy - a) < 0.01)
    cut, n_cut = cal.roll_acceleration(t, x + np.array([0.06, 0.0]), 0.3, 0.0, c, edge_m=0.085)
    assert n_cut < 45
    with pytest.raises(ValueError, match="4 needed"):
        cal.roll_acceleration(t[:16], x[:16], 0.3, 0.0, c)


def test_fit_step_recovers_the_delay_and_the_lag_of_the_plant_model():
    truth = PLANT.replace(delay_steps=1, servo_tau_s=0.044)
    trials = []
    for axis in (0, 1):
        for d in (1.0, -1.0):
            start = np.zeros(2)
            start[axis] = -0.06 * d
            cmd = np.zeros((25, 2))
            cmd[:, axis] = 0.06 * d
            trials.append(cal.StepTrial(axis=axis, start_m=start, velocity_m_s=np.zeros(2),
                                        commands_rad=cmd, positions_m=np.zeros((25, 2))))
    positions = cal.simulate_steps(trials, truth)
    trials = [dataclasses.replace(t, positions_m=p) for t, p in zip(trials, positions)]
    fit = cal.fit_step(trials, PLANT, cal.CalibrationConfig(delay_rms_tolerance=1e-6))
    assert (fit.delay_steps, fit.servo_tau_s) == (1, 0.044) and fit.rms_m < 1e-9
    assert fit.total_s == pytest.approx(0.064)


class FakeHand:
    def __init__(self):
        self.at = (0.0, 0.0)

    def place(self, x_m, y_m, where):
        self.at = (x_m, y_m)

    def release(self):
        pass


class FakePlate:
    """Raw readings of a held ball through a linear screen ``raw = c + A p``."""

    def __init__(self, hand, centre, matrix):
        self.hand, self.centre, self.matrix = hand, np.asarray(centre), np.asarray(matrix)
        self.t_us = 0

    def hold(self, wire, steps):
        out = []
        for _ in range(steps):
            self.t_us += 20000
            raw = self.centre + self.matrix @ np.asarray(self.hand.at)
            out.append(pr.Pos(1, self.t_us, int(round(raw[0])), int(round(raw[1])), 1))
        return out

    def level(self):
        pass


def test_measure_touch_finds_centre_scale_and_signs_and_refuses_a_swapped_screen():
    hand = FakeHand()
    plate = FakePlate(hand, (5000.0, -3000.0), [[-9.5e5, 0.0], [0.0, 1.02e6]])
    fit = cal.measure_touch(plate, hand, cal.CalibrationConfig())
    assert fit.sign == (-1.0, 1.0)
    assert fit.centre == pytest.approx((5000.0, -3000.0), abs=1.0)
    assert fit.m_per_unit == pytest.approx((1 / 9.5e5, 1 / 1.02e6), rel=1e-4)
    assert max(fit.errors_m) < 1e-5
    swapped = FakePlate(hand, (0.0, 0.0), [[0.0, 1e6], [1e6, 0.0]])
    with pytest.raises(cal.CalibrationError, match="swapped"):
        cal.measure_touch(swapped, hand, cal.CalibrationConfig())


def test_no_ball_on_the_screen_is_one_clear_error():
    class Empty(FakePlate):
        def hold(self, wire, steps):
            return [p._replace(touch=0) for p in super().hold(wire, steps)]

    hand = FakeHand()
    with pytest.raises(cal.CalibrationError, match=r"ball on the centre: the ball was on the "
                                                   r"screen in 0 of 25 readings"):
        cal.measure_touch(Empty(hand, (0, 0), np.eye(2) * 1e6), hand, cal.CalibrationConfig())


def test_the_tilt_gain_scales_the_wire_tilt_and_the_applied_tilt_is_what_was_asked():
    rig = RigCalibration(tilt_gain=(0.8, 1.25), tilt_trim_rad=(0.004, -0.002),
                         tilt_sign=(1.0, -1.0))
    wire, applied = rig.wire_tilt_urad(np.array([0.04, 0.02]), 0.1)
    assert wire.tolist() == [int(0.04 / 0.8 * 1e6 + 4000), int(-0.02 / 1.25 * 1e6 - 2000)]
    np.testing.assert_allclose(applied, [0.04, 0.02], atol=2e-6)
    wire, _ = rig.wire_tilt_urad(np.array([0.1, 0.1]), 0.1)
    assert np.all(np.abs(wire) <= 100000)
    with pytest.raises(ValueError, match="tilt_gain"):
        RigCalibration(tilt_gain=(0.0, 1.0))


def test_a_rig_file_round_trips_and_serial_rig_takes_its_path(tmp_path):
    rig = RigCalibration(name="bench", touch_m_per_unit=(1.1e-6, 0.9e-6),
                         touch_centre=(120.0, -40.0), touch_sign=(-1.0, 1.0),
                         tilt_gain=(0.95, 1.02), tilt_trim_rad=(0.003, -0.001))
    path = write_rig_file(tmp_path / "rig.yaml", rig, "a comment\nsecond line")
    assert path.read_text().startswith("# a comment\n# second line\n")
    assert load_rig_file(path) == rig
    assert SerialConfig(rig=str(path)).calibration == rig
    (tmp_path / "bad.yaml").write_text("name: x\ntouch_sine: [1, 1]\n")
    with pytest.raises(ValueError, match=r"\['touch_sine'\] are not RigCalibration fields"):
        SerialConfig(rig=str(tmp_path / "bad.yaml"))
    with pytest.raises(ValueError, match=r"rig file '.*missing\.yaml': no such file"):
        SerialConfig(rig=str(tmp_path / "missing.yaml"))
    with pytest.raises(ValueError, match="rig='nope' is unknown; allowed: .* or a rig "
                                         "calibration file"):
        SerialConfig(rig="nope")


def test_header_suggestions_are_the_firmware_constants_of_the_measured_rig():
    header = {"SERVO_X_CENTRE_US": 1500.0, "SERVO_Y_CENTRE_US": 1500.0, "SERVO_X_SIGN": 1.0,
              "SERVO_Y_SIGN": -1.0, "SERVO_US_PER_RAD": 636.62, "LINKAGE_RATIO": 3.0,
              "SCREEN_X_UM": 220000.0, "SCREEN_Y_UM": 220000.0,
              "SCREEN_X_ADC_AT_MINUS_EDGE": 79.0, "SCREEN_X_ADC_AT_PLUS_EDGE": 943.0,
              "SCREEN_Y_ADC_AT_MINUS_EDGE": 79.0, "SCREEN_Y_ADC_AT_PLUS_EDGE": 943.0,
              "SCREEN_X_SIGN": 1.0, "SCREEN_Y_SIGN": -1.0}
    identity = RigCalibration()
    result = cal.CalibrationResult(rig=identity, plant_fields={}, touch=None, tilt=None,
                                   step=None)  # type: ignore[arg-type]
    same = cal.header_suggestions(result, header)
    for k in ("SERVO_X_CENTRE_US", "SERVO_Y_SIGN", "LINKAGE_RATIO",
              "SCREEN_X_ADC_AT_MINUS_EDGE", "SCREEN_Y_ADC_AT_PLUS_EDGE", "SCREEN_Y_SIGN"):
        assert same[k] == header[k], k
    us = 636.62 * 3.0
    rig = RigCalibration(tilt_trim_rad=(12 / us, -10 / us), tilt_sign=(1.0, -1.0),
                         tilt_gain=(3.0 / 3.3, 3.0 / 3.3), touch_sign=(-1.0, 1.0))
    got = cal.header_suggestions(dataclasses.replace(result, rig=rig), header)
    assert got["SERVO_X_CENTRE_US"] == 1512.0 and got["SERVO_Y_CENTRE_US"] == 1510.0
    assert got["SERVO_Y_SIGN"] == 1.0 and got["LINKAGE_RATIO"] == pytest.approx(3.3)
    assert got["SCREEN_X_SIGN"] == -1.0 and got["SCREEN_Y_SIGN"] == -1.0


@pytest.mark.parametrize("args, words", [
    (["--name", "my rig"], ["--name", "letters"]),
    (["--corner-m", "0.2"], ["--corner-m 0.2", "half_width_m"]),
    (["--plant", "servo_tau=0.1"], ["servo_tau"]),
    (["--header", "/nonexistent/plate_config.h"], ["--header", "cannot be read"]),
    (["--url", "/dev/no_such_port"], ["/dev/no_such_port", "cannot open"]),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, words):
    argv = ["--url", "loop://", "--out", str(tmp_path / "out"), *args]
    assert cli.main(argv) == cli.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("snnctl-calibrate: error:")
    for w in words:
        assert w in err[0]
    assert not (tmp_path / "out").exists()
