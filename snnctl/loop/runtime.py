"""What a running run shows and how it stops: the progress display and the signals.

Ctrl-C or SIGTERM set a flag that the runner checks between steps (a second signal stops at
once); the runner then saves its outputs and raises :class:`RunInterrupted`, whose exit code
is 128 + the signal's number.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from snnctl.spec import RunSpec

EXIT_SIGINT = 130
"""Exit status of a run interrupted by Ctrl-C (128 + SIGINT)."""
EXIT_SIGTERM = 143
"""Exit status of a run interrupted by SIGTERM (128 + SIGTERM)."""
PROGRESS_WINDOW = 250
"""Steps the progress display averages over."""
PROGRESS_BAR_EVERY = 25
"""Steps between updates of the progress bar's figures."""


class RunInterrupted(RuntimeError):
    """The run stopped early on a signal; its checkpoint and partial outputs are on disk."""

    def __init__(self, run_dir: Path, step: int, signum: int):
        self.run_dir, self.step, self.signum = run_dir, step, signum
        name = signal.Signals(signum).name
        super().__init__(f"{name}: run stopped at step {step}; outputs saved in {run_dir}. "
                         f"Resume with: snnctl resume={run_dir}")

    @property
    def exit_code(self) -> int:
        return EXIT_SIGTERM if self.signum == signal.SIGTERM else EXIT_SIGINT


class Signals:
    """Turns SIGINT/SIGTERM into a flag checked between steps."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def _handler(self, signum, frame) -> None:
        if self.signum is not None:  # a second signal: stop now
            raise KeyboardInterrupt
        self.signum = signum

    @contextmanager
    def installed(self) -> Iterator[Signals]:
        old = {}
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                old[s] = signal.signal(s, self._handler)
            except ValueError:  # not the main thread: leave the handlers alone
                pass
        try:
            yield self
        finally:
            for s, h in old.items():
                signal.signal(s, h)


def want_bar(progress: str) -> bool:
    """A tqdm bar: asked for, or ``auto`` on a terminal."""
    return progress == "bar" or (progress == "auto" and sys.stderr.isatty())


class Progress:
    """A tqdm bar on a terminal, plain periodic log lines otherwise."""

    def __init__(self, spec: RunSpec, start: int):
        self.spec = spec
        self.bar = None
        self.t0 = time.perf_counter()
        self.start = start
        self.values: dict[str, list[float]] = {}
        self.mode = ("bar" if want_bar(spec.progress) else
                     "none" if spec.progress == "none" else "log")
        if self.mode == "bar":
            from tqdm import tqdm
            self.bar = tqdm(total=spec.steps, initial=start, unit="step",
                            desc=f"{spec.mode}:{spec.controller}", dynamic_ncols=True)

    def update(self, step: int, summary: Mapping[str, float]) -> None:
        """Show the running means of the step's ``summary`` values (last ``window`` steps)."""
        if self.mode == "none":
            return
        for k, v in summary.items():
            self.values.setdefault(k, []).append(float(v))
        if self.bar is not None:                  # mode "bar"
            self.bar.update(1)
            if step % PROGRESS_BAR_EVERY == 0:
                self.bar.set_postfix({k: f"{v:+.3g}" for k, v in self._means().items()})
        elif self.spec.log_every and step % self.spec.log_every == 0:
            rate = (step - self.start) / max(time.perf_counter() - self.t0, 1e-9)
            text = "  ".join(f"{k} {v:+.3g}" for k, v in self._means().items())
            print(f"[snnctl] step {step}/{self.spec.steps}  {rate:.0f} steps/s  "
                  f"(last {PROGRESS_WINDOW}) {text}", flush=True)
        if len(next(iter(self.values.values()), ())) > 2 * PROGRESS_WINDOW:
            for history in self.values.values():
                del history[:-PROGRESS_WINDOW]

    def _means(self) -> dict[str, float]:
        return {k: float(np.mean(v[-PROGRESS_WINDOW:])) for k, v in self.values.items()
                if "/" not in k}

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
