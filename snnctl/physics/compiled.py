"""When the plate's compiled kernels (:mod:`snnctl.physics.kernels`) run, and the switch to their
NumPy twins.

:func:`kernels_ready` is asked before each use: it compiles a group of kernels (or loads them
from numba's cache) the first time, through :func:`snnctl.common.jit.warm_up`, which says so in the
log when it actually compiles; where numba cannot run it warns once, naming the reason, and
the callers run the twins. :func:`numpy_twins` makes the callers run the twins on purpose
(the reference path of the tests and benchmarks). :func:`run_kernel` runs a batch kernel's
serial driver, or for large batches whichever of its serial and threaded drivers is faster
on the machine as loaded right now (:class:`Variants`).
"""

from __future__ import annotations

import contextlib
import functools
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from snnctl.common.jit import UNAVAILABLE, warm_up

PARALLEL_MIN_PLATES = 256
"""Batches of at least this many plates may run the kernel split over numba's threads
(:class:`Variants`; smaller ones run serially: a thread hand-off costs more than it saves).
Plates are independent, so the split changes no number."""
PROBE_EVERY = 32
""":class:`Variants` runs the variant it does not prefer once every this many calls."""
TIME_WEIGHT = 0.25
""":class:`Variants`: weight of the newest call in a variant's mean time."""


class Variants:
    """The serial and the threaded driver of one kernel for one batch size, run by whichever
    is faster here and now (both give the same numbers).

    A threaded region waits for its slowest thread: on an idle machine the two threads halve
    the time, on one whose other core is busy (other processes) the region can take several
    times the serial loop. So each call is timed and the variant with the lower mean time
    runs (exponentially weighted, :data:`TIME_WEIGHT`); every :data:`PROBE_EVERY` calls the
    other one runs once, and its time replaces its mean (it runs too rarely to average).
    Each runs once first, the threaded one first.
    """

    def __init__(self, serial: Callable, threaded: Callable):
        self.kernels = (threaded, serial)
        self.mean_s: list = [None, None]
        self.calls = 0
        self.probing = True

    def pick(self) -> int:
        """Index (into :attr:`kernels`) of the variant to run next."""
        self.calls += 1
        if None in self.mean_s:  # each is measured once first, the threaded one first
            self.probing = True
            return self.mean_s.index(None)
        best = int(self.mean_s[1] < self.mean_s[0])
        self.probing = self.calls % PROBE_EVERY == 0
        return 1 - best if self.probing else best

    def record(self, which: int, elapsed_s: float) -> None:
        """Time of the completed call of variant ``which`` (the last one picked)."""
        old = self.mean_s[which]
        self.mean_s[which] = elapsed_s if self.probing or old is None else (
            old + TIME_WEIGHT * (elapsed_s - old))


_VARIANTS: dict = {}


def run_kernel(serial: Callable, threaded: Callable, batch: int, *args: Any) -> Any:
    """``serial(*args)`` for a batch of fewer than :data:`PARALLEL_MIN_PLATES` plates, else
    the faster variant of the two by :class:`Variants` (one per kernel and batch size: the
    machine's load is the same for every batch). A call that returns a nonzero code computed
    nothing and is not timed."""
    if batch < PARALLEL_MIN_PLATES:
        return serial(*args)
    key = (serial, batch)
    if key not in _VARIANTS:
        _VARIANTS[key] = Variants(serial, threaded)
    chooser = _VARIANTS[key]
    which = chooser.pick()
    t0 = time.perf_counter()
    out = chooser.kernels[which](*args)
    if not out:
        chooser.record(which, time.perf_counter() - t0)
    return out


def per_params(build: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """``build`` cached per parameter set: by identity for the last one (a step then costs
    no hashing of the ~40 fields), by value for the others."""
    cache: dict = {}
    last = [(None, None)]  # (params, value), replaced as one reference (thread safe)

    @functools.wraps(build)
    def cached(params: Any) -> Any:
        seen, value = last[0]
        if seen is params:
            return value
        if params not in cache:
            cache[params] = build(params)
        last[0] = (params, cache[params])
        return last[0][1]

    return cached


class Group(NamedTuple):
    """Kernels compiled (or loaded from numba's cache) together on their first use."""

    what: str
    """What the log calls them."""
    kernels: tuple[Any, ...]
    """Their dispatchers."""
    warm: Callable[[], Any]
    """Runs each of them once through its caller, with representative arguments."""


GROUPS: dict[str, Group] = {}
"""The groups by name; each module that calls kernels registers its own
(:func:`register_group`)."""


def register_group(name: str, what: str, kernels: tuple[Any, ...],
                   warm: Callable[[], Any]) -> None:
    """Register the kernel group ``name`` (see :class:`Group`)."""
    GROUPS[name] = Group(what, kernels, warm)


def kernels_ready(group: str) -> bool:
    """True when the compiled kernels run here (numba imports), after compiling the kernels of
    ``group`` (:data:`GROUPS`; or loading them from numba's cache) on its first use. Without
    numba, warns once (naming the reason) and returns False: the callers then run the NumPy
    twins (as they do inside :func:`numpy_twins`)."""
    if _WARM.twins:
        return False
    if UNAVAILABLE is not None:
        if not _WARM.warned:
            _WARM.warned = True
            warnings.warn(f"snnctl: the plate runs on its NumPy twins, much slower: "
                          f"{UNAVAILABLE}", RuntimeWarning, stacklevel=3)
        return False
    if group not in _WARM.groups:
        _WARM.groups.add(group)
        g = GROUPS[group]
        warm_up(g.what, g.kernels, g.warm)
    return True


@dataclass
class _Warm:
    """Kernel bookkeeping of this process."""

    warned: bool = False
    """The no-numba warning was given."""
    groups: set[str] = field(default_factory=set)
    """The kernel groups warmed up."""
    twins: bool = False
    """The NumPy twins are forced (:func:`numpy_twins`)."""


_WARM = _Warm()


@contextlib.contextmanager
def numpy_twins() -> Iterator[None]:
    """Within the block, the plate runs on its NumPy twins (``plant_step_reference``,
    ``measure_reference``, ``observer_update_reference``, ``NoiseStreams.next_reference``):
    the reference path that tests and benchmarks compare the kernels with."""
    before = _WARM.twins
    _WARM.twins = True
    try:
        yield
    finally:
        _WARM.twins = before


def kernel_array(x: Any, dtype: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """``x`` as a C-contiguous writeable array of ``dtype`` (copied only when it is not one)
    whose shape must be ``shape``; the kernels read exactly these shapes."""
    if not (type(x) is np.ndarray and x.dtype == dtype and x.flags.c_contiguous
            and x.flags.writeable):
        x = np.array(x, dtype=dtype, order="C")
    if x.shape != shape:
        raise ValueError(f"{name} has shape {x.shape}; expected {shape}")
    return x
