"""What every figure of snnctl shares: matplotlib's object API on the Agg canvas (no pyplot,
no global backend state), fixed sizes and margins, and PNGs written atomically.

Imported only by the modules that draw (matplotlib costs about a second to import)."""

from __future__ import annotations

import io
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.text import Text

from snnctl.common.io import atomic_write_bytes

DPI = 110
"""Resolution of the PNGs, dots per inch."""
FIG_SIZE_IN = (7.0, 4.5)
"""Size of the single-panel figures, inches (width, height)."""
FIG_SIZE_TWO_IN = (7.0, 6.5)
"""Size of the two-panel (x over y) figures, inches."""
MARGINS = {"left": 0.13, "right": 0.97, "bottom": 0.11, "top": 0.92, "hspace": 0.38}
"""Fixed subplot margins (fractions of the figure): the figures have fixed sizes, and
``tight_layout`` measures every text's bounding box, which cost most of a run's plotting
time."""


def layout(fig: Figure) -> None:
    """Apply the fixed :data:`MARGINS`."""
    fig.subplots_adjust(**MARGINS)


def _formatter_texts(fig: Figure) -> set[int]:
    """The ids of the texts matplotlib's tick formatters write (tick labels, offset texts):
    the only ones whose mathtext (``10^{4}`` on a log axis) is its own, not the user's."""
    out: set[int] = set()
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            out.add(id(axis.get_offset_text()))
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                out.update((id(tick.label1), id(tick.label2)))
    return out


def png_bytes(fig: Figure) -> bytes:
    """``fig`` rendered as a PNG. Every text but the tick formatters' is drawn as it is
    written: labels come from run folders and overrides (``$`` in one is a dollar sign, never
    TeX for matplotlib to parse)."""
    ticks = _formatter_texts(fig)          # (ticks made while drawing copy these)
    for text in fig.findobj(Text):
        if id(text) not in ticks:
            text.set_parse_math(False)
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def save_figure(fig: Figure, path: Path) -> Path:
    """Write ``fig`` as a PNG to ``path`` atomically; returns the path."""
    return atomic_write_bytes(path, png_bytes(fig))
