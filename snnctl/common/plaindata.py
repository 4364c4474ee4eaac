"""Plain data: the one codec between snnctl's typed objects and trees that load without code.

A checkpoint (and snnctl's record inside a PPO model) holds only *plain data*: dicts with
``str`` keys, lists, tuples, ``str``, ``int``, ``float``, ``bool``, ``None`` and torch
tensors. ``torch.load(..., weights_only=True)`` and ``json.loads`` read such a tree without
running anything named in the file.

* :func:`to_plain` turns an object into plain data. A dataclass becomes the dict of its fields
  plus ``"__dataclass__": <its registered name>``; a numpy array becomes a tensor (sharing its
  memory), a numpy scalar a Python scalar; tuples stay tuples (JSON makes them lists).
* :func:`from_plain` rebuilds the typed object from plain data and a type annotation, walking
  the dataclasses' own field annotations: a dataclass is rebuilt by calling its class (so its
  ``__post_init__`` checks the values), a ``Tuple[...]`` from a list or tuple, an
  ``np.ndarray`` from a tensor. Where the annotation is ``Any``, a dict's ``"__dataclass__"``
  names the class, looked up in the registry of :func:`register_dataclass` — a name read from
  the data is never imported.

Every mismatch raises :class:`PlainDataError` naming where it is (``spec.plant.delay_steps``)
and what was expected. Scalars are kept as they are (an ``int`` in a ``float`` field stays an
``int``), so a rebuilt object equals, and has the ``repr`` of, the one that was saved.

:func:`pack_tensors` / :func:`unpack_tensors` move every tensor of a tree into one flat
buffer per dtype and back; the tree keeps ``{"__tensor__": [buffer, offset, shape]}`` and is
then JSON (:func:`dumps_json` / :func:`loads_json`; tuples become lists, which the typed
decoding turns back into tuples where the annotation says so). A checkpoint stores the tree
as JSON text next to the few buffers: ``torch.load(weights_only=True)`` rebuilds every
object of a pickle in Python, so a tree of thousands of small objects and tensors would load
slower than the pickle it replaces; JSON text and a few tensors load faster.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import importlib
import json
import types
import typing
from typing import Any, Union

import numpy as np
import torch

TAG = "__dataclass__"
"""Key of a dataclass's registered name in its plain dict (reserved in every plain dict)."""
TENSOR_REF = "__tensor__"
"""Key of a packed tensor's ``(buffer, offset, shape)`` (reserved in every plain dict)."""
RESERVED = (TAG, TENSOR_REF)

_TYPES: dict[str, type] = {}
"""Registered dataclasses by name (imported)."""
_LAZY: dict[str, tuple[str, str]] = {}
"""Registered dataclasses by name, not imported yet: name -> (module, attribute)."""
_NAMES: dict[type, str] = {}
"""Registered name of each imported dataclass."""


class PlainDataError(ValueError):
    """Data that is not plain, or plain data that does not fit the type it should become."""


# ----------------------------------------------------------------------------------------
# registry
def register_dataclass(cls: type, name: str | None = None) -> str:
    """Allow dataclass ``cls`` in plain data under ``name`` (default: its class name).

    Returns the name. Registering the same class again is a no-op; another class under a
    taken name is a ``ValueError``.
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ValueError(f"register_dataclass needs a dataclass type; got {cls!r}")
    name = name or cls.__name__
    other = _TYPES.get(name)
    lazy = _LAZY.get(name)
    if (other is not None and other is not cls) or \
            (lazy is not None and lazy != (cls.__module__, cls.__qualname__)):
        raise ValueError(f"plain-data name {name!r} is taken by {other or lazy}")
    _TYPES[name] = cls
    _LAZY.pop(name, None)
    _NAMES[cls] = name
    return name


def register_lazy_dataclass(name: str, module: str, attribute: str) -> None:
    """Allow the dataclass ``module.attribute`` under ``name`` without importing it now.

    The module is imported (a module named here, in code — never one named by data) the first
    time a value of that class is read.
    """
    other = _TYPES.get(name)
    if other is not None:
        if (other.__module__, other.__qualname__) != (module, attribute):
            raise ValueError(f"plain-data name {name!r} is taken by {other}")
        return
    if _LAZY.get(name, (module, attribute)) != (module, attribute):
        raise ValueError(f"plain-data name {name!r} is taken by {_LAZY[name]}")
    _LAZY[name] = (module, attribute)


def registered_name(cls: type) -> str | None:
    """The name ``cls`` is registered under (None: not registered)."""
    if cls in _NAMES:
        return _NAMES[cls]
    for name, where in list(_LAZY.items()):
        if (cls.__module__, cls.__qualname__) == where:
            return register_dataclass(cls, name)
    return None


def registered_type(name: str) -> type | None:
    """The dataclass registered under ``name`` (None: no such name)."""
    if name in _TYPES:
        return _TYPES[name]
    if name not in _LAZY:
        return None
    module, attribute = _LAZY[name]
    cls = getattr(importlib.import_module(module), attribute)
    if name not in _TYPES:  # (importing the module may have registered it)
        register_dataclass(cls, name)
    return _TYPES[name]


# ----------------------------------------------------------------------------------------
# encoding
def to_plain(obj: Any, where: str = "value") -> Any:
    """``obj`` as plain data (see the module docstring); ``where`` names it in errors."""
    if obj is None or isinstance(obj, (bool, int, float, str, torch.Tensor)):
        return obj.detach() if isinstance(obj, torch.Tensor) else obj
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject or obj.dtype.kind in "USV":
            raise PlainDataError(f"{_at(where)}a numpy array of dtype {obj.dtype} is not plain "
                                 f"data (numbers and bools only)")
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        name = registered_name(type(obj))
        if name is None:
            raise PlainDataError(f"{_at(where)}dataclass {type(obj).__qualname__} is not "
                                 f"registered (snnctl.common.plaindata.register_dataclass)")
        return {TAG: name, **fields_to_plain(obj, where)}
    if isinstance(obj, tuple):
        return tuple(to_plain(v, f"{where}[{i}]") for i, v in enumerate(obj))
    if isinstance(obj, list):
        return [to_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str) or k in RESERVED:
                raise PlainDataError(f"{_at(where)}key {k!r} is not allowed (str keys; "
                                     f"{list(RESERVED)} are reserved)")
            out[k] = to_plain(v, _join(where, k))
        return out
    raise PlainDataError(f"{_at(where)}{type(obj).__module__}.{type(obj).__qualname__} is not "
                         f"plain data (tensors, arrays, numbers, str, None, lists, tuples, "
                         f"dicts, registered dataclasses)")


def fields_to_plain(obj: Any, where: str = "value") -> dict[str, Any]:
    """The fields of dataclass instance ``obj`` as a plain dict, without the tag."""
    return {f.name: to_plain(getattr(obj, f.name), _join(where, f.name))
            for f in dataclasses.fields(obj)}


# ----------------------------------------------------------------------------------------
# packed tensors
def pack_tensors(tree: Any) -> tuple[Any, dict[str, torch.Tensor]]:
    """(``tree`` with each tensor replaced by ``{TENSOR_REF: [buffer, offset, shape]}``, the
    flat buffers by name: one 1-D CPU tensor per dtype, the tensors' elements in order)."""
    parts: dict[str, list] = {}
    sizes: dict[str, int] = {}

    def walk(node: Any) -> Any:
        if isinstance(node, torch.Tensor):
            key = str(node.dtype).replace("torch.", "")
            flat = node.detach().reshape(-1).cpu()
            offset = sizes.get(key, 0)
            parts.setdefault(key, []).append(flat)
            sizes[key] = offset + flat.numel()
            return {TENSOR_REF: [key, offset, list(node.shape)]}
        if isinstance(node, dict):
            return {k: walk(v) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v) for v in node]
        if isinstance(node, tuple):
            return tuple(walk(v) for v in node)
        return node

    packed = walk(tree)
    return packed, {k: torch.cat(v) if len(v) > 1 else v[0].clone() for k, v in parts.items()}


def unpack_tensors(tree: Any, buffers: Any, where: str = "") -> Any:
    """Inverse of :func:`pack_tensors`: each reference becomes its own tensor (a copy, sharing
    no memory). A reference that does not fit its buffer is a :class:`PlainDataError`."""
    if not isinstance(buffers, dict) or not all(
            isinstance(b, torch.Tensor) and b.dim() == 1 for b in buffers.values()):
        raise PlainDataError(f"{_at(where)}the tensor buffers must be a dict of 1-D tensors")

    def walk(node: Any, at: str) -> Any:
        if isinstance(node, dict):
            if TENSOR_REF in node:
                return _unpacked(node, buffers, at)
            return {k: walk(v, _join(at, k)) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v, f"{at}[{i}]") for i, v in enumerate(node)]
        if isinstance(node, tuple):
            return tuple(walk(v, f"{at}[{i}]") for i, v in enumerate(node))
        return node

    return walk(tree, where)


def _unpacked(node: dict, buffers: dict[str, torch.Tensor], where: str) -> torch.Tensor:
    ref = node[TENSOR_REF]
    ok = (len(node) == 1 and isinstance(ref, (list, tuple)) and len(ref) == 3
          and isinstance(ref[0], str) and ref[0] in buffers and _is_int(ref[1])
          and ref[1] >= 0 and isinstance(ref[2], (list, tuple))
          and all(_is_int(n) and n >= 0 for n in ref[2]))
    if ok:
        key, offset, shape = ref
        count = 1
        for n in shape:
            count *= n
        if offset + count <= buffers[key].numel():
            return buffers[key][offset:offset + count].clone().view(tuple(shape))
    raise PlainDataError(f"{_at(where)}{TENSOR_REF}={_show(ref)} does not name a part of a "
                         f"tensor buffer")


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


STORED_KEYS = ("json", "tensors")
"""Entries of :func:`to_stored`'s dict."""


def to_stored(tree: Any) -> dict[str, Any]:
    """Plain data as ``{"json": <the tree, tensors packed, as JSON text>, "tensors": <one flat
    tensor per dtype>}``, for ``torch.save`` (:func:`from_stored` reverses it)."""
    packed, buffers = pack_tensors(tree)
    return {"json": dumps_json(packed), "tensors": buffers}


def from_stored(stored: Any, where: str = "") -> Any:
    """The plain data of a :func:`to_stored` dict (as ``torch.load(weights_only=True)`` read
    it), or a :class:`PlainDataError` saying what does not fit."""
    if not isinstance(stored, dict) or set(stored) != set(STORED_KEYS):
        raise PlainDataError(f"{_at(where)}expected the entries {list(STORED_KEYS)}")
    return unpack_tensors(loads_json(stored["json"], _join(where, "json")), stored["tensors"],
                          where)


def dumps_json(tree: Any) -> str:
    """Plain data without tensors (e.g. packed) as compact JSON text; floats keep every bit
    (``repr``), non-finite ones are written as ``NaN``/``Infinity``."""
    try:
        return json.dumps(tree, separators=(",", ":"), allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise PlainDataError(f"not JSON-able plain data: {exc}") from None


def loads_json(text: Any, where: str = "") -> Any:
    """The plain data of JSON ``text`` (a :class:`PlainDataError` if it is not JSON)."""
    if not isinstance(text, str):
        raise PlainDataError(f"{_at(where)}{_show(text)}, expected JSON text")
    try:
        return json.loads(text)
    except ValueError as exc:
        raise PlainDataError(f"{_at(where)}not JSON ({exc})") from None
    except RecursionError:
        raise PlainDataError(f"{_at(where)}JSON nested too deeply") from None


# ----------------------------------------------------------------------------------------
# decoding
_NONE = type(None)
_UNIONS = (Union, types.UnionType) if hasattr(types, "UnionType") else (Union,)


def from_plain(data: Any, tp: Any = Any, where: str = "value") -> Any:
    """The object of type annotation ``tp`` that plain ``data`` describes.

    Supported annotations: ``Any``, ``None``, ``bool``, ``int``, ``float``, ``str``,
    ``Optional``/``Union``, ``Literal``, ``Tuple[...]``, ``List[...]``, ``Dict[..., ...]``,
    ``np.ndarray``, ``torch.Tensor``, NamedTuples and registered or annotated dataclasses.
    """
    if tp is Any or tp is object:
        return _untyped(data, where)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in _UNIONS:
        if data is None and _NONE in args:
            return None
        options = [a for a in args if a is not _NONE]
        problems = []
        for option in options:
            try:
                return from_plain(data, option, where)
            except PlainDataError as exc:
                problems.append(str(exc))
        if len(options) == 1:
            raise PlainDataError(problems[0] + (" (or None)" if _NONE in args else ""))
        raise PlainDataError(f"{_at(where)}{_show(data)} fits none of {_type_name(tp)}")
    if origin is typing.Literal:
        if data not in args or type(data) not in {type(a) for a in args}:
            raise PlainDataError(f"{_at(where)}{_show(data)} is not one of {list(args)}")
        return data
    if tp is _NONE or tp is None:
        return _expect(data, data is None, "None", where)
    if tp is bool:
        return _expect(data, isinstance(data, bool), "a bool", where)
    if tp is int:
        return _expect(data, isinstance(data, int) and not isinstance(data, bool),
                       "an integer", where)
    if tp is float:
        return _expect(data, isinstance(data, (int, float)) and not isinstance(data, bool),
                       "a number", where)
    if tp is str:
        return _expect(data, isinstance(data, str), "a string", where)
    if tp is np.ndarray:
        if isinstance(data, np.ndarray):
            return data
        _expect(data, isinstance(data, torch.Tensor), "an array (tensor)", where)
        return data.detach().cpu().numpy()
    if tp is torch.Tensor:
        return _expect(data, isinstance(data, torch.Tensor), "a tensor", where)
    if origin is tuple or tp is tuple:
        items = _sequence(data, where)
        if not args or (len(args) == 2 and args[1] is Ellipsis):
            item_tp = args[0] if args else Any
            return tuple(from_plain(v, item_tp, f"{where}[{i}]") for i, v in enumerate(items))
        if len(items) != len(args):
            raise PlainDataError(f"{_at(where)}{len(items)} items, expected {len(args)}")
        return tuple(from_plain(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(items,
                                                                                       args)))
    if origin is list or tp is list:
        item_tp = args[0] if args else Any
        return [from_plain(v, item_tp, f"{where}[{i}]")
                for i, v in enumerate(_sequence(data, where))]
    if origin in (dict, collections.abc.Mapping) or tp is dict:
        key_tp, value_tp = args if args else (Any, Any)
        if not isinstance(data, dict):
            raise PlainDataError(f"{_at(where)}{_show(data)}, expected a dict")
        return {from_plain(k, key_tp, f"{where} key"): from_plain(v, value_tp, _join(where, k))
                for k, v in data.items()}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _dataclass(data, tp, where)
    if isinstance(tp, type) and issubclass(tp, tuple) and hasattr(tp, "_fields"):
        hints = typing.get_type_hints(tp)
        items = _sequence(data, where)
        if len(items) != len(tp._fields):
            raise PlainDataError(f"{_at(where)}{len(items)} items, expected {len(tp._fields)} "
                                 f"({tp.__name__}{tp._fields})")
        return tp(*(from_plain(v, hints.get(f, Any), _join(where, f))
                    for f, v in zip(tp._fields, items)))
    raise TypeError(f"from_plain: annotation {tp!r} of {where} is not supported")


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _dataclass(data: Any, cls: type, where: str) -> Any:
    if not isinstance(data, dict):
        raise PlainDataError(f"{_at(where)}{_show(data)}, expected a {cls.__name__} (a dict)")
    tag = data.get(TAG)
    if tag is not None:
        found = registered_type(tag) if isinstance(tag, str) else None
        if found is not cls:
            raise PlainDataError(f"{_at(where)}holds a {tag!r}, expected a {cls.__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(str(k) for k in data if k != TAG and k not in fields)
    if unknown:
        raise PlainDataError(f"{_at(where)}unknown field(s) {unknown} for {cls.__name__}")
    hints = _hints(cls)
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = from_plain(data[name], hints[name], _join(where, name))
        elif f.default is dataclasses.MISSING and \
                f.default_factory is dataclasses.MISSING:
            raise PlainDataError(f"{_at(where)}the required field {name!r} of {cls.__name__} "
                                 f"is missing")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise PlainDataError(f"{_at(where)}{exc}") from None


def _untyped(data: Any, where: str) -> Any:
    if data is None or isinstance(data, (bool, int, float, str, torch.Tensor)):
        return data
    if isinstance(data, dict):
        if TAG in data:
            tag = data[TAG]
            cls = registered_type(tag) if isinstance(tag, str) else None
            if cls is None:
                raise PlainDataError(f"{_at(where)}{TAG}={tag!r} is not a known dataclass")
            return _dataclass(data, cls, where)
        return {k: _untyped(v, _join(where, k)) for k, v in data.items()}
    if isinstance(data, list):
        return [_untyped(v, f"{where}[{i}]") for i, v in enumerate(data)]
    if isinstance(data, tuple):
        return tuple(_untyped(v, f"{where}[{i}]") for i, v in enumerate(data))
    raise PlainDataError(f"{_at(where)}{_show(data)} is not plain data")


def _expect(data: Any, ok: bool, what: str, where: str) -> Any:
    if not ok:
        raise PlainDataError(f"{_at(where)}{_show(data)}, expected {what}")
    return data


def _sequence(data: Any, where: str) -> Any:
    if not isinstance(data, (list, tuple)):
        raise PlainDataError(f"{_at(where)}{_show(data)}, expected a list")
    return data


def _at(where: str) -> str:
    """The prefix naming where a problem is ("" at the top)."""
    return f"{where}: " if where else ""


def _join(where: str, name: Any) -> str:
    return f"{where}.{name}" if where else str(name)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _show(data: Any) -> str:
    """A short description of a value for an error message."""
    if isinstance(data, torch.Tensor):
        return f"a tensor {tuple(data.shape)} {str(data.dtype).replace('torch.', '')}"
    text = repr(data)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{type(data).__name__} {text}"
