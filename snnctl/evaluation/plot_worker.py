"""A run's figures drawn off its critical path: a worker process that imports the plotting stack
(matplotlib, scipy.signal) and draws a first figure in memory (fonts, caches: together over a
second) while the run steps, and draws the run's figures at the end while the run computes and
writes its metrics.

The parent starts :class:`PlotWorker` when the run begins, :meth:`PlotWorker.submit` s one
:class:`PlotJob` when the trajectory is on disk, and :meth:`PlotWorker.wait` s before it
returns, so the figures are there when the run is. The job is plain JSON on the worker's stdin
(the name of a function of :mod:`snnctl.evaluation.plots` and its keyword arguments); the
worker runs exactly what :func:`run_plot_job` runs in process, so the figures are the same
whichever draws them. If the worker cannot start or has died, the job runs in process; if the
job fails, :meth:`PlotWorker.wait` raises with the worker's error. The worker ignores Ctrl-C
(the parent decides what an interrupt means) and exits when its stdin closes, so it never
outlives the run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import IO, Any, NamedTuple

PLOT_FUNCTIONS = ("plot_run", "plot_returns")
"""The functions of :mod:`snnctl.evaluation.plots` a job may name."""
WAIT_TIMEOUT_S = 600.0
"""Longest wait for the worker's figures before it is stopped and the run fails."""
ERROR_TAIL_CHARS = 4000
"""How much of the worker's error output a failure reports."""
SINGLE_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                      "NUMBA_NUM_THREADS")
"""Environment variables set to 1 in the worker (the thread pools of its maths libraries)."""


class PlotJob(NamedTuple):
    """One call of a plotting function: ``snnctl.evaluation.plots.<function>(**kwargs)``."""

    function: str
    """One of :data:`PLOT_FUNCTIONS`."""
    kwargs: dict[str, Any]
    """Its keyword arguments, plain JSON (paths as strings)."""
    needs_metrics: bool
    """True if the function reads ``metrics.json`` (submit it only after that is written)."""


def run_plot_job(function: str, kwargs: dict[str, Any]) -> None:
    """Run one plot job in this process (the worker's and the fallback's one code path)."""
    if function not in PLOT_FUNCTIONS:
        raise ValueError(f"plot function {function!r} is unknown; allowed: {PLOT_FUNCTIONS}")
    from . import plots

    getattr(plots, function)(**kwargs)


class PlotWorker:
    """The worker process of one run (see the module docstring)."""

    def __init__(self) -> None:
        self._errors: IO[bytes] | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._job: PlotJob | None = None
        env = dict(os.environ)
        # The worker imports the same snnctl as this process, wherever it was imported from.
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        # One thread per maths library: drawing gains nothing from more, and their idle
        # threads spin on the cores the run is using.
        env.update({name: "1" for name in SINGLE_THREAD_VARS})
        try:
            self._errors = tempfile.TemporaryFile()
            self._proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                          stdout=subprocess.DEVNULL, stderr=self._errors,
                                          env=env)
        except OSError:
            self._proc = None                       # (submit runs the job in process)

    def submit(self, job: PlotJob) -> None:
        """Hand ``job`` to the worker (or run it here if the worker is not running)."""
        self._job = job
        proc = self._proc
        if proc is not None and proc.poll() is None and proc.stdin is not None:
            try:
                proc.stdin.write(json.dumps({"function": job.function,
                                             "kwargs": job.kwargs}).encode() + b"\n")
                proc.stdin.close()
                return
            except OSError:                         # it died meanwhile: draw here instead
                pass
        self.close()
        self._job = None
        run_plot_job(job.function, job.kwargs)

    def wait(self) -> None:
        """Wait for the submitted job's figures; raises ``RuntimeError`` with the worker's
        error if it failed."""
        proc, job = self._proc, self._job
        if proc is None or job is None:
            return
        try:
            code = proc.wait(timeout=WAIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            code = None
        errors = self._read_errors()
        self._proc = None
        if code != 0:
            what = "timed out" if code is None else f"exited with status {code}"
            raise RuntimeError(f"the plot worker {what} drawing {job.function}"
                               f"({job.kwargs.get('run_dir')}):\n{errors}")
        if errors:
            sys.stderr.write(errors)               # its warnings, as if drawn in process

    def close(self) -> None:
        """Stop the worker without a job (idempotent): close its stdin and reap it."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            if proc.stdin is not None:
                proc.stdin.close()
        except OSError:
            pass
        try:
            proc.wait(timeout=WAIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        self._read_errors()

    def _read_errors(self) -> str:
        if self._errors is None:
            return ""
        self._errors.seek(0)
        text = self._errors.read().decode(errors="replace")[-ERROR_TAIL_CHARS:]
        self._errors.close()
        self._errors = None
        return text


def main() -> int:
    """The worker: import the plotting stack, then run the one job read from stdin."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from . import plots

    plots.warm_up()                                  # (the work done ahead of the job)
    line = sys.stdin.readline()
    if not line.strip():
        return 0                                     # closed without a job
    job = json.loads(line)
    run_plot_job(str(job["function"]), dict(job["kwargs"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
