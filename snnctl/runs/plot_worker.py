"""A run's figures drawn off its critical path: a worker process that imports the plotting stack
(matplotlib, scipy.signal) and draws a made-up run's figures in memory (fonts, caches:
together over a second) while the run steps, and draws the run's figures at the end while the
run computes and writes its metrics.

The runner starts a :class:`PlotWorker` when the run begins (a context manager: leaving it
stops the worker), :meth:`PlotWorker.submit` s one :class:`PlotJob` when the trajectory is on
disk, and :meth:`PlotWorker.wait` s before it returns, so the figures are there when the run
is. The job is plain JSON on the worker's stdin (the plant kind whose figures it draws,
:meth:`snnctl.plants.base.Plant.draw`, and their keyword arguments); the worker runs exactly what
:func:`run_plot_job` runs in process, so the figures are the same whichever draws them. If
the worker cannot start or has died, the job runs in process (a dead worker's error is
logged); if the job fails, :meth:`PlotWorker.wait` raises with the worker's error. Leaving
the worker without waiting for a job (a failed or interrupted run) stops it at once (figures
are written atomically: none is left half-written). The worker runs in its own session (a
Ctrl-C at the terminal is the run's to handle), at a lower priority, and exits when its stdin
closes, so it never outlives the run.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from snnctl.plants.base import PLANTS, PlotJob

log = logging.getLogger(__name__)

WAIT_TIMEOUT_S = 600.0
"""Longest wait for the worker's figures before it is stopped and the run fails."""
ERROR_TAIL_CHARS = 4000
"""How much of the worker's error output a failure reports."""
SINGLE_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                      "NUMBA_NUM_THREADS")
"""Environment variables set to 1 in the worker (the thread pools of its maths libraries:
drawing gains nothing from more, and idle pool threads spin on the run's cores)."""
WORKER_NICENESS = 10
"""How much lower the worker's scheduling priority is than the run's (POSIX ``nice``)."""
_BOOT = ("import sys; root = {root!r}; sys.path.pop(0); "
         "sys.path.insert(0, root) if root not in sys.path else None; "
         "from snnctl.runs.plot_worker import main; sys.exit(main({kind!r}))")
"""The worker's ``-c`` program: the snnctl this process imported (not one in the working
directory; its folder first on the path only if it is not on it already)."""


def run_plot_job(job: PlotJob) -> None:
    """Run one plot job in this process (the worker's and the fallback's one code path): the
    plant's figures, then the run's spike rasters (any plant's)."""
    from snnctl.plants import raster_figures  # matplotlib: loaded only to draw

    PLANTS.get(job.plant).draw(**job.kwargs)
    run_dir = job.kwargs.get("run_dir")
    if run_dir is not None:
        raster_figures.draw_rasters(Path(run_dir))


class PlotWorker:
    """The worker process of one run (see the module docstring); ``start=False``: no process,
    the job runs in process when it is submitted."""

    def __init__(self, kind: str, start: bool = True) -> None:
        self._errors: IO[bytes] | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._job: PlotJob | None = None
        if not start:
            return
        env = dict(os.environ)
        env.update({name: "1" for name in SINGLE_THREAD_VARS})
        root = str(Path(__file__).resolve().parents[2])
        if os.name == "posix":
            detach: dict[str, Any] = {"start_new_session": True}
        else:
            detach = {"creationflags": getattr(subprocess, "CREATE_NEW_PROCESS_GROUP", 0)}
        try:
            self._errors = tempfile.TemporaryFile()
            self._proc = subprocess.Popen([sys.executable, "-c",
                                           _BOOT.format(root=root, kind=kind)],
                                          stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                          stderr=self._errors, env=env, **detach)
        except OSError as exc:
            log.warning("the plot worker did not start (%s); the figures are drawn in process",
                        exc)
            self._proc = None
            self._read_errors()

    def __enter__(self) -> PlotWorker:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def submit(self, job: PlotJob) -> None:
        """Hand ``job`` to the worker (or run it here if the worker is not running)."""
        self._job = job
        proc = self._proc
        if proc is not None and proc.poll() is None and proc.stdin is not None:
            try:
                proc.stdin.write(json.dumps(job._asdict()).encode() + b"\n")
                proc.stdin.close()
                return
            except OSError:                         # it died meanwhile: draw here instead
                pass
        if proc is not None:
            code = proc.poll()
            self.close()
            log.warning("the plot worker ended (status %s) before its job; the figures are "
                        "drawn in process. Its output: %s", code, self._last_errors or "none")
        self._job = None
        run_plot_job(job)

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
        self._proc = None
        errors = self._read_errors()
        if code != 0:
            what = "timed out" if code is None else f"exited with status {code}"
            raise RuntimeError(f"the plot worker {what} drawing the {job.plant} figures of "
                               f"{job.kwargs.get('run_dir')}:\n{errors}")
        if errors:
            sys.stderr.write(errors)               # its warnings, as if drawn in process

    def close(self) -> None:
        """Stop the worker now if it is still running (idempotent): a job not waited for is
        abandoned (its figures are written atomically, so none is left half-written)."""
        proc, self._proc = self._proc, None
        if proc is not None:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            if proc.stdin is not None:
                try:
                    proc.stdin.close()
                except OSError:
                    pass
        self._read_errors()

    _last_errors = ""

    def _read_errors(self) -> str:
        """The worker's error output so far (once; also kept in ``_last_errors``)."""
        if self._errors is None:
            return ""
        self._errors.seek(0)
        text = self._errors.read().decode(errors="replace")[-ERROR_TAIL_CHARS:]
        self._errors.close()
        self._errors = None
        self._last_errors = text
        return text


def main(kind: str) -> int:
    """The worker: import the plotting stack and warm it up with the figures of the plant
    kind ``kind``, then run the one job read from stdin (none if stdin closes first)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(os, "nice"):
        os.nice(WORKER_NICENESS)
    PLANTS.get(kind).warm_up()                       # (the work done ahead of the job)
    from snnctl.plants import raster_figures  # noqa: F401 - imported ahead of the job too
    line = sys.stdin.readline()
    if not line.strip():
        return 0                                     # closed without a job
    run_plot_job(PlotJob(**json.loads(line)))
    return 0
