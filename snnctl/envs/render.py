"""Top-down picture of the plate as an RGB array (no display needed)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from snnctl.physics.decision import DecisionParams

RENDER_SIZE_PX = 256
"""Width and height of the rendered image."""
BALL_RADIUS_PX = 6
"""Drawn radius of the ball."""
COLOURS = {"plate": (235, 235, 235), "near": (210, 225, 245), "target": (150, 210, 150),
           "ball": (200, 40, 40), "line": (90, 90, 90)}


def render_plate(pos_m: np.ndarray, target_m: Sequence[float], half_width_m: float,
                 decision: DecisionParams, size_px: int = RENDER_SIZE_PX) -> np.ndarray:
    """(size, size, 3) uint8 image: plate, near and target regions, ball; +y points up."""
    img = np.empty((size_px, size_px, 3), dtype=np.uint8)
    img[:] = COLOURS["plate"]
    coords = (np.arange(size_px) + 0.5) / size_px * 2 * half_width_m - half_width_m
    xx, yy = np.meshgrid(coords, coords[::-1])
    ex, ey = np.abs(xx - target_m[0]), np.abs(yy - target_m[1])
    img[(ex <= decision.d_near_m) & (ey <= decision.d_near_m)] = COLOURS["near"]
    img[(ex <= decision.d_target_m) & (ey <= decision.d_target_m)] = COLOURS["target"]
    img[[0, -1], :] = COLOURS["line"]
    img[:, [0, -1]] = COLOURS["line"]
    px = (pos_m[0] + half_width_m) / (2 * half_width_m) * size_px
    py = (half_width_m - pos_m[1]) / (2 * half_width_m) * size_px
    cols = np.arange(size_px) + 0.5
    ball = (cols[None, :] - px) ** 2 + (cols[:, None] - py) ** 2 <= BALL_RADIUS_PX ** 2
    img[ball] = COLOURS["ball"]
    return img
