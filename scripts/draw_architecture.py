"""Draw the package's layers as the import-linter contract in pyproject.toml states them
(docs/assets/architecture.png): one row per layer, top to bottom, a box per room; rooms of one
row side by side are independent of each other.

    python scripts/draw_architecture.py [--out docs/assets/architecture.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import tomllib
from matplotlib.figure import Figure
from matplotlib.patches import FancyBboxPatch

from snnctl.common.figures import save_figure

ROOT = Path(__file__).resolve().parent.parent
ROW_HEIGHT = 0.9
"""Height of one layer's row (figure units)."""
BOX_HEIGHT = 0.6
"""Height of a room's box."""
WIDTH = 10.0
"""Width of the drawing (figure units)."""


def layers(pyproject: Path = ROOT / "pyproject.toml") -> list[list[str]]:
    """The rooms of each layer of the contract, top layer first (``snnctl.`` dropped)."""
    contracts = tomllib.loads(pyproject.read_text())["tool"]["importlinter"]["contracts"]
    layered = next(c for c in contracts if c["type"] == "layers")
    return [[room.strip().removeprefix("snnctl.") for room in layer.split("|")]
            for layer in layered["layers"]]


def draw(out: Path) -> Path:
    rows = layers()
    fig = Figure(figsize=(8.0, 0.62 * len(rows) + 0.6))
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.9))
    ax.set_xlim(0, WIDTH)
    ax.set_ylim(-0.2, ROW_HEIGHT * len(rows))
    ax.axis("off")
    for r, rooms in enumerate(rows):
        y = ROW_HEIGHT * (len(rows) - 1 - r)
        w = (WIDTH - 0.3 * (len(rooms) + 1)) / len(rooms)
        for k, room in enumerate(rooms):
            x = 0.3 + k * (w + 0.3)
            ax.add_patch(FancyBboxPatch((x, y), w, BOX_HEIGHT, boxstyle="round,pad=0.02",
                                        facecolor=f"C{r % 10}", alpha=0.25, edgecolor="0.3"))
            ax.text(x + w / 2, y + BOX_HEIGHT / 2, room, ha="center", va="center", fontsize=9)
        if r < len(rows) - 1:
            ax.annotate("", xy=(WIDTH - 0.12, y - 0.02), xytext=(WIDTH - 0.12, y + BOX_HEIGHT),
                        arrowprops={"arrowstyle": "->", "color": "0.5"})
    fig.suptitle("snnctl's rooms: each imports only from the rows below it", fontsize=10)
    return save_figure(fig, out)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "assets" / "architecture.png")
    print(draw(ap.parse_args().out))
