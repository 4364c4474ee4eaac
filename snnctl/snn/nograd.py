"""``no_grad``: the ``torch.no_grad()`` decorator without its cost when grad mode is already off.

``torch.no_grad()`` as a decorator builds and enters a context object on every call (several
microseconds); a decision of one plate goes through five such calls. This one checks
``torch.is_grad_enabled()`` and enters no-grad mode only when it is on, so the decorated code
always runs with grad mode off, as under ``torch.no_grad()``.
"""

from __future__ import annotations

import functools
from typing import Callable, TypeVar

import torch

F = TypeVar("F", bound=Callable)


def no_grad(fn: F) -> F:
    """Run ``fn`` with grad mode off (entering ``torch.no_grad()`` only if it is on)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if torch.is_grad_enabled():
            with torch.no_grad():
                return fn(*args, **kwargs)
        return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
