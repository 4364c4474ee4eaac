"""``no_grad``: the ``torch.no_grad()`` decorator without its cost when grad mode is already off.

``torch.no_grad()`` as a decorator builds and enters a context object on every call (several
microseconds); a decision of one plate goes through five such calls. This one checks
``torch.is_grad_enabled()`` and switches grad mode off (and back on afterwards) only when it
is on, so the decorated code always runs with grad mode off, as under ``torch.no_grad()``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar, cast

import torch

F = TypeVar("F", bound=Callable[..., Any])


def no_grad(fn: F) -> F:
    """Run ``fn`` with grad mode off (entering ``torch.no_grad()`` only if it is on)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if torch.is_grad_enabled():
            torch.set_grad_enabled(False)   # (a call, not a context object: half the cost)
            try:
                return fn(*args, **kwargs)
            finally:
                torch.set_grad_enabled(True)
        return fn(*args, **kwargs)

    return cast(F, wrapper)         # the same signature as fn's
