"""The compiled kernel (``_kernel.c``): built with the system C compiler on first use, cached.

What it computes is defined by the NumPy implementation (the reduced network of
:class:`snnctl.snn.bdm._Kernel`, the CPU bookkeeping of :class:`snnctl.snn.rstdp.SnnctlRSTDP`):
the C code performs the same floating-point operations in the same order and precision, so a
run gives the same decisions, weights and rule state bit for bit with or without it
(``tests/test_ckernel.py`` checks it); it only removes the per-operation overhead of NumPy
(about 1 us per operation on the tiny arrays of a small batch). Two things differ, both
documented in :mod:`snnctl.snn.bdm`: each network is run only until its own decision is over
(its raster entries after ``steps`` are 0, where the NumPy kernel simulates the batch's
steps), and the rule's spikes (``Decision.post``) are a dense view at every batch size.

The library is compiled once per source version into ``SNNCTL_KERNEL_DIR`` (default
``$XDG_CACHE_HOME/snnctl`` or ``~/.cache/snnctl``) with ``$CC`` (default ``cc``), written
atomically (concurrent first uses are safe), and loaded with :mod:`ctypes`, which releases
the GIL during a call: large batches are split over ``torch.get_num_threads()`` threads (each
network is independent, so the split does not change any number). Where no compiler is
found or the build fails, :func:`library` returns None, :func:`load_error` says why, and the
NumPy implementation runs (``BDMSNNConfig.compiled=False`` chooses it explicitly).
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, List, Optional

import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("_kernel.c")
"""The kernel's C source (package data)."""
CFLAGS = ("-O3", "-std=c99", "-shared", "-fPIC", "-ffp-contract=off", "-fno-fast-math")
"""Compiler flags: no contraction into fused multiply-adds and no fast-math, so that every
operation rounds as NumPy's does."""
BUILD_TIMEOUT_S = 120.0
"""Longest wait for the compiler."""
THREAD_MIN_BATCH = 1024
"""Batches of at least this many networks are split over several threads."""
MAX_COLS, MAX_ACTIONS, MAX_PROJ = 64, 8, 4
"""Limits of the C code (``_kernel.c``): kernel columns, actions, plastic projections."""
WIDTHS = (20, 24, 32, MAX_COLS)
"""Column counts the C code has an unrolled, vectorised copy for: a network's kernel columns
are padded to the first that holds them."""

I64, F32, VP = ctypes.c_int64, ctypes.c_float, ctypes.c_void_p


class Spec(ctypes.Structure):
    """The constant description of a reduced network (``Spec`` in ``_kernel.c``)."""

    _fields_ = [
        ("T", I64), ("Mx", I64), ("na", I64), ("ns", I64), ("min_pm_step", I64),
        ("feedback", I64), ("ngroups", I64),
        ("g_j0", VP), ("g_j1", VP), ("g_pc", VP), ("g_off", VP), ("luts", VP),
        ("W", I64), ("Wp", VP), ("C0p", VP), ("dl_on", VP), ("pm", VP),
        ("a", F32), ("thr", F32), ("v_reset", F32), ("v_rest", F32), ("v_floor", F32),
        ("gain", ctypes.c_double), ("plain", I64), ("has_floor", I64),
        ("table", VP), ("ties", VP), ("table_size", I64), ("window", I64),
        ("nproj", I64), ("p_S", I64 * MAX_PROJ), ("p_k", I64 * MAX_PROJ),
        ("p_syn", VP * MAX_PROJ), ("p_cols", VP * MAX_PROJ), ("p_sign", F32 * MAX_PROJ),
    ]


class RuleSpec(ctypes.Structure):
    """The learning rule's buffers and constants (``RuleSpec`` in ``_kernel.c``)."""

    _fields_ = [
        ("ns", I64), ("S", I64), ("nproj", I64),
        ("V", VP), ("pending", VP), ("dopamine", VP), ("elig", VP),
        ("has_pending", VP), ("has_decision", VP), ("last_state", VP),
        ("one_minus_g", F32), ("g", F32), ("rate", F32), ("decay", F32), ("lr", F32),
        ("weights", VP * MAX_PROJ), ("p_S", I64 * MAX_PROJ), ("p_off", I64 * MAX_PROJ),
        ("p_sign", F32 * MAX_PROJ), ("p_wmin", F32 * MAX_PROJ), ("p_wmax", F32 * MAX_PROJ),
    ]


class AccSpec(ctypes.Structure):
    """The constant arguments of ``rule_accumulate`` (``AccSpec`` in ``_kernel.c``)."""

    _fields_ = [
        ("k", I64), ("post_cols", VP), ("active", VP), ("G", VP), ("T", I64), ("carry", VP),
        ("elig", VP), ("S", I64), ("last_state", VP), ("last_action", VP),
        ("has_decision", VP),
    ]


_LOCK = threading.Lock()
_LIB: Optional[ctypes.CDLL] = None
_ERROR: Optional[str] = None
_TRIED = False
_POOL: Optional[ThreadPoolExecutor] = None
_CPUS = os.cpu_count() or 1


def cache_dir() -> Path:
    """Where the built library is kept."""
    env = os.environ.get("SNNCTL_KERNEL_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "snnctl"


def _compiler() -> Optional[str]:
    cc = os.environ.get("CC", "cc")
    return shutil.which(cc)


def _build(src: bytes, cc: str, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=dest.parent) as tmp:
        c_file = Path(tmp) / "kernel.c"
        c_file.write_bytes(src)
        out = Path(tmp) / dest.name
        proc = subprocess.run([cc, *CFLAGS, str(c_file), "-o", str(out)], capture_output=True,
                              text=True, timeout=BUILD_TIMEOUT_S)
        if proc.returncode != 0:
            raise RuntimeError(f"{cc} failed ({proc.returncode}): {proc.stderr.strip()[:500]}")
        os.replace(out, dest)                     # atomic: a reader sees all or nothing


def _declare(lib: ctypes.CDLL) -> None:
    lib.bdm_decide.restype = I64
    lib.bdm_decide.argtypes = [ctypes.POINTER(Spec), I64, I64, VP, VP, VP, I64, VP, VP, VP, VP,
                               VP, VP]
    lib.rule_accumulate.restype = None
    lib.rule_accumulate.argtypes = [ctypes.POINTER(AccSpec), I64, I64, VP, VP, VP, VP, I64,
                                    I64, I64]
    rule = ctypes.POINTER(RuleSpec)
    lib.rule_settle_pending.restype = I64
    lib.rule_settle_pending.argtypes = [rule, I64, I64, VP]
    lib.rule_reward_td.restype = I64
    lib.rule_reward_td.argtypes = [rule, I64, I64, VP, VP, VP]
    lib.rule_release.restype = None
    lib.rule_release.argtypes = [rule, I64, I64, VP, VP]


def library() -> Optional[ctypes.CDLL]:
    """The loaded kernel library (built on first use), or None if it cannot be built."""
    global _LIB, _ERROR, _TRIED
    if _TRIED:
        return _LIB
    with _LOCK:
        if _TRIED:
            return _LIB
        try:
            src = SOURCE.read_bytes()
            cc = _compiler()
            if cc is None:
                raise RuntimeError(f"no C compiler ({os.environ.get('CC', 'cc')!r} not found)")
            key = hashlib.sha256(src + " ".join(CFLAGS).encode() + cc.encode()
                                 + platform.machine().encode()).hexdigest()[:16]
            path = cache_dir() / f"bdm_kernel_{key}.so"
            if not path.is_file():
                _build(src, cc, path)
            lib = ctypes.CDLL(str(path))
            _declare(lib)
            _LIB = lib
        except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
            _ERROR = f"{type(exc).__name__}: {exc}"
            log.warning("snnctl: compiled kernel unavailable, using NumPy (%s)", _ERROR)
        _TRIED = True
    return _LIB


def load_error() -> Optional[str]:
    """Why :func:`library` returned None (None if it loaded or was not tried)."""
    return _ERROR


def ptr(array) -> int:
    """Address of a C-contiguous NumPy array's or tensor's data (0 for None)."""
    if array is None:
        return 0
    if isinstance(array, torch.Tensor):
        return array.data_ptr()
    return array.ctypes.data


def run_ranges(fn: Callable[[int, int], object], batch: int) -> List[object]:
    """``fn(b0, b1)`` over ``[0, batch)``: one call, or ranges on ``torch.get_num_threads()``
    threads from ``THREAD_MIN_BATCH`` networks on (ctypes releases the GIL). Returns the
    results in range order."""
    global _POOL
    if batch < THREAD_MIN_BATCH:
        return [fn(0, batch)]
    n = min(torch.get_num_threads(), _CPUS)
    if n <= 1:
        return [fn(0, batch)]
    with _LOCK:
        if _POOL is None or _POOL._max_workers < n:
            if _POOL is not None:
                _POOL.shutdown(wait=False)
            _POOL = ThreadPoolExecutor(max_workers=n, thread_name_prefix="snnctl-kernel")
    bounds = [batch * i // n for i in range(n + 1)]
    futures = [_POOL.submit(fn, bounds[i], bounds[i + 1]) for i in range(n)]
    return [f.result() for f in futures]
