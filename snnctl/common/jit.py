"""numba, the one compiler of snnctl's hot loops (the plant step, the BDM-SNN's numba backend).

Every kernel is compiled with :data:`JIT_OPTIONS`: ``cache=True`` (the machine code is kept
next to the source, or in numba's user cache when that folder is not writable, so only the
first run after an install compiles), ``nogil=True`` (threads run kernels in parallel) and
``fastmath=False`` (IEEE arithmetic, no reassociation, no fused multiply-add: the kernels'
numbers are those of the reference code they are tested against). numba ships wheels for
Linux, macOS and Windows: a user needs no compiler.

:func:`warm_up` compiles (or loads from the cache) a group of kernels before their first
real use and says so in the log when it actually compiles.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from types import ModuleType
from typing import Any

log = logging.getLogger("snnctl")

JIT_OPTIONS = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}
"""Options of every kernel (``error_model="numpy"``: a division by zero gives inf/nan as in
NumPy instead of raising, so the kernels carry no per-division check)."""

_numba: ModuleType | None
"""The numba module (None when it cannot be imported)."""
try:  # numba is a dependency; this only guards a broken or unsupported install
    import numba as _numba_module

    _numba = _numba_module
    UNAVAILABLE: str | None = None
    """Why numba cannot run here (None: it can)."""
except Exception as _exc:  # noqa: BLE001 - any import failure means "cannot run"
    _numba = None
    UNAVAILABLE = f"numba cannot be imported ({type(_exc).__name__}: {_exc})"

prange = _numba.prange if _numba is not None else range
"""numba's parallel range (inside ``parallel=True`` kernels); ``range`` without numba."""


def set_threads(n: int) -> None:
    """Run parallel kernels on ``n`` threads (at most numba's pool size)."""
    if _numba is not None:
        _numba.set_num_threads(max(1, min(int(n), _numba.config.NUMBA_NUM_THREADS)))


def njit(fn: Callable | None = None, **overrides: Any) -> Any:
    """``numba.njit`` with :data:`JIT_OPTIONS` (plus ``overrides``), usable as ``@njit`` or
    ``@njit(parallel=True)``. Without numba the function is returned unchanged (pure Python:
    correct but slow; callers that need speed check :data:`UNAVAILABLE`)."""

    def wrap(f: Callable) -> Any:
        if _numba is None:
            return f
        return _numba.njit(**{**JIT_OPTIONS, **overrides})(f)

    return wrap(fn) if fn is not None else wrap


def inline(fn: Callable) -> Any:
    """A scalar helper compiled for use inside kernels (numba inlines it into the caller's
    machine code); the same Python function stays callable on tensors and arrays."""
    if _numba is None:
        return fn
    return _numba.njit(inline="always", fastmath=False, error_model="numpy")(fn)


def _is_cached(dispatcher: Any) -> bool:
    """True when ``dispatcher`` has machine code in memory or an index in numba's cache."""
    if getattr(dispatcher, "signatures", None):
        return True
    try:
        return os.path.exists(dispatcher._cache._cache_file._index_path)
    except AttributeError:  # another numba layout: assume it must compile
        return False


@dataclass
class _Phase:
    """A block in which kernels are compiled together and announced once."""

    what: str = ""
    active: bool = False
    said: bool = False
    """The first compilation of the block was announced."""


_PHASE = _Phase()


@contextlib.contextmanager
def compile_phase(what: str) -> Iterator[None]:
    """Within the block, kernels that must be compiled are announced once (a line before the
    first compiles: ``what`` is being compiled; a line after the block: how long it took),
    not group by group. Nothing is said when every kernel comes from numba's cache."""
    if _PHASE.active:
        yield
        return
    _PHASE.what, _PHASE.active, _PHASE.said = what, True, False
    t0 = time.perf_counter()
    try:
        yield
    finally:
        if _PHASE.said:
            log.info("numba: %s compiled in %.1f s (cached: the next run loads them)", what,
                     time.perf_counter() - t0)
        _PHASE.active = _PHASE.said = False


@contextlib.contextmanager
def compiling(what: str, dispatchers: Iterable[Any]) -> Iterator[None]:
    """Around the first call of the kernels ``dispatchers``: when any of them is neither in
    memory nor in numba's cache, the log says that ``what`` is being compiled before the
    block, and how long it took after it (inside :func:`compile_phase`: once, for the
    phase)."""
    missing = _numba is not None and any(not _is_cached(d) for d in dispatchers)
    if missing and _PHASE.active:
        if not _PHASE.said:
            _PHASE.said = True
            log.info("numba: compiling %s (the first run after an install; about 30-60 s, "
                     "cached after)", _PHASE.what)
        yield
        return
    if missing:
        log.info("numba: compiling %s (first use after an install, about 10-30 s; cached "
                 "after)", what)
    t0 = time.perf_counter()
    yield
    if missing:
        log.info("numba: %s compiled in %.1f s", what, time.perf_counter() - t0)


def warm_up(what: str, dispatchers: Iterable[Any], run: Callable[[], Any]) -> None:
    """Compile the kernels ``dispatchers`` by calling ``run()`` (which calls each with
    representative arguments), announced as in :func:`compiling`."""
    with compiling(what, list(dispatchers)):
        run()
