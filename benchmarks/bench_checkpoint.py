"""Checkpoint speed: plain data (loaded ``weights_only``) against format 1 (pickles).

Runs one ``bdm_snn`` simulation of ``--steps`` control steps (5000: the default run) on the
turbulent plate, rebuilds its live objects (controller, env, trajectory recorder) from the
checkpoint, and then times, in this process, alternating the two formats ``--repeat`` times:

* **save**: the session's writer (format 3: ``Checkpoint`` -> plain data -> ``torch.save``
  -> atomic write) against the format-1 writer it replaced (the same dict with
  the ``RunSpec``, the env's ``PlateBatch`` object and numpy arrays, pickled by
  ``torch.save``, same atomic write);
* **load**: file -> state ready to run: format 2 ``checkpoint.read_checkpoint`` (archive and CRC
  checks, ``torch.load(weights_only=True)``, typed decoding) plus ``env.set_state``, against
  format 1 ``torch.load(weights_only=False)`` plus assigning the unpickled ``PlateBatch``.

Each is measured on a disk folder (with fsync) and, when there is one, on ``/dev/shm``
(memory: the serialisation cost alone). Prints medians and the ratio format 2 / format 1
(< 1: the plain-data format is faster).

    python benchmarks/bench_checkpoint.py [--steps 5000] [--repeat 30]
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import torch

from snnctl.common.io import atomic_torch_save
from snnctl.envs import PlantParams
from snnctl.plants.base import plant_of
from snnctl.runs import checkpoint
from snnctl.runs import session as runner
from snnctl.snn.config import BDMSNNConfig

SHM = Path("/dev/shm")
"""A memory-backed folder (Linux), where the write costs no disk time."""


class Live(NamedTuple):
    """A finished run's state as a running session holds it: its checkpoint's fields and the
    live env (whose ``PlateBatch`` format 1 pickled)."""

    ck: checkpoint.Checkpoint
    env: Any


def old_save(live: Live, path: Path) -> None:
    """The format-1 writer (the session's checkpoint before plain data)."""
    ck, inner = live.ck, live.env.unwrapped
    state = {
        "version": 1, "spec": ck.spec, "step": ck.step, "episode": ck.episode,
        "completed": True, "controller_name": ck.controller_name, "controller": ck.controller,
        "env": {"batch": inner.batch, "needs_reset": inner._needs_reset}, "obs": ck.obs,
        "trajectory": ck.trajectory, "config_text": ck.config_text,
    }
    atomic_torch_save(path, state)


def old_load(path: Path, env: Any) -> dict:
    """The format-1 reader: unpickle everything, hand the ``PlateBatch`` to the env."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    if state.get("version") != 1:
        raise ValueError("not format 1")
    inner = env.unwrapped
    inner.batch = state["env"]["batch"]
    inner._needs_reset = state["env"]["needs_reset"]
    return state


def new_save(live: Live, path: Path) -> None:
    """The session's writer: the checkpoint's fields (the env's state as plain data) saved."""
    checkpoint.save_checkpoint(path, dataclasses.replace(live.ck,
                                                         env=live.env.unwrapped.get_state()))


def new_load(path: Path, env: Any) -> checkpoint.Checkpoint:
    ck = checkpoint.read_checkpoint(path)
    env.unwrapped.set_state(ck.env)
    return ck


def live_state(run_dir: Path) -> Live:
    """The checkpoint of ``run_dir`` and its env, restored."""
    ck = checkpoint.read_checkpoint(run_dir)
    env = plant_of(ck.spec).make_env(None)
    env.reset(seed=ck.spec.seed)
    env.unwrapped.set_state(ck.env)
    return Live(ck, env)


def timed(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def compare(live: Live, folder: Path, repeat: int) -> dict[str, list[float]]:
    """Alternating timings (s) of the four operations in ``folder``."""
    new_path, old_path = folder / "new.pt", folder / "old.pt"
    times: dict[str, list[float]] = {"save new": [], "save old": [], "load new": [],
                                     "load old": []}
    env = live.env
    for _ in range(repeat):
        times["save new"].append(timed(lambda: new_save(live, new_path)))
        times["save old"].append(timed(lambda: old_save(live, old_path)))
        times["load new"].append(timed(lambda: new_load(new_path, env)))
        times["load old"].append(timed(lambda: old_load(old_path, env)))
    return times


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        spec = runner.RunSpec(mode="sim", seed=0, steps=args.steps,
                              plant=PlantParams(turbulence_rate_hz=1.0),
                              controller="bdm_snn", controller_config=BDMSNNConfig(),
                              checkpoint_every=0, progress="none", plots=False, tb_every=0,
                              tb_scalar_every=0)
        t0 = time.perf_counter()
        runner.run(spec, run_dir)
        print(f"bdm_snn run of {args.steps} steps: {time.perf_counter() - t0:.1f} s")
        live = live_state(run_dir)
        # Both formats hold the same state: check it once before timing.
        new_save(live, Path(tmp) / checkpoint.CHECKPOINT_FILE)
        old_save(live, Path(tmp) / "old.pt")
        new_ck = checkpoint.read_checkpoint(Path(tmp) / checkpoint.CHECKPOINT_FILE)
        old_state = torch.load(Path(tmp) / "old.pt", weights_only=False)
        if new_ck.step != old_state["step"] or any(
                not (new_ck.trajectory[k] == v).all() for k, v in old_state["trajectory"].items()):
            raise SystemExit("the two formats do not hold the same run")
        sizes = {"new": (Path(tmp) / checkpoint.CHECKPOINT_FILE).stat().st_size,
                 "old": (Path(tmp) / "old.pt").stat().st_size}
        print(f"checkpoint size: plain data {sizes['new'] / 1e3:.0f} kB, format 1 "
              f"{sizes['old'] / 1e3:.0f} kB")
        folders = [("disk", Path(tmp) / "bench")]
        if SHM.is_dir():
            folders.append(("/dev/shm", Path(tempfile.mkdtemp(dir=SHM))))
        try:
            for label, folder in folders:
                folder.mkdir(exist_ok=True)
                times = compare(live, folder, args.repeat)
                med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
                print(f"{label} ({args.repeat} alternating repeats, median ms):")
                for op in ("save", "load"):
                    ratio = med[f"{op} new"] / med[f"{op} old"]
                    print(f"  {op}: plain data {med[f'{op} new']:7.2f} ms   format 1 "
                          f"{med[f'{op} old']:7.2f} ms   ratio new/old {ratio:.2f}")
        finally:
            for label, folder in folders:
                if label == "/dev/shm":
                    shutil.rmtree(folder, ignore_errors=True)
            live.env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
