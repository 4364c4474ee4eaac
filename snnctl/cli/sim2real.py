"""``snnctl-sim2real``: the sim-to-real transfer of a trained BDM-SNN
(:mod:`snnctl.experiments.sim2real`) from the command line."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from snnctl.common.io import atomic_write_json
from snnctl.envs.ball_on_plate import BallOnPlateEnv
from snnctl.experiments.sim2real import (
    CONTROL_FILE,
    Sim2RealConfig,
    control,
    control_summary,
    run_calibration,
)
from snnctl.hardware.config import RIG_PRESETS, TIMINGS, SerialConfig
from snnctl.hardware.serial_env import SerialPlateEnv
from snnctl.runs.session import load_trained


def main(argv: Sequence[str] | None = None) -> int:
    """``snnctl-sim2real --checkpoint RUN --run-dir DIR (--url PORT | --emulate "FLAGS")``:
    calibrate, then control with R-STDP for ``--steps``."""
    p = argparse.ArgumentParser(
        prog="snnctl-sim2real",
        description="Carry a BDM-SNN trained in simulation to a plate (a real one over a serial "
                    "port, or the emulator with a reality gap): fit two global weight factors "
                    "so that its output neurons fire on the plate as they did in simulation, "
                    "then control the plate with online learning (R-STDP) on. Writes "
                    "sim2real.json, pm_rates_hist.png and sim2real_control.json into --run-dir.")
    p.add_argument("--checkpoint", required=True, metavar="RUN",
                   help="the trained BDM-SNN: a run folder or its checkpoint.pt")
    p.add_argument("--run-dir", required=True, metavar="DIR",
                   help="folder for the calibration's and the control's records")
    p.add_argument("--url", default=None, help="serial port of the target plate")
    p.add_argument("--emulate", default=None,
                   help='start the emulator with these flags, e.g. "--delay-steps 2 '
                        '--friction-scale 2 --noise-scale 3"')
    p.add_argument("--steps", type=int, default=1000, help="control steps after calibration")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the env resets (and of the emulator's plant)")
    p.add_argument("--no-calibration", action="store_true",
                   help="transfer the weights unchanged (the comparison without calibration)")
    p.add_argument("--rig", default=SerialConfig.rig, choices=sorted(RIG_PRESETS),
                   help=f"the plate's calibration preset (serial.rig; default {SerialConfig.rig})")
    p.add_argument("--timing", default=SerialConfig.timing, choices=TIMINGS,
                   help=f"lockstep or streaming (serial.timing; default {SerialConfig.timing})")
    p.add_argument("--baudrate", type=int, default=SerialConfig.baudrate,
                   help=f"the port's baud rate (serial.baudrate; default {SerialConfig.baudrate})")
    args = p.parse_args(argv)
    if (args.url is None) == (args.emulate is None):
        p.error("give exactly one of --url and --emulate")
    torch.set_num_threads(1)
    try:
        SerialConfig(url="loop://", rig=args.rig, timing=args.timing, baudrate=args.baudrate)
        controller, ck = load_trained(args.checkpoint, "bdm_snn")
    except ValueError as exc:  # CheckpointError: one line, nothing started or written
        print(f"snnctl: error: {exc}", file=sys.stderr)
        return 2
    plant, decision = ck.spec.plant, ck.spec.task
    emu = None
    try:
        url = args.url
        if args.emulate is not None:
            emu = subprocess.Popen([sys.executable, "-m", "snnctl.cli.emulator", "--seed",
                                    str(args.seed), *args.emulate.split()],
                                   stdout=subprocess.PIPE, text=True)
            if emu.stdout is None:
                raise RuntimeError("the emulator's stdout is not a pipe")
            url = emu.stdout.readline().strip()
        sim_env = BallOnPlateEnv(params=plant, decision=decision)
        config = SerialConfig(url=url, rig=args.rig, timing=args.timing,
                              baudrate=args.baudrate)
        with SerialPlateEnv(config, params=plant, decision=decision) as env:
            summary: dict[str, Any] = {"calibrated": not args.no_calibration,
                                       "emulator_flags": args.emulate, "url": url}
            if not args.no_calibration:
                result = run_calibration(controller, sim_env, env, args.run_dir,
                                         Sim2RealConfig(seed=args.seed))
                summary.update(result.summary())
            rec = control(controller, env, args.steps, seed=args.seed)
            summary["control"] = control_summary(rec, env.params.control_period_s)
            summary["link"] = env.link_stats()
        atomic_write_json(Path(args.run_dir) / CONTROL_FILE, summary)
        print(json.dumps(summary, indent=2))
    finally:
        if emu is not None:
            emu.terminate()
            emu.wait(timeout=10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
