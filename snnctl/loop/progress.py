"""What a running loop shows: a progress bar on a terminal (tqdm: the current rate, the time
left, the running means of the plant's summary values such as the time in target), plain
lines otherwise (a log file, a sweep's job), or nothing."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Mapping
from typing import Any

from tqdm import tqdm

from snnctl.common.terminal import want_bar
from snnctl.loop.core import Callback, ClosedLoop

WINDOW = 250
"""Steps the running means (and a log line's rate) are taken over."""
BAR_EVERY = 25
"""Steps between updates of the bar's figures."""
LABELS = {"in_target": "in target"}
"""How the display names a summary value (others by their own name)."""


class Progress(Callback):
    """The display of one loop.

    Args:
        total: the steps of the whole run (a resumed run's bar starts where it stopped).
        label: what runs (``sim:bdm_snn``).
        progress: ``auto`` (a bar on a terminal, else lines), ``bar``, ``log`` or ``none``.
        log_every: steps between lines (``log``; 0: none).
        summary: the plant's per-step values (:meth:`snnctl.plants.base.Plant.summary`).
    """

    def __init__(self, total: int, label: str, progress: str, log_every: int,
                 summary: Any) -> None:
        self.total, self.label, self.log_every, self.summary = total, label, log_every, summary
        self.mode = ("bar" if want_bar(progress) else "none" if progress == "none" else "log")
        self.bar: Any = None
        self.values: dict[str, deque[float]] = {}
        self.times: deque[tuple[int, float]] = deque(maxlen=WINDOW + 1)

    def on_start(self, loop: ClosedLoop) -> None:
        step = loop.state.step
        self.times.append((step, time.perf_counter()))
        if self.mode == "bar":
            self.bar = tqdm(total=self.total, initial=step, unit="step", desc=self.label,
                            dynamic_ncols=True, smoothing=0.1)

    def on_step(self, loop: ClosedLoop, row: Mapping[str, Any]) -> None:
        if self.mode == "none":
            return
        step = loop.state.step
        self.times.append((step, time.perf_counter()))
        for k, v in self.summary(row).items():
            if "/" not in k:
                self.values.setdefault(k, deque(maxlen=WINDOW)).append(float(v))
        if self.bar is not None:
            self.bar.update(1)
            if step % BAR_EVERY == 0:
                self.bar.set_postfix_str(self._means(), refresh=False)
        elif self.log_every and step % self.log_every == 0:
            print(self.line(step), flush=True)

    def _means(self) -> str:
        return "  ".join(f"{LABELS.get(k, k)} {sum(v) / len(v):.3g}"
                         for k, v in self.values.items() if v)

    def rate(self) -> float:
        """Steps per second over the last :data:`WINDOW` steps."""
        (s0, t0), (s1, t1) = self.times[0], self.times[-1]
        return (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0

    def line(self, step: int) -> str:
        """A log line: the step, the rate and time left, the running means."""
        rate = self.rate()
        left = f"{(self.total - step) / rate:.0f} s left" if rate > 0 else "time left unknown"
        return (f"[snnctl] {self.label} step {step}/{self.total}  {rate:.0f} steps/s, "
                f"{left}  (means of the last {WINDOW}: {self._means()})")

    def on_end(self, loop: ClosedLoop, completed: bool) -> None:
        self.close()

    def close(self) -> None:
        """Close the bar (idempotent)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
