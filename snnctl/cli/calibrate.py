"""``snnctl-calibrate``: the guided calibration of a plate (:mod:`snnctl.hardware.calibrate`)
from the command line; it writes the config files that ``snnctl mode=serial`` uses.

Into ``--out DIR`` (``NAME`` = ``--name``):

* ``rig_NAME.yaml``: the :class:`~snnctl.hardware.config.RigCalibration` (``serial.rig``
  takes its path);
* ``serial/NAME.yaml``: a ``serial`` config (the port, the timing, ``rig:`` that file);
* ``plant/NAME.yaml``: a ``plant`` config: the host's plant model with the measured command
  delay, servo lag and sensor noise (walls on, as ``plant=rig``);
* ``calibration.json``: every measurement and fit, and the ``plate_config.h`` constants that
  would make the firmware's own calibration right (with ``--header``).

Then ``snnctl --config-dir DIR mode=serial plant=NAME serial=NAME ...`` runs on the
calibrated plate (the command is printed at the end).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from snnctl.common.io import atomic_write_json, atomic_write_text
from snnctl.hardware.calibrate import (
    HEADER_SCREEN,
    HEADER_SERVO,
    CalibrationConfig,
    CalibrationError,
    Hand,
    PortHand,
    PromptHand,
    RawPlate,
    calibrate,
    has_hand_hook,
    header_suggestions,
)
from snnctl.hardware.config import TIMINGS, SerialConfig, write_rig_file
from snnctl.hardware.link import PlateLink, SerialLinkError, _open_port, port_time
from snnctl.physics.params import PlantParams

HANDS = ("auto", "prompt", "port")
"""``--hand``: auto (the port's hook when it has one, i.e. hil://, else prompts), prompt (a
person), port (the port's hook; an error when it has none)."""
NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}\Z")
"""What ``--name`` may be (it names config files)."""
EXIT_USAGE = 2
EXIT_FAILED = 1
CALIBRATION_FILE = "calibration.json"
HELLO_TIMEOUT_S = 3.0
"""The HELLO handshake waits this long (an Uno resets when its port opens; its bootloader
runs 1-2 s before the sketch answers); also written into the serial config."""
PERSON_MOVED_M = 0.003
"""With a person's hand, a roll's fit starts once the ball has moved 3 mm (a finger lifted
late holds it still meanwhile)."""
DESCRIPTION = (
    "Calibrate a ball-on-plate: the touch screen (the ball held on the centre and the four "
    "corners: raw readings to metres), the servos (rolls from the centre: direction, gain, "
    "level trim) and a step test (the command delay and the servo lag, fitted with the "
    "project's plant model). On a real plate it tells you where to put the ball; on a "
    "hil:// plate the port's test hook puts it there. Writes a rig calibration and a plant "
    "and a serial config that `snnctl --config-dir DIR mode=serial plant=NAME serial=NAME` "
    "uses.")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="snnctl-calibrate", description=DESCRIPTION)
    p.add_argument("--url", required=True,
                   help="the plate's port: /dev/ttyUSB0, /dev/pts/N, hil:///abs/path/x.elf?...")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder for the config files (made if missing)")
    p.add_argument("--name", default="myrig",
                   help="name of the rig and of its configs (letters, digits, _ and -; "
                        "default: %(default)s)")
    p.add_argument("--timing", choices=TIMINGS, default="lockstep",
                   help="the firmware's timing (default: %(default)s)")
    p.add_argument("--baudrate", type=int, default=SerialConfig.baudrate,
                   help="the port's baud rate (default: %(default)s)")
    p.add_argument("--hand", choices=HANDS, default="auto",
                   help="who puts the ball in place: prompt (you, told where), port (the "
                        "hil:// port's test hook), auto (the port's hook when it has one; "
                        "default)")
    p.add_argument("--corner-m", type=float, default=CalibrationConfig.corner_m,
                   help="the corner marks are at (+-C, +-C) m from the plate centre "
                        "(default: %(default)s)")
    p.add_argument("--step-tilt-rad", type=float, default=CalibrationConfig.step_tilt_rad,
                   help="plate tilt of the step test, rad (default: %(default)s)")
    p.add_argument("--servo-limit-rad", type=float, default=0.10,
                   help="largest wire tilt the mechanics allow, rad, both axes (default: "
                        "%(default)s)")
    p.add_argument("--plant", action="append", metavar="NAME=VALUE", default=[],
                   help="a field of the host's plant model (PlantParams), repeatable, e.g. "
                        "--plant inertia_factor=0.667 for a hollow ball")
    p.add_argument("--header", default=None, metavar="PATH",
                   help="the firmware's plate_config.h: also compute the header constants "
                        "that make its own calibration right")
    return p


def _plant(items: Sequence[str]) -> PlantParams:
    values: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--plant {item!r} must be NAME=VALUE")
        name, text = item.split("=", 1)
        default = getattr(PlantParams(), name.strip(), None)
        try:
            value: Any = type(default)(text) if isinstance(default, (int, float)) \
                and not isinstance(default, bool) else text
        except ValueError:
            raise ValueError(f"--plant {item!r}: {text!r} is not a "
                             f"{type(default).__name__}") from None
        values[name.strip()] = value
    return PlantParams.from_kwargs(values)


def read_header(path: str) -> dict[str, float]:
    """The numeric ``#define`` values of a plate_config.h."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as err:
        raise ValueError(f"--header {path!r} cannot be read: {err.strerror or err}") from None
    values = {name: float(v) for name, v in re.findall(
        r"^#define\s+(\w+)\s+\(?([-+]?[0-9.]+)[UL]*\)?", text, flags=re.M)}
    missing = [k for k in HEADER_SERVO + HEADER_SCREEN if k not in values]
    if missing:
        raise ValueError(f"--header {path!r} lacks {missing} (is it the firmware's "
                         "plate_config.h?)")
    return values


def _hand(kind: str, port: Any) -> Hand:
    if kind == "port" or (kind == "auto" and has_hand_hook(port)):
        return PortHand(port)
    return PromptHand(ask=input, say=print)


def _yaml_value(v: Any) -> str:
    return repr(v) if isinstance(v, str) else str(v).lower() if isinstance(v, bool) else f"{v}"


def write_configs(out: Path, name: str, url: str, timing: str, baudrate: int, rig_file: Path,
                  plant_fields: dict[str, Any], comment: str) -> tuple[Path, Path]:
    """``plant/NAME.yaml`` and ``serial/NAME.yaml`` in ``out``: Hydra configs of the groups
    ``plant`` and ``serial`` (``--config-dir out``)."""
    head = "".join(f"# {line}\n" for line in comment.splitlines())
    plant = out / "plant" / f"{name}.yaml"
    plant.parent.mkdir(parents=True, exist_ok=True)
    lines = ["defaults:", "  - /schema/plant/plate@_here_", "  - _self_",
             "walls: true                  # a real rig: walls at the edge (as plant=rig)"]
    lines += [f"{k}: {_yaml_value(v)}" for k, v in plant_fields.items()]
    atomic_write_text(plant, head + "\n".join(lines) + "\n")
    serial = out / "serial" / f"{name}.yaml"
    serial.parent.mkdir(parents=True, exist_ok=True)
    lines = ["defaults:", "  - /schema/serial/default@_here_", "  - _self_",
             f"url: {url!r}", f"timing: {timing}", f"baudrate: {baudrate}",
             f"hello_timeout_s: {HELLO_TIMEOUT_S}", f"rig: {str(rig_file)!r}"]
    atomic_write_text(serial, head + "\n".join(lines) + "\n")
    return plant, serial


def main(argv: Sequence[str] | None = None) -> int:
    """``snnctl-calibrate --url PORT --out DIR [--name NAME]``: calibrate, write the configs."""
    args = build_parser().parse_args(argv)
    try:
        if not NAME_RE.match(args.name):
            raise ValueError(f"--name {args.name!r} must be 1-64 letters, digits, _ or -")
        cfg = CalibrationConfig(corner_m=args.corner_m, step_tilt_rad=args.step_tilt_rad)
        plant = _plant(args.plant)
        for flag, v, limit, what in (
                ("--corner-m", args.corner_m, plant.half_width_m, "half_width_m"),
                ("--step-tilt-rad", args.step_tilt_rad, plant.max_tilt_rad, "max_tilt_rad")):
            if v >= limit:
                raise ValueError(f"{flag} {v} must be < the plant's {what} = {limit}")
        if not 0 < args.servo_limit_rad <= 1:
            raise ValueError(f"--servo-limit-rad {args.servo_limit_rad} must be in (0, 1] rad")
        header = read_header(args.header) if args.header else None
        config = SerialConfig(url=args.url, timing=args.timing, baudrate=args.baudrate,
                              hello_timeout_s=HELLO_TIMEOUT_S)
        out = Path(args.out)
        port = _open_port(config)           # PortOpenError (a ValueError): exit 2
    except ValueError as exc:
        print(f"snnctl-calibrate: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    clock, sleep = port_time(port)
    link = PlateLink(port, config.url, config, clock, sleep)
    try:
        hand = _hand(args.hand, port)
        link.port.reset_input_buffer()
        hello = link.hello()
        print(f"snnctl-calibrate: {args.url}: {hello.firmware_id} (protocol {hello.version})")
        if isinstance(hand, PromptHand):
            cfg = dataclasses.replace(cfg, moved_m=PERSON_MOVED_M)
        servo_limit = (args.servo_limit_rad, args.servo_limit_rad)
        result = calibrate(RawPlate(link, config, plant.control_period_s), hand, plant, cfg,
                           args.name, servo_limit, plant.max_tilt_rad, say=print)
    except ValueError as exc:
        print(f"snnctl-calibrate: error: {exc}", file=sys.stderr)
        link.close()
        return EXIT_USAGE
    except (CalibrationError, SerialLinkError) as exc:
        print(f"snnctl-calibrate: error: {exc}", file=sys.stderr)
        link.close()
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("snnctl-calibrate: interrupted; nothing written", file=sys.stderr)
        link.close()
        return EXIT_FAILED
    link.close()
    out.mkdir(parents=True, exist_ok=True)
    comment = (f"snnctl-calibrate of {args.url} ({hello.firmware_id}), rig {args.name}\n"
               f"see {CALIBRATION_FILE} for the measurements")
    rig_file = write_rig_file(out / f"rig_{args.name}.yaml", result.rig, comment).resolve()
    plant_file, serial_file = write_configs(out, args.name, args.url, args.timing,
                                            args.baudrate, rig_file, result.plant_fields,
                                            comment)
    record = result.as_dict()
    record.update(url=args.url, timing=args.timing, firmware_id=hello.firmware_id)
    if header is not None:
        record["header_suggestions"] = header_suggestions(result, header)
        print("plate_config.h constants for this rig (then serial.rig=emulator):")
        for k, v in record["header_suggestions"].items():
            print(f"  #define {k} {v:g}")
    atomic_write_json(out / CALIBRATION_FILE, record)
    print(f"wrote {rig_file}, {plant_file}, {serial_file}, {out / CALIBRATION_FILE}")
    print(f"run on it: snnctl --config-dir {out.resolve()} mode=serial plant={args.name} "
          f"serial={args.name} controller=lqr")
    return 0


if __name__ == "__main__":
    sys.exit(main())
