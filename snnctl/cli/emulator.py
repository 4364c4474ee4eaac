"""``snnctl-emulator``: the plate emulator (:mod:`snnctl.hardware.emulator`) behind a
pseudo-terminal, its command line, its JSON Lines event log."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import select
import signal
import sys
import time
import tty
from collections.abc import Sequence
from typing import Any

from snnctl.hardware.emulator import (
    EXIT_DISCONNECT,
    FIRMWARE_ID,
    IDLE_POLL_S,
    MODES,
    READ_CHUNK_BYTES,
    SCHEDULE_DROP,
    SCHEDULE_KINDS,
    STOP_GRACE_S,
    WATCHDOG_S,
    EmulatorConfig,
    PlateEmulator,
)
from snnctl.physics.params import PlantParams


# --- I/O ----------------------------------------------------------------------------
class _JsonLog:
    """JSON Lines event log, flushed per event."""

    def __init__(self, path: str | None):
        self._file = open(path, "a", encoding="utf-8") if path else None
        self._t0 = time.monotonic()

    def __call__(self, event: dict[str, Any]) -> None:
        if self._file is None:
            return
        event = {"wall_s": round(time.monotonic() - self._t0, 6), **event}
        self._file.write(json.dumps(event) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _parse_value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    if "," in text:
        return tuple(_parse_value(t) for t in text.split(","))
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def plant_from_args(args: argparse.Namespace) -> PlantParams:
    """The emulator's own :class:`PlantParams` from the CLI flags."""
    kw: dict[str, Any] = {}
    for item in args.plant or []:
        if "=" not in item:
            raise ValueError(f"--plant {item!r} must be name=value")
        name, value = item.split("=", 1)
        kw[name.strip()] = _parse_value(value)
    base = PlantParams.from_kwargs(kw)
    changes: dict[str, Any] = {}
    if args.delay_steps is not None:
        changes["delay_steps"] = args.delay_steps
    if args.inertia_factor is not None:
        changes["inertia_factor"] = args.inertia_factor
    if args.friction_scale != 1.0:
        changes["viscous_friction"] = base.viscous_friction * args.friction_scale
        changes["rolling_resistance"] = base.rolling_resistance * args.friction_scale
    if args.noise_scale != 1.0:
        changes["pos_noise_std_m"] = base.pos_noise_std_m * args.noise_scale
    if args.init_pos is not None:
        changes["init_pos_m"] = tuple(args.init_pos)
    if args.walls:
        changes["walls"] = True
    return base.replace(**changes)


DESCRIPTION = (
    "A simulated plate that speaks the serial protocol (v1, revision 1.1) on a pseudo-terminal, "
    "so that `snnctl mode=serial serial.url=/dev/pts/N` runs against it exactly as against a "
    "real rig. It prints the terminal's path (/dev/pts/N) as its first line on stdout, then "
    "runs the project's plant physics with its own parameters (a reality gap if they differ "
    "from the host's) until it is signalled or --exit-after-s passes. Faults can be injected "
    "into the lines it sends.")
"""``snnctl-emulator --help``'s description."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="snnctl-emulator", description=DESCRIPTION)
    p.add_argument("--mode", choices=MODES, default="lockstep",
                   help="lockstep: one POS answers each CMD (deterministic, as fast as the "
                        "host); realtime: a POS every control period of wall time, as a real "
                        "plate streams (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the plant's random streams and, separately, of the faults "
                        "(default: %(default)s)")
    g = p.add_argument_group("plant (the reality gap)")
    g.add_argument("--plant", action="append", metavar="NAME=VALUE",
                   help="any PlantParams field, repeatable (e.g. --plant servo_tau_s=0.05)")
    g.add_argument("--delay-steps", type=int, default=None,
                   help="command delay in control periods (default: the plant's)")
    g.add_argument("--friction-scale", type=float, default=1.0,
                   help="multiplies viscous_friction and rolling_resistance (default: 1)")
    g.add_argument("--noise-scale", type=float, default=1.0,
                   help="multiplies pos_noise_std_m (default: 1)")
    g.add_argument("--inertia-factor", type=float, default=None,
                   help="the ball's inertia factor kappa: 0.4 solid, 0.67 hollow (default: "
                        "the plant's)")
    g.add_argument("--init-pos", type=float, nargs=2, default=None, metavar=("X_M", "Y_M"),
                   help="the ball's start, m (default: random, as the plant draws it)")
    g.add_argument("--walls", action="store_true",
                   help="real-rig mode: walls at the edge (the ball bounces back)")
    g.add_argument("--respawn-s", type=float, default=1.0,
                   help="plate time after the ball left the plate until it is put back, s "
                        "(default: %(default)s)")
    f = p.add_argument_group("fault injection (on the lines the emulator sends)")
    f.add_argument("--corrupt-rate", type=float, default=0.0,
                   help="probability that a line (or a burst) is corrupted (default: 0)")
    f.add_argument("--drop-rate", type=float, default=0.0,
                   help="probability that a line (or a burst) is dropped (default: 0)")
    f.add_argument("--burst-len", type=int, default=1,
                   help="a fault repeats for this many consecutive lines (default: 1)")
    f.add_argument("--fault-max-consecutive", type=int, default=0,
                   help="at most this many faulted lines in a row (0: no limit)")
    f.add_argument("--fault-at", action="append", default=[], metavar="FIRST:COUNT[:KIND]",
                   help="a scheduled fault, repeatable: the lines FIRST .. FIRST+COUNT-1 the "
                        "plate sends (counted from 0, answers to resends included) are dropped "
                        f"or corrupted; KIND is one of {', '.join(SCHEDULE_KINDS)} (default: "
                        f"{SCHEDULE_DROP})")
    f.add_argument("--latency-s", type=float, default=0.0,
                   help="extra delay before each line, s (default: 0)")
    f.add_argument("--jitter-s", type=float, default=0.0,
                   help="plus a uniform random delay up to this, s (default: 0)")
    f.add_argument("--stall-after", type=int, default=-1,
                   help="after this many POS lines nothing passes for --stall-s (-1: never)")
    f.add_argument("--stall-s", type=float, default=0.0, help="the stall's length, s")
    f.add_argument("--disconnect-after", type=int, default=-1,
                   help="after this many POS lines close the terminal and exit with status "
                        f"{EXIT_DISCONNECT} (-1: never)")
    f.add_argument("--touch-loss-after", type=int, default=-1,
                   help="the first POS line that reports touch = 0 (-1: never)")
    f.add_argument("--touch-loss-frames", type=int, default=0,
                   help="how many POS lines report touch = 0 from then on")
    p.add_argument("--watchdog-s", type=float, default=WATCHDOG_S,
                   help="no CMD for this long (wall time) and the plate levels itself, s "
                        "(default: %(default)s)")
    p.add_argument("--firmware-id", default=FIRMWARE_ID,
                   help="the name HELLO answers with (default: %(default)s)")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="append a JSON Lines event log here (every line received and sent, "
                        "every fault injected)")
    p.add_argument("--exit-after-s", type=float, default=0.0,
                   help="exit after this many seconds of wall time (0: run until signalled)")
    return p


def fault_schedule_from_args(items: Sequence[str]) -> tuple[tuple[int, int, str], ...]:
    """The ``--fault-at FIRST:COUNT[:KIND]`` flags as an ``EmulatorConfig.fault_schedule``;
    ``ValueError`` naming a flag that does not parse."""
    out = []
    for item in items:
        parts = item.split(":")
        if len(parts) not in (2, 3):
            raise ValueError(f"--fault-at {item!r} must be FIRST:COUNT or FIRST:COUNT:KIND")
        try:
            first, count = int(parts[0]), int(parts[1])
        except ValueError:
            raise ValueError(f"--fault-at {item!r}: FIRST and COUNT must be integers") from None
        out.append((first, count, parts[2] if len(parts) == 3 else SCHEDULE_DROP))
    return tuple(out)


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    return EmulatorConfig(
        mode=args.mode, seed=args.seed, watchdog_s=args.watchdog_s, respawn_s=args.respawn_s,
        firmware_id=args.firmware_id, corrupt_rate=args.corrupt_rate, drop_rate=args.drop_rate,
        burst_len=args.burst_len, fault_max_consecutive=args.fault_max_consecutive,
        latency_s=args.latency_s, jitter_s=args.jitter_s, stall_after=args.stall_after,
        stall_s=args.stall_s, disconnect_after=args.disconnect_after,
        touch_loss_after=args.touch_loss_after, touch_loss_frames=args.touch_loss_frames,
        fault_schedule=fault_schedule_from_args(args.fault_at))


class _Stop(Exception):
    pass


def serve(master_fd: int, emu: PlateEmulator, log: _JsonLog, exit_after_s: float = 0.0) -> int:
    """I/O loop on the pty master until a signal, ``exit_after_s`` or a disconnect."""
    period = emu.plant.control_period_s
    realtime = emu.config.mode == "realtime"
    pending: list[tuple[float, bytes]] = []  # (due wall time, line), in order
    start = time.monotonic()
    next_tick = start + period
    while True:
        now = time.monotonic()
        if exit_after_s > 0 and now - start >= exit_after_s:
            return 0
        waits = [IDLE_POLL_S]
        if pending:
            waits.append(pending[0][0] - now)
        if realtime:
            waits.append(next_tick - now)
        ready, _, _ = select.select([master_fd], [], [], max(0.0, min(waits)))
        now = time.monotonic()
        out: list[tuple[bytes, float]] = []
        if ready:
            try:
                data = os.read(master_fd, READ_CHUNK_BYTES)
            except (BlockingIOError, InterruptedError):
                data = b""
            except OSError:  # no slave open (EIO): nothing to read
                data = b""
                time.sleep(IDLE_POLL_S)
            if data:
                out += emu.receive(data, now)
        if realtime and now >= next_tick:
            out += emu.tick(now)
            next_tick += period
            if now - next_tick > period:  # overloaded: resynchronise, do not burst
                next_tick = now + period
        else:
            emu.check_watchdog(now)
        for line, delay in out:
            pending.append((now + delay, line))
        if len(out) > 0 and any(d > 0 for _, d in out):
            pending.sort(key=lambda item: item[0])
        while pending and pending[0][0] <= time.monotonic():
            _, line = pending.pop(0)
            try:
                os.write(master_fd, line)
            except BlockingIOError:
                log({"ev": "overflow", "line": line.decode("ascii", "replace").strip()})
        if emu.disconnect:
            time.sleep(STOP_GRACE_S)  # let the host read the last frame, then hang up
            log({"ev": "disconnect", "frames": emu.frames})
            return EXIT_DISCONNECT


def _drain_input(master_fd: int, emu: PlateEmulator) -> None:
    """Process (log) what the host sent before a stop signal, answering nothing."""
    try:
        while select.select([master_fd], [], [], STOP_GRACE_S)[0]:
            data = os.read(master_fd, READ_CHUNK_BYTES)
            if not data:
                break
            emu.receive(data, time.monotonic())
    except (OSError, _Stop):
        pass


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``snnctl-emulator``; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        plant = plant_from_args(args)
        config = config_from_args(args)
    except ValueError as err:
        print(f"snnctl-emulator: {err}", file=sys.stderr)
        return 2
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    log = _JsonLog(args.log)
    emu = PlateEmulator(plant, config, log)

    def _on_signal(signum, frame):
        raise _Stop(signum)

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    log({"ev": "start", "path": path, "mode": config.mode,
         "plant": dataclasses.asdict(plant), "config": dataclasses.asdict(config)})
    print(path, flush=True)
    status = 0
    try:
        status = serve(master, emu, log, args.exit_after_s)
    except _Stop:
        status = 0
        _drain_input(master, emu)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        log({"ev": "exit", "status": status, "frames": emu.frames, "injected": emu.injected,
             "discards": emu.stats.discards})
        log.close()
        os.close(master)
        os.close(slave)
    return status


if __name__ == "__main__":
    sys.exit(main())
