"""How well ``snnctl-calibrate`` finds the true constants of a wrongly calibrated plate: the
HIL plate of tests/test_hil.py (``TRUE_RIG``: every screen and servo constant differs from
what the firmware and the host assume), calibrated with several seeds (sensor noise), each
error printed against the test's tolerance, then the largest of each.

Usage: ``python benchmarks/hil_calibration.py [--seeds 5]`` after ``make -C firmware && make
-C firmware/hil`` (about 25 s of wall time per seed).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from snnctl.cli import calibrate as cli  # noqa: E402
from tests.test_hil import (  # noqa: E402
    HEADER,
    TOLERANCE,
    TRUE_RIG,
    command_delay_s,
    hil_url,
    true_constants,
)


def errors_of(record: dict, delay_s: float) -> dict[str, float]:
    """The calibration's errors (the test's measures) from its calibration.json."""
    truth = true_constants()
    rig, touch, step = record["rig"], record["touch"], record["step"]
    return {
        "touch_centre_m": max(abs(rig["touch_centre"][k] - truth["touch_centre"][k])
                              * truth["m_per_unit"][k] for k in range(2)),
        "touch_scale": max(abs(rig["touch_m_per_unit"][k] / truth["m_per_unit"][k] - 1)
                           for k in range(2)),
        "point_error_m": max(touch["errors_m"]),
        "tilt_gain": max(abs(rig["tilt_gain"][k] / truth["tilt_gain"][k] - 1)
                         for k in range(2)),
        "tilt_trim_rad": max(abs(rig["tilt_trim_rad"][k] - truth["tilt_trim_rad"][k])
                             for k in range(2)),
        "servo_tau_s": abs(step["servo_tau_s"] - TRUE_RIG["servo_tau_s"]),
        "total_delay_s": abs(step["total_s"] - (delay_s + TRUE_RIG["servo_tau_s"])),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    args = p.parse_args()
    delay = command_delay_s()
    print(f"true command delay (CMD sent -> new pulse at the servo): {delay * 1e3:.1f} ms; "
          f"true servo lag {TRUE_RIG['servo_tau_s'] * 1e3:.0f} ms")
    worst: dict[str, float] = {}
    for seed in range(args.seeds):
        with tempfile.TemporaryDirectory() as out, contextlib.redirect_stdout(io.StringIO()):
            code = cli.main(["--url", hil_url("lockstep", seed=seed, **TRUE_RIG), "--out", out,
                             "--name", "bench", "--header", str(HEADER)])
            record = json.loads((Path(out) / "calibration.json").read_text()) \
                if code == 0 else None
        if record is None:
            print(f"seed {seed}: snnctl-calibrate failed (exit {code})")
            continue
        err = errors_of(record, delay)
        signs_ok = all(tuple(record["rig"][k]) == true_constants()[k]
                       for k in ("touch_sign", "tilt_sign"))
        step = record["step"]
        print(f"seed {seed}: signs {'right' if signs_ok else 'WRONG'}, delay "
              f"{step['delay_steps']} periods, lag {step['servo_tau_s'] * 1e3:.0f} ms; "
              + ", ".join(f"{k} {v:.3g}" for k, v in err.items()), flush=True)
        for k, v in err.items():
            worst[k] = max(worst.get(k, 0.0), v)
    print("largest: " + ", ".join(f"{k} {v:.3g} (tolerance {TOLERANCE[k]:g})"
                                  for k, v in worst.items()))


if __name__ == "__main__":
    main()
