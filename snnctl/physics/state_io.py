"""The simulated plates' state as plain data: :class:`PlateBatch` <-> a dict of tensors.

A checkpoint holds the env's state as plain data (:mod:`snnctl.common.plaindata`), so that
loading it runs no code from the file. :func:`plate_batch_to_data` reads every attribute of a
:class:`PlateBatch` that changes as the plates run (plant and observer state, the last
measurement, error and command, step counts, and the noise streams: each plate's generator as
its ``bit_generator.state`` and the buffered draws); :func:`plate_batch_from_data` builds a
``PlateBatch`` of given parameters and puts that state back, so that it continues bit for bit.

Every array must have the shape and dtype a fresh ``PlateBatch`` of the same size has, and
every generator a bit generator of :data:`BIT_GENERATORS` whose state has the layout of a
fresh one (the same entries, arrays of its dtypes and shapes, integers in range: positions
inside the generator's buffers, which NumPy's setters do not check); anything else is a
``ValueError`` naming the entry. Arrays are copied both ways: the data is a snapshot, and a
restored batch shares no memory with it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
import torch

from snnctl.physics import decision as dp
from snnctl.physics.batch import PlateBatch
from snnctl.physics.observer import ObserverState
from snnctl.physics.params import PlantParams
from snnctl.physics.plant import PlantState

BIT_GENERATORS = {cls.__name__: cls for cls in (np.random.PCG64, np.random.PCG64DXSM,
                                                np.random.MT19937, np.random.Philox,
                                                np.random.SFC64)}
"""NumPy bit generators a saved stream may name (``bit_generator.state["bit_generator"]``)."""
ARRAYS = ("pos_meas", "prev_error", "last_cmd", "steps")
"""``PlateBatch`` array attributes saved as they are."""
KEYS = ("batch", "state", "obs_state", *ARRAYS, "noise")
"""Keys of :func:`plate_batch_to_data`'s dict."""
NOISE_KEYS = ("block", "generators", "meas", "kick", "index")
"""Keys of its ``"noise"`` entry (:class:`snnctl.physics.plant.NoiseStreams`)."""
STATE_INT_BITS = 128
"""Bits of the widest integer in a bit generator's state (PCG64's 128-bit state and
increment); every integer of a saved state lies in ``[0, 2**STATE_INT_BITS)``."""
UINT32_LIMIT = 2**32
"""Bound (exclusive) of a buffered 32-bit draw (``uinteger``)."""


def plate_batch_to_data(batch: PlateBatch) -> dict[str, Any]:
    """Everything of ``batch`` that evolves, as plain data (tensors, ints, dicts, lists)."""
    noise = batch.noise
    return {
        "batch": int(batch.batch),
        "state": {name: _tensor(getattr(batch.state, name)) for name in PlantState._fields},
        "obs_state": {name: _tensor(getattr(batch.obs_state, name))
                      for name in ObserverState._fields},
        **{name: _tensor(getattr(batch, name)) for name in ARRAYS},
        "noise": {"block": int(noise.block),
                  "generators": [generator_to_data(g) for g in noise.generators],
                  "meas": _tensor(noise._meas), "kick": _tensor(noise._kick),
                  "index": _tensor(noise._index)},
    }


def plate_batch_from_data(data: Mapping[str, Any], params: PlantParams,
                          decision: dp.DecisionParams) -> PlateBatch:
    """A :class:`PlateBatch` of ``params``/``decision`` in the state :func:`plate_batch_to_data`
    saved. Raises ``ValueError`` naming the first entry that does not fit."""
    _keys(data, KEYS, "env state")
    size = data["batch"]
    if not isinstance(size, int) or isinstance(size, bool) or size < 1:
        raise ValueError(f"env state: batch={size!r} must be an integer >= 1")
    noise = data["noise"]
    _keys(noise, NOISE_KEYS, "env state noise")
    block = noise["block"]
    if not isinstance(block, int) or isinstance(block, bool) or block < 1:
        raise ValueError(f"env state noise.block={block!r} must be an integer >= 1")
    gens = noise["generators"]
    if not isinstance(gens, list) or len(gens) != size:  # (before a batch of that size is made)
        raise ValueError(f"env state noise.generators must be a list of {size} generator "
                         f"states; got {type(gens).__name__}"
                         f"{f' of {len(gens)}' if isinstance(gens, list) else ''}")
    out = PlateBatch(params, decision, size)  # the reference shapes and dtypes
    out.state = PlantState(**_group(data["state"], out.state, "state"))
    out.obs_state = ObserverState(**_group(data["obs_state"], out.obs_state, "obs_state"))
    for name in ARRAYS:
        setattr(out, name, _array(data[name], getattr(out, name), name))
    streams = out.noise
    streams.block = block
    streams.generators = [generator_from_data(g, f"noise.generators[{i}]")
                          for i, g in enumerate(gens)]
    try:  # (a shape and dtype to compare with: no memory of that size is allocated)
        like = np.broadcast_to(np.zeros((), dtype=streams._meas.dtype), (size, block, 2))
    except ValueError:
        raise ValueError(f"env state noise.block={block} is too large") from None
    streams._meas = _array(noise["meas"], like, "noise.meas")
    streams._kick = _array(noise["kick"], like, "noise.kick")
    index = _array(noise["index"], streams._index, "noise.index")
    if np.any((index < 0) | (index > block)):
        raise ValueError(f"env state noise.index={index.tolist()} must lie in [0, {block}]")
    streams._index = index
    return out


def generator_to_data(gen: np.random.Generator) -> dict[str, Any]:
    """A generator's ``bit_generator.state`` as plain data (arrays in it become tensors)."""
    return _plain_state(gen.bit_generator.state)


def generator_from_data(data: Any, where: str = "generator") -> np.random.Generator:
    """The generator whose :func:`generator_to_data` is ``data``; it continues bit for bit."""
    name = data.get("bit_generator") if isinstance(data, dict) else None
    if name not in BIT_GENERATORS:
        raise ValueError(f"env state {where}: bit_generator={name!r} is not one of "
                         f"{sorted(BIT_GENERATORS)}")
    bit_gen = BIT_GENERATORS[name]()
    template = bit_gen.state
    _check_state(data, template, f"env state {where}", template)
    try:
        bit_gen.state = _numpy_state(data)
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise ValueError(f"env state {where}: not a valid {name} state ({exc})") from None
    return np.random.Generator(bit_gen)


# ----------------------------------------------------------------------------------------
def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.array(a, copy=True, order="C"))


def _array(value: Any, like: np.ndarray, where: str) -> np.ndarray:
    """``value`` (a tensor) as a fresh array of ``like``'s shape and dtype, or ValueError."""
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"env state {where}: {type(value).__name__}, expected a tensor")
    a = value.detach().cpu().numpy()
    if a.dtype != like.dtype or a.shape != like.shape:
        raise ValueError(f"env state {where}: {a.dtype} {a.shape}, expected {like.dtype} "
                         f"{like.shape}")
    return a.copy()


def _group(data: Any, like: NamedTuple, where: str) -> dict[str, np.ndarray]:
    _keys(data, like._fields, f"env state {where}")
    return {name: _array(data[name], getattr(like, name), f"{where}.{name}")
            for name in like._fields}


def _keys(data: Any, keys: tuple, where: str) -> None:
    if not isinstance(data, Mapping) or set(data) != set(keys):
        got = sorted(map(str, data)) if isinstance(data, Mapping) else type(data).__name__
        raise ValueError(f"{where}: expected the entries {list(keys)}; got {got}")


def _plain_state(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain_state(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _tensor(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def _state_int_bounds(key: str, template: Mapping[str, Any]) -> tuple[int, int]:
    """Inclusive bounds of the integer ``key`` of a state dict like ``template``.

    NumPy's state setters take positions into the generator's buffers unchecked, and a
    position outside its buffer reads memory outside it (a crash or leaked memory in the
    draws), so positions are bounded by the sizes of the buffers the fresh generator has.
    """
    if key == "pos" and isinstance(template.get("key"), np.ndarray):  # MT19937
        return 0, int(template["key"].size)
    if key == "buffer_pos" and isinstance(template.get("buffer"), np.ndarray):  # Philox
        return 0, int(template["buffer"].size)
    if key == "has_uint32":
        return 0, 1
    if key == "uinteger":
        return 0, UINT32_LIMIT - 1
    return 0, 2**STATE_INT_BITS - 1


def _check_state(value: Any, template: Any, where: str, parent: Mapping[str, Any],
                 key: str = "") -> None:
    """ValueError unless the saved state ``value`` has the layout of a fresh generator's
    ``template`` (the same entries; arrays of its dtype and shape as tensors; integers within
    :func:`_state_int_bounds`; the same bit generator name)."""
    at = f"{where}.{key}" if key else where
    if isinstance(template, dict):
        if not isinstance(value, dict) or set(value) != set(template):
            got = sorted(map(str, value)) if isinstance(value, dict) else type(value).__name__
            raise ValueError(f"{at}: expected the entries {sorted(template)}; got {got}")
        for k, sub in template.items():
            _check_state(value[k], sub, at, template, k)
    elif isinstance(template, np.ndarray):
        ok = isinstance(value, torch.Tensor) and tuple(value.shape) == template.shape \
            and torch.empty(0, dtype=value.dtype).numpy().dtype == template.dtype
        if not ok:
            raise ValueError(f"{at}: expected a {template.dtype} tensor of shape "
                             f"{template.shape}")
    elif isinstance(template, bool) or not isinstance(template, int):
        if value != template or type(value) is not type(template):
            raise ValueError(f"{at}: expected {template!r}")
    else:
        low, high = _state_int_bounds(key, parent)
        if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
            raise ValueError(f"{at}: expected an integer in [{low}, {high}]")


def _numpy_state(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _numpy_state(v) for k, v in value.items()}
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy().copy()
    if isinstance(value, (list, tuple)):
        raise ValueError("a generator state holds numbers, strings, arrays and dicts only")
    return value
