"""TensorBoard logging of a run (``tb/`` in the run folder).

Scalars per axis (reward, error, in target) and the decision latency every
``tb_scalar_every`` steps; the plastic D1/D2 weights as histograms every ``tb_every`` steps
(controllers that expose ``weights()``), and the spike raster of the most recent decision
(``last_raster()``) kept then: at the end of the run they are saved
(:data:`snnctl.runfiles.RASTERS_FILE`) and the plot worker draws them, labelled, into
``plots/`` and as TensorBoard images; the config as text; the final metrics as scalars.
``tensorboard --logdir`` over a sweep folder shows the runs side by side.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.tensorboard.summary import scalar

from snnctl.loop.core import Callback, ClosedLoop
from snnctl.runfiles import read_rasters, write_rasters


class RunLogger:
    """Thin wrapper over ``torch.utils.tensorboard.SummaryWriter`` for one run."""

    def __init__(self, log_dir: Path, spec: Any, purge_step: int | None = None,
                 controller: Any = None):
        from torch.utils.tensorboard import SummaryWriter  # (tensorboard: ~0.5 s, only a run logs)

        self.spec = spec
        self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step or None)
        if not purge_step:
            text = spec.config_text or repr(spec)
            backend = getattr(controller, "backend", None)
            if isinstance(backend, str):     # what controller.backend=auto resolved to
                text += f"\n# the controller's backend: {backend}"
            self.writer.add_text("config", "```\n" + text + "\n```", 0)
        self.rasters: dict[int, dict[str, np.ndarray]] = {}
        """Step -> the spike raster logged then, per population (T, n) bool."""
        self._raster_of = controller if spec.tb_every and hasattr(controller,
                                                                  "record_raster") else None
        """The controller whose spike raster is logged (None: no raster)."""
        self._raster_lead = max(1, int(getattr(controller, "decision_period_steps", 1)))
        """Env steps between its decisions: the raster is recorded on that many steps
        before each logging step (so the most recent decision is one)."""
        self._arm_raster(purge_step or 0)

    def _arm_raster(self, step: int) -> None:
        """Record the decisions of the step after ``step`` if a raster is logged within
        ``_raster_lead`` steps (recording every decision costs ~13 us each)."""
        if self._raster_of is not None:
            left = (step + 1) % self.spec.tb_every
            self._raster_of.record_raster = left == 0 or left > self.spec.tb_every \
                - self._raster_lead

    def log_step(self, step: int, row: Mapping[str, Any], summary: Mapping[str, float],
                 controller: Any) -> None:
        """Every ``tb_scalar_every`` steps the plant's ``summary`` values of the step and the
        decision latency; every ``tb_every`` steps the controller's weights and raster."""
        spec, w = self.spec, self.writer
        if spec.tb_scalar_every and step % spec.tb_scalar_every == 0:
            # One event holding every scalar of the step (TensorBoard reads each tag as its
            # own curve): a sixth of the cost of one add_scalar per value.
            merged = scalar("decision_us", row["decision_us"])
            for name, value in summary.items():
                merged.value.extend(scalar(name, value).value)
            w._get_file_writer().add_summary(merged, step)   # (add_scalar's own writer)
        if spec.tb_every and step % spec.tb_every == 0:
            weights = getattr(controller, "weights", None)
            if callable(weights):
                for name, value in weights().items():
                    w.add_histogram(f"weights/{name}", np.asarray(value), step)
            raster = getattr(controller, "last_raster", None)
            if callable(raster):
                last = raster()
                if last:
                    self.rasters[step] = {k: np.asarray(v, dtype=bool) for k, v in last.items()}
        self._arm_raster(step)

    def log_final(self, metrics: Mapping[str, Any]) -> None:
        step = int(metrics.get("steps", 0) or 0)
        for key, value in metrics.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                self.writer.add_scalar(f"metrics/{key}", value, step)
            elif isinstance(value, Mapping):
                for k2, v2 in _flatten(key, value).items():
                    self.writer.add_scalar(f"metrics/{k2}", v2, step)

    def save_rasters(self, path: Path) -> Path | None:
        """Write the rasters kept (:data:`snnctl.runfiles.RASTERS_FILE`), after those a resumed
        run's folder holds from before; None: none kept."""
        if not self.rasters:
            return None
        before = read_rasters(path) if path.is_file() else {}
        return write_rasters(path, {**before, **self.rasters})

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()


def _flatten(prefix: str, d: Mapping[str, Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in d.items():
        key = f"{prefix}/{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(key, v))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[key] = float(v)
    return out


class TensorBoard(Callback):
    """The loop's TensorBoard logging: :class:`RunLogger` on every step."""

    def __init__(self, logger: RunLogger, summary: Any):
        self.logger, self.summary = logger, summary

    def on_step(self, loop: ClosedLoop, row: Mapping[str, Any]) -> None:
        self.logger.log_step(loop.state.step, row, self.summary(row), loop.controller)
