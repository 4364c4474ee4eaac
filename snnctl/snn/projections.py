"""Masked, signed projections between populations, and the connection patterns.

A projection's weight matrix is ``[pre, post]``. Its connectivity is a boolean ``mask``; its
sign is fixed (+1 excitatory, -1 inhibitory) and enforced: the stored weights are magnitudes
kept >= 0 and the effective weight is ``sign * magnitude`` on the mask, 0 elsewhere.

* :class:`Projection` - fixed weights shared by every network of the batch; ``mask`` and
  ``weight`` are buffers, so ``state_dict()``, ``load_state_dict()`` and ``.to()`` reach them.
* :class:`PlasticProjection` - one weight per synapse of the mask *and per network of the
  batch* (``weight`` is ``(B, n_synapses)``, bounded to ``[w_min, w_max]``), because each
  network learns on its own. The synapse list (``pre_idx``, ``post_idx``) is the mask in
  row-major order; :meth:`PlasticProjection.dense` gives the ``(B, pre, post)`` matrix.

Patterns (``pattern(n_pre, n_post, na)`` -> bool mask), named in the network's table:

* ``identity``: i -> i (n_pre == n_post).
* ``all_to_all``: every pre to every post.
* ``all_but_self``: every pre to every post except i -> i (lateral inhibition).
* ``block``: state neuron s -> striatal neurons s*na + a for every action a.
* ``to_action``: striatal neuron s*na + a -> action neuron a.
* ``from_action``: action neuron a -> striatal neurons s*na + a of every state s.
* ``block_lateral``: striatal neuron s*na + a -> s*na + a' for a' != a (within one state).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

EXCITATORY = 1
INHIBITORY = -1
SIGNS = (EXCITATORY, INHIBITORY)


def _identity(n_pre: int, n_post: int, na: int) -> torch.Tensor:
    if n_pre != n_post:
        raise ValueError(f"pattern 'identity' needs n_pre == n_post; got {n_pre}, {n_post}")
    return torch.eye(n_pre, dtype=torch.bool)


def _all_to_all(n_pre: int, n_post: int, na: int) -> torch.Tensor:
    return torch.ones(n_pre, n_post, dtype=torch.bool)


def _all_but_self(n_pre: int, n_post: int, na: int) -> torch.Tensor:
    return ~_identity(n_pre, n_post, na)


def _block(n_pre: int, n_post: int, na: int) -> torch.Tensor:
    if n_post != n_pre * na:
        raise ValueError(f"pattern 'block' needs n_post == n_pre*na; got n_pre={n_pre}, "
                         f"n_post={n_post}, na={na}")
    post_state = torch.arange(n_post) // na
    return post_state[None, :] == torch.arange(n_pre)[:, None]


def _to_action(n_pre: int, n_post: int, na: int) -> torch.Tensor:
    if n_post != na or n_pre % na:
        raise ValueError(f"pattern 'to_action' needs n_post == na and n_pre a multiple of na; "
                         f"got n_pre={n_pre}, n_post={n_post}, na={na}")
    return (torch.arange(n_pre) % na)[:, None] == torch.arange(n_post)[None, :]


def _from_action(n_pre: int, n_post: int, na: int) -> torch.Tensor:
    return _to_action(n_post, n_pre, na).T.contiguous()


def _block_lateral(n_pre: int, n_post: int, na: int) -> torch.Tensor:
    if n_pre != n_post or n_pre % na:
        raise ValueError(f"pattern 'block_lateral' needs n_pre == n_post, a multiple of na; "
                         f"got n_pre={n_pre}, n_post={n_post}, na={na}")
    state = torch.arange(n_pre) // na
    return (state[:, None] == state[None, :]) & ~torch.eye(n_pre, dtype=torch.bool)


PATTERNS: dict[str, Callable[[int, int, int], torch.Tensor]] = {
    "identity": _identity, "all_to_all": _all_to_all, "all_but_self": _all_but_self,
    "block": _block, "to_action": _to_action, "from_action": _from_action,
    "block_lateral": _block_lateral,
}


def make_mask(pattern: str, n_pre: int, n_post: int, na: int) -> torch.Tensor:
    """Boolean ``(n_pre, n_post)`` connectivity of a named pattern."""
    if pattern not in PATTERNS:
        raise ValueError(f"pattern={pattern!r} is unknown; allowed: {sorted(PATTERNS)}")
    return PATTERNS[pattern](n_pre, n_post, na)


def _check_sign(sign: int) -> None:
    if sign not in SIGNS:
        raise ValueError(f"sign={sign!r} must be +1 (excitatory) or -1 (inhibitory)")


class Projection(nn.Module):
    """Fixed masked, signed weights ``[pre, post]`` shared by the batch.

    ``weight`` holds magnitudes (>= 0 enforced); :meth:`effective` is ``sign*weight*mask``.
    A change of the weights is seen by whoever caches them through the tensor's version
    counter (in-place changes) and :data:`Projection.generation` (a replaced tensor).
    """

    generation = 0
    """Counts every assignment of a new tensor to a fixed projection's ``weight`` or ``mask``
    (in any instance)."""

    mask: torch.Tensor
    """(pre, post) bool connectivity (a buffer)."""
    weight: torch.Tensor
    """(pre, post) magnitudes (a buffer)."""

    def __setattr__(self, name: str, value: torch.Tensor | nn.Module) -> None:
        if name in ("weight", "mask"):
            Projection.generation += 1
        super().__setattr__(name, value)

    def __init__(self, mask: torch.Tensor, sign: int, weight: float,
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        _check_sign(sign)
        if weight < 0:
            raise ValueError(f"weight={weight!r} must be a magnitude >= 0 (the sign is separate)")
        self.sign = int(sign)
        self.register_buffer("mask", mask.clone())
        self.register_buffer("weight", torch.full(mask.shape, float(weight), dtype=dtype) * mask)

    @property
    def n_pre(self) -> int:
        return self.mask.shape[0]

    @property
    def n_post(self) -> int:
        return self.mask.shape[1]

    def effective(self) -> torch.Tensor:
        """Signed weight matrix ``(pre, post)``: sign * max(weight, 0) on the mask, else 0."""
        return self.sign * self.weight.clamp_min(0) * self.mask


class PlasticProjection(nn.Module):
    """Masked, signed weights with one value per synapse and per network: ``(B, n_syn)``.

    The backends read its synapses (``pre_idx``, ``post_idx``) and weights; learning rules
    change ``weight`` in place under ``torch.no_grad()``.
    """

    mask: torch.Tensor
    """(pre, post) bool connectivity (a buffer)."""
    pre_idx: torch.Tensor
    """(n_synapses,) int64 pre-synaptic neuron of each synapse (a buffer)."""
    post_idx: torch.Tensor
    """(n_synapses,) int64 post-synaptic neuron of each synapse (a buffer)."""
    post_action: torch.Tensor
    """(n_synapses,) int64 action of each synapse's post-synaptic neuron (a buffer)."""
    weight: torch.Tensor
    """(B, n_synapses) magnitudes (a buffer)."""

    def __init__(self, mask: torch.Tensor, sign: int, weight: float, w_min: float,
                 w_max: float, na: int, dtype: torch.dtype = torch.float32):
        super().__init__()
        _check_sign(sign)
        if not 0 <= w_min <= weight <= w_max:
            raise ValueError(f"need 0 <= w_min <= weight <= w_max; got w_min={w_min!r}, "
                             f"weight={weight!r}, w_max={w_max!r}")
        self.sign = int(sign)
        self.w_min = float(w_min)
        self.w_max = float(w_max)
        self.w_init = float(weight)
        self.register_buffer("mask", mask.clone())
        pre_idx, post_idx = mask.nonzero(as_tuple=True)
        self.register_buffer("pre_idx", pre_idx.clone())
        self.register_buffer("post_idx", post_idx.clone())
        self.register_buffer("post_action", post_idx % na)
        self.register_buffer("weight", torch.full((1, pre_idx.numel()), float(weight),
                                                  dtype=dtype))

    @property
    def n_pre(self) -> int:
        return self.mask.shape[0]

    @property
    def n_post(self) -> int:
        return self.mask.shape[1]

    @property
    def n_synapses(self) -> int:
        return self.pre_idx.numel()

    def resize(self, batch: int) -> None:
        """Fresh weights (``w_init``) for ``batch`` networks."""
        self.weight = torch.full((batch, self.n_synapses), self.w_init,
                                 dtype=self.weight.dtype, device=self.weight.device)

    def clamp_(self) -> None:
        """Enforce the bounds (and so the sign) in place."""
        self.weight.clamp_(self.w_min, self.w_max)

    def dense(self) -> torch.Tensor:
        """Signed ``(B, pre, post)`` weight matrices (0 off the mask)."""
        out = torch.zeros(self.weight.shape[0], self.n_pre, self.n_post,
                          dtype=self.weight.dtype, device=self.weight.device)
        out[:, self.pre_idx, self.post_idx] = self.sign * self.weight
        return out
