"""Draw the reference plate's wiring (docs/assets/wiring.png): the Arduino Uno / Nano, the
4-wire resistive touch screen on A0..A3, the two servos on D9 / D10 with their own supply and
a common ground, and the USB line to the host. The screen's pins are read from the firmware's
plate_config.h, so the picture follows the header.

    python scripts/draw_wiring.py [--out docs/assets/wiring.png]
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from matplotlib.figure import Figure
from matplotlib.patches import FancyBboxPatch, Rectangle

from snnctl.common.figures import save_figure

ROOT = Path(__file__).resolve().parent.parent
HEADER = ROOT / "firmware" / "snnctl_plate" / "plate_config.h"
FIG_IN = (10.0, 6.2)
"""Size of the drawing, inches."""
WIRE_WIDTH = 2.2
"""Line width of a wire, points."""
COLOURS = {"X+": "#d62728", "Y+": "#1f77b4", "X-": "#ff7f0e", "Y-": "#2ca02c",
           "signal": "#ff9f1c", "plus": "#c0392b", "ground": "#5d4037", "usb": "#555555"}
"""Wire colours: the screen's four leads, a servo's signal / + / - (the hobby-servo colours:
orange, red, brown), the USB cable."""
SCREEN_LEADS = ("X+", "Y+", "X-", "Y-")
"""The touch screen's leads, in the order of their header constants."""
HEADER_BITS = {"X+": "TOUCH_XP_BIT", "Y+": "TOUCH_YP_BIT", "X-": "TOUCH_XM_BIT",
               "Y-": "TOUCH_YM_BIT"}
"""The header constant naming each lead's analog pin."""


def screen_pins(header: Path = HEADER) -> dict[str, int]:
    """Lead -> analog pin number (A0 = 0 ...) from plate_config.h."""
    text = header.read_text(encoding="utf-8")
    pins = {}
    for lead, name in HEADER_BITS.items():
        match = re.search(rf"^#define\s+{name}\s+(\d+)", text, flags=re.M)
        if match is None:
            raise ValueError(f"{header}: no #define {name} (the pin of the screen's {lead})")
        pins[lead] = int(match.group(1))
    return pins


def _box(ax, x, y, w, h, title, face, lines=(), text_dx=0.0):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02,rounding_size=0.12",
                                facecolor=face, edgecolor="#333333", linewidth=1.2))
    ax.text(x + w / 2, y + h - 0.22, title, ha="center", va="top", fontsize=10.5,
            weight="bold")
    for k, line in enumerate(lines):
        ax.text(x + w / 2 + text_dx, y + h - 0.6 - 0.3 * k, line, ha="center", va="top",
                fontsize=8.5)


def _pin(ax, x, y, label, side):
    ax.add_patch(Rectangle((x - 0.07, y - 0.07), 0.14, 0.14, facecolor="#222222"))
    dx = {"left": -0.12, "right": 0.12}[side]
    ax.text(x + dx, y, label, ha="right" if side == "left" else "left", va="center",
            fontsize=8.5, family="monospace")


def _wire(ax, points, colour, label=None, at=0.5):
    xs, ys = zip(*points)
    ax.plot(xs, ys, color=colour, linewidth=WIRE_WIDTH, solid_capstyle="round", zorder=1)
    if label:
        k = int(at * (len(points) - 1))
        (x0, y0), (x1, y1) = points[k], points[min(k + 1, len(points) - 1)]
        ax.text((x0 + x1) / 2, (y0 + y1) / 2 + 0.1, label, ha="center", va="bottom",
                fontsize=8, color=colour)


def draw(out: Path) -> Path:
    pins = screen_pins()
    fig = Figure(figsize=FIG_IN)
    ax = fig.add_axes((0.01, 0.01, 0.98, 0.98))
    ax.set_xlim(0, 16)
    ax.set_ylim(0, 10)
    ax.axis("off")
    ax.text(8, 9.75, "snnctl reference plate: wiring (firmware/snnctl_plate/plate_config.h)",
            ha="center", va="top", fontsize=12, weight="bold")

    # Host and board.
    _box(ax, 0.3, 4.2, 2.6, 1.8, "host PC", "#eeeeee", ["snnctl mode=serial", "115200 8N1"])
    _box(ax, 5.0, 2.6, 3.6, 5.0, "Arduino Uno / Nano", "#cfe3f3",
         ["ATmega328P, 16 MHz", "snnctl_plate.ino"])
    _wire(ax, [(2.9, 5.1), (5.0, 5.1)], COLOURS["usb"], "USB (D0/D1)")

    # The screen: A-pins on the board's right edge, top half.
    analog_y = {k: 6.9 - 0.45 * k for k in range(4)}
    for lead in SCREEN_LEADS:
        _pin(ax, 8.6, analog_y[pins[lead]], f"A{pins[lead]}", "left")
    _box(ax, 11.6, 5.6, 4.2, 3.5, "4-wire resistive touch screen", "#f6f0d8",
         ["active area", "220 x 220 mm", "(SCREEN_X_UM,", " SCREEN_Y_UM);", "a heavy ball",
          "presses it"], text_dx=0.45)
    for k, lead in enumerate(SCREEN_LEADS):
        y_pin = analog_y[pins[lead]]
        y_screen = 8.2 - 0.55 * k
        _wire(ax, [(8.6, y_pin), (10.2 + 0.25 * k, y_pin), (10.2 + 0.25 * k, y_screen),
                   (11.6, y_screen)], COLOURS[lead])
        ax.text(11.7, y_screen, lead, ha="left", va="center", fontsize=9,
                color=COLOURS[lead], weight="bold")

    # The servos: D9, D10 on the board's right edge, lower half.
    servo_pins = {"D9": 4.0, "D10": 3.4}
    for label, y in servo_pins.items():
        _pin(ax, 8.6, y, label, "left")
    _pin(ax, 5.0, 3.0, "GND", "right")
    _pin(ax, 5.0, 3.6, "5V", "right")
    ax.text(5.3, 3.9, "(5V: board only,\n not the servos)", fontsize=7, va="bottom")
    for k, (name, pin) in enumerate((("x servo: rolls the ball along x", "D9"),
                                     ("y servo: rolls the ball along y", "D10"))):
        y0 = 3.6 - 2.0 * k
        _box(ax, 11.6, y0 - 0.75, 4.2, 1.5, name, "#e3f1e0",
             [f"signal {pin}: 1000..2000 us, 50 Hz"])
        y_sig, y_plus, y_gnd = y0 + 0.35, y0, y0 - 0.35
        _wire(ax, [(8.6, servo_pins[pin]), (9.6 + 0.3 * k, servo_pins[pin]),
                   (9.6 + 0.3 * k, y_sig), (11.6, y_sig)], COLOURS["signal"])
        _wire(ax, [(11.6, y_plus), (10.9, y_plus), (10.9, 0.9)], COLOURS["plus"])
        _wire(ax, [(11.6, y_gnd), (11.2, y_gnd), (11.2, 0.6)], COLOURS["ground"])
    ax.text(11.65, 2.45, "signal / + / -", fontsize=7.5, color="#444444")

    # The servos' own supply, and the common ground.
    _box(ax, 5.6, 0.15, 3.8, 1.35, "servo supply 5-6 V, >= 3 A", "#f3dede",
         ["+ 1000 uF across it, near the servos"])
    _wire(ax, [(9.4, 0.9), (10.9, 0.9)], COLOURS["plus"], "+")
    _wire(ax, [(9.4, 0.6), (11.2, 0.6)], COLOURS["ground"], "-", at=0.0)
    _wire(ax, [(5.0, 3.0), (4.4, 3.0), (4.4, 0.6), (5.6, 0.6)], COLOURS["ground"],
          "common ground", at=0.4)
    return save_figure(fig, out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "assets" / "wiring.png")
    args = p.parse_args()
    print(draw(args.out))


if __name__ == "__main__":
    main()
