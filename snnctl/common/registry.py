"""Kinds that register themselves by name (the idiom of Gymnasium's ``register``/``make`` and
stable-baselines3's policy aliases).

A :class:`Registry` maps a name to a *kind*: an object that owns everything that differs
between the members of one family (a plant kind its env, trajectory row, metrics and plots; a
controller kind its construction and checkpoint state). Callers look a kind up by name and call
it; they never branch on the name.

A kind is registered either as the object itself or as an *entry point*, ``"module:attribute"``,
imported on its first look-up, so that registering the built-in kinds imports nothing heavy
(stable-baselines3, matplotlib) until a run asks for one.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """Kinds of one family by name.

    Args:
        family: what a name selects, as the config key says it (``"controller"``,
            ``"plant.kind"``): unknown names are refused with ``<family>=<name> is unknown``.
    """

    def __init__(self, family: str) -> None:
        self.family = family
        self._kinds: dict[str, T] = {}
        self._entry_points: dict[str, str] = {}

    def register(self, name: str, kind: T | str) -> None:
        """Register ``kind`` (the object, or its ``"module:attribute"`` entry point) as
        ``name``. A name is registered once; registering it again raises ``ValueError``."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.family} name must be a non-empty string; got {name!r}")
        if name in self._kinds or name in self._entry_points:
            raise ValueError(f"{self.family}={name!r} is registered already")
        if isinstance(kind, str):
            module, sep, attribute = kind.partition(":")
            if not sep or not module or not attribute:
                raise ValueError(f"entry point {kind!r} of {self.family}={name!r} must be "
                                 f"'module:attribute'")
            self._entry_points[name] = kind
        else:
            self._kinds[name] = kind

    def unregister(self, name: str) -> None:
        """Forget ``name`` (a test's stand-in kind, say); unknown names are ignored."""
        self._kinds.pop(name, None)
        self._entry_points.pop(name, None)

    def get(self, name: str) -> T:
        """The kind registered as ``name`` (imported on first use); ``ValueError`` naming the
        allowed names for an unknown one."""
        kind = self._kinds.get(name)
        if kind is not None:
            return kind
        point = self._entry_points.get(name) if isinstance(name, str) else None
        if point is None:
            raise ValueError(f"{self.family}={name!r} is unknown; allowed: {list(self.names())}")
        module, _, attribute = point.partition(":")
        kind = getattr(importlib.import_module(module), attribute)
        self._kinds[name] = kind
        del self._entry_points[name]
        return kind

    def names(self) -> tuple[str, ...]:
        """Every registered name, sorted."""
        return tuple(sorted({*self._kinds, *self._entry_points}))

    def __contains__(self, name: object) -> bool:
        return name in self._kinds or name in self._entry_points

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())
