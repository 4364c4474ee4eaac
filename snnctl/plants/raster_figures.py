"""Labelled spike rasters of a run: the decisions a run's TensorBoard logger kept
(:data:`snnctl.runfiles.RASTERS_FILE`) drawn with a time axis (network steps of the decision)
and one labelled band per population, into ``plots/spike_raster.png`` (the last decision) and
as TensorBoard images (tag ``spike_raster``, one per kept decision, at most
:data:`TB_RASTERS_MAX` evenly spaced) in an event file of their own in ``tb/``.

The plot worker draws them after the plant's figures, for every plant
(:mod:`snnctl.runs.plot_worker`); a run without rasters (a controller that does not spike,
``tb_every=0``) draws none.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from tensorboard.compat.proto.event_pb2 import Event  # the tensorboard package, not torch's
from tensorboard.compat.proto.summary_pb2 import Summary
from tensorboard.summary.writer.event_file_writer import EventFileWriter

from snnctl.common.figures import layout, png_bytes, save_figure
from snnctl.runfiles import PLOTS_DIR, RASTERS_FILE, read_rasters

RASTER_FILE = "spike_raster.png"
"""The figure of the last kept decision's raster, in ``plots/``."""
TB_DIR = "tb"
"""The run's TensorBoard folder."""
TB_TAG = "spike_raster"
"""TensorBoard tag of the raster images."""
TB_SUFFIX = ".rasters"
"""Suffix of the raster images' event file (beside the run's own)."""
TB_RASTERS_MAX = 20
"""Most raster images written to TensorBoard (its image dashboard keeps about ten per tag)."""
RASTER_SIZE_IN = (7.0, 5.0)
"""Size of a raster figure, inches."""
RASTER_MARGINS = {"left": 0.16, "right": 0.97, "bottom": 0.11, "top": 0.92}
"""Margins of a raster figure (room for the population labels)."""


def raster_figure(raster: Mapping[str, np.ndarray], step: int) -> Figure:
    """The raster of one decision: per population, (T, n) bool spikes; one cell per neuron
    and network step (a spike filled in its population's colour), one labelled band per
    population in the network's order from the top, network steps to the right."""
    names = [n for n in raster if np.asarray(raster[n]).ndim == 2]
    T = max((np.asarray(raster[n]).shape[0] for n in names), default=0)
    rows = sum(np.asarray(raster[n]).shape[1] for n in names)
    image = np.ones((max(rows, 1), max(T, 1), 3))
    fig = Figure(figsize=RASTER_SIZE_IN)
    ax = fig.add_subplot(1, 1, 1)
    ticks, labels, row = [], [], 0
    for k, name in enumerate(names):
        spikes = np.asarray(raster[name], dtype=bool)
        n = spikes.shape[1]
        image[row:row + n, :spikes.shape[0]][spikes.T] = to_rgb(f"C{k % 10}")
        ticks.append(row + (n - 1) / 2)
        labels.append(f"{name} ({n})")
        row += n
        if row < rows:
            ax.axhline(row - 0.5, color="0.75", lw=0.6)
    ax.imshow(image, aspect="auto", interpolation="nearest",
              extent=(-0.5, max(T, 1) - 0.5, max(rows, 1) - 0.5, -0.5))
    ax.set_yticks(ticks, labels, fontsize=8)
    ax.set_xlabel("network time step within the decision")
    ax.set_title(f"Spikes of the decision at env step {step} (plate 0, first axis)",
                 fontsize=10)
    layout(fig)
    fig.subplots_adjust(**RASTER_MARGINS)
    return fig


def draw_rasters(run_dir: Path) -> list[Path]:
    """Draw a run folder's kept rasters (if any): ``plots/spike_raster.png`` and the
    TensorBoard images. Returns the paths written (the PNG and the event file)."""
    path = Path(run_dir) / RASTERS_FILE
    if not path.is_file():
        return []
    rasters = read_rasters(path)
    if not rasters:
        return []
    steps = sorted(rasters)
    last = steps[-1]
    written = [save_figure(raster_figure(rasters[last], last),
                           Path(run_dir) / PLOTS_DIR / RASTER_FILE)]
    keep = np.unique(np.linspace(0, len(steps) - 1, min(len(steps), TB_RASTERS_MAX))
                     .round().astype(int))
    written.append(write_tb_images(Path(run_dir) / TB_DIR,
                                   [(steps[k], png_bytes(raster_figure(rasters[steps[k]],
                                                                       steps[k])))
                                    for k in keep]))
    return written


def write_tb_images(logdir: Path, images: list[tuple[int, bytes]]) -> Path:
    """Write PNG images (step, bytes) under :data:`TB_TAG` into an event file of their own
    in ``logdir`` (TensorBoard merges a folder's event files)."""
    writer = EventFileWriter(str(logdir), filename_suffix=TB_SUFFIX)
    try:
        for step, png in images:
            height, width = _png_size(png)
            image = Summary.Image(height=height, width=width, colorspace=3,
                                  encoded_image_string=png)
            writer.add_event(Event(step=step, summary=Summary(
                value=[Summary.Value(tag=TB_TAG, image=image)])))
    finally:
        writer.close()
    return max(logdir.glob(f"*{TB_SUFFIX}"), key=lambda p: p.stat().st_mtime_ns)


def _png_size(png: bytes) -> tuple[int, int]:
    """(height, width) in pixels of a PNG (its IHDR chunk)."""
    return int.from_bytes(png[20:24], "big"), int.from_bytes(png[16:20], "big")
