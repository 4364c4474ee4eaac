"""NIR export speed: ``snnctl.experiments.export.export_run`` of a run folder, and its parts.

Times, in this process, ``--repeat`` times each (medians):

* **read**: ``snnctl.runs.checkpoint.read_checkpoint`` of the run (the reference: every use of a
  run folder pays it; the checkpoint holds the trajectory so far, so it grows with the run);
* **load**: :func:`snnctl.experiments.export.load_trained` (read + the controller rebuilt and
  loaded);
* **graph**: :func:`snnctl.experiments.export.to_nir` on the loaded controller;
* **write**: :func:`snnctl.experiments.export.write_nir` (``nir.write`` into memory, atomic write);
* **export**: :func:`snnctl.experiments.export.export_run`, all of it.

Prints each median and the ratio export / read. Without ``--run`` it first trains a
``bdm_snn`` run of ``--steps`` steps (5000: the default run) into a temporary folder.

    python benchmarks/bench_export.py [--run runs/.../RUN] [--steps 5000] [--repeat 10]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from snnctl.experiments import export
from snnctl.metrics import MetricsParams
from snnctl.runs import session as runner
from snnctl.runs.checkpoint import read_checkpoint
from snnctl.snn.config import BDMSNNConfig


def median_s(fn: Callable[[], object], repeat: int) -> float:
    times: list[float] = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", default=None, help="a bdm_snn run folder (default: train one)")
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--repeat", type=int, default=10)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(args.run) if args.run else Path(tmp) / "run"
        if args.run is None:
            spec = runner.RunSpec(steps=args.steps, controller_config=BDMSNNConfig(),
                                  metrics=MetricsParams(nperseg=256), checkpoint_every=0,
                                  progress="none", plots=False, tb_every=0, tb_scalar_every=0)
            runner.run(spec, run)
        out = Path(tmp) / "controller.nir"
        ctrl = export.load_trained(run)
        graph = export.to_nir(ctrl)
        read = median_s(lambda: read_checkpoint(run), args.repeat)
        load = median_s(lambda: export.load_trained(run), args.repeat)
        build = median_s(lambda: export.to_nir(ctrl), args.repeat)
        write = median_s(lambda: export.write_nir(graph, out, force=True), args.repeat)
        total = median_s(lambda: export.export_run(run, out, force=True), args.repeat)
        size_kb = out.stat().st_size / 1024
        ck_kb = (run / "checkpoint.pt").stat().st_size / 1024
    print(f"run: {run} (checkpoint {ck_kb:.0f} kB), NIR file {size_kb:.0f} kB, "
          f"medians of {args.repeat}")
    for name, t in (("read", read), ("load", load), ("graph", build), ("write", write),
                    ("export", total)):
        print(f"  {name:7s} {t * 1e3:8.1f} ms")
    print(f"  export / read = {total / read:.2f}")


if __name__ == "__main__":
    main()
