"""How a loop stops on Ctrl-C or SIGTERM: the signal sets a flag that the loop checks after
each step (a second signal stops at once: ``KeyboardInterrupt``)."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager

from snnctl.loop.core import Callback


class Signals(Callback):
    """Turns SIGINT/SIGTERM into a request to stop after the step in progress."""

    def __init__(self) -> None:
        self.signum: int | None = None
        """The signal that asked to stop (None: none)."""

    def _handler(self, signum, frame) -> None:
        if self.signum is not None:  # a second signal: stop now
            raise KeyboardInterrupt
        self.signum = signum

    def should_stop(self) -> bool:
        return self.signum is not None

    @contextmanager
    def installed(self) -> Iterator[Signals]:
        """Handle the signals within the block (in the main thread; elsewhere the handlers
        are left alone)."""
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
