"""Whether a progress bar is shown (a terminal), for every part of snnctl that shows one."""

from __future__ import annotations

import sys

PROGRESS = ("auto", "bar", "log", "none")
"""Progress display: a bar on a terminal (auto), always a bar, periodic log lines, nothing."""


def want_bar(progress: str) -> bool:
    """A progress bar: asked for (``bar``), or ``auto`` on a terminal."""
    return progress == "bar" or (progress == "auto" and sys.stderr.isatty())
