"""Leaky integrate-and-fire neurons: a pure step function over an explicit state.

Membrane equation (per neuron, time in network steps, current in units of "threshold per
step" with unit capacitance)::

    dv/dt = -(v - v_rest) * leak_rate + I

Over one step ``dt`` with the current held constant the exact solution is::

    v(t + dt) = v_rest + (v - v_rest) * a + I * g,     a = exp(-leak_rate * dt),
                                                      g = (1 - a) / leak_rate   (g = dt if leak_rate = 0)

A neuron spikes when ``v > threshold``; its membrane is then set to ``v_reset``; finally the
membrane is floored at ``v_floor`` (``-inf``: no floor). With ``leak_rate = 0``, ``dt = 1``,
``threshold = 0.5``, ``v_reset = 0`` and no floor this is exactly the reference's
integrate-and-fire neuron (``v += I``; spike when ``v > 0.5``; hard reset to 0).

Batch first: the state is ``(B, n)`` (or any shape); one neuron or thousands of independent
networks run through the same code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional, Tuple

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class LIFParams:
    """Parameters of a LIF neuron (units: network steps and threshold units)."""

    threshold: float = 1.0
    """Spike when v > threshold."""
    v_reset: float = 0.0
    """Membrane value after a spike."""
    v_rest: float = 0.0
    """Resting potential the leak pulls toward."""
    v_floor: float = -math.inf
    """Lower bound of the membrane (-inf: none, as in the reference)."""
    leak_rate_per_step: float = 0.05
    """1/tau_m in 1/step (0: no leak, integrate-and-fire)."""
    dt_steps: float = 1.0
    """Integration step in network steps."""

    def __post_init__(self) -> None:
        for name in ("threshold", "v_reset", "v_rest", "leak_rate_per_step", "dt_steps"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name}={v!r} must be a finite number")
        if self.leak_rate_per_step < 0:
            raise ValueError(f"leak_rate_per_step={self.leak_rate_per_step!r} must be >= 0")
        if self.dt_steps <= 0:
            raise ValueError(f"dt_steps={self.dt_steps!r} must be > 0")
        if not isinstance(self.v_floor, (int, float)) or math.isnan(self.v_floor) \
                or self.v_floor == math.inf:
            raise ValueError(f"v_floor={self.v_floor!r} must be a number < inf (or -inf)")
        if self.v_reset < self.v_floor:
            raise ValueError(f"v_reset={self.v_reset!r} must be >= v_floor={self.v_floor!r}")

    @property
    def decay(self) -> float:
        """a = exp(-leak_rate * dt): membrane factor over one step."""
        return math.exp(-self.leak_rate_per_step * self.dt_steps)

    @property
    def gain(self) -> float:
        """g = (1 - a) / leak_rate (dt when leak_rate = 0): voltage per unit current per step."""
        if self.leak_rate_per_step == 0:
            return self.dt_steps
        return (1.0 - self.decay) / self.leak_rate_per_step

    @classmethod
    def integrate_and_fire(cls) -> "LIFParams":
        """The reference's neuron: no leak, threshold 0.5, reset 0, no floor."""
        return cls(threshold=0.5, v_reset=0.0, v_rest=0.0, v_floor=-math.inf,
                   leak_rate_per_step=0.0, dt_steps=1.0)


class LIFState(NamedTuple):
    """Membrane potentials ``v`` (batch first, any shape)."""

    v: torch.Tensor


def lif_init(shape: Tuple[int, ...], params: LIFParams, dtype: torch.dtype = torch.float32,
             device: Optional[torch.device] = None) -> LIFState:
    """Every neuron at rest."""
    return LIFState(v=torch.full(shape, float(params.v_rest), dtype=dtype, device=device))


def lif_step(state: LIFState, current: torch.Tensor, params: LIFParams
             ) -> Tuple[LIFState, torch.Tensor]:
    """One exact LIF step under a current held constant over the step.

    Args:
        state: membranes ``v`` of shape ``S``.
        current: input current, broadcastable to ``S`` (threshold units per step).
        params: neuron constants.
    Returns:
        (new state, spikes) with spikes a bool tensor of shape ``S``.
    """
    a = params.decay
    if params.v_rest == 0.0:
        v = torch.add(state.v * a, current, alpha=params.gain)
    else:
        v = torch.add((state.v - params.v_rest) * a + params.v_rest, current, alpha=params.gain)
    spikes = v > params.threshold
    v = v.masked_fill(spikes, params.v_reset)
    if params.v_floor != -math.inf:
        v = v.clamp_min(params.v_floor)
    return LIFState(v=v), spikes


def _integrate_(v: torch.Tensor, current: torch.Tensor, params: LIFParams) -> None:
    """The membrane's leak and input in place, in :func:`lif_step`'s operation order:
    v <- (v - v_rest) * decay + v_rest + gain * current."""
    a = params.decay
    if params.v_rest == 0.0:
        v.mul_(a)
    else:
        v.sub_(params.v_rest).mul_(a).add_(params.v_rest)
    v.add_(current, alpha=params.gain)


def lif_step_(v: torch.Tensor, current: torch.Tensor, params: LIFParams,
              spikes_out: torch.Tensor) -> torch.Tensor:
    """:func:`lif_step` in place: the same operations in the same order (so bit-identical
    membranes and spikes), without allocating.

    Args:
        v: membranes of shape ``S``, advanced in place.
        current: input current of shape ``S`` (threshold units per step).
        params: neuron constants.
        spikes_out: bool tensor of shape ``S`` that receives the spikes.
    Returns:
        ``spikes_out``.
    """
    _integrate_(v, current, params)
    torch.gt(v, params.threshold, out=spikes_out)
    v.masked_fill_(spikes_out, params.v_reset)
    if params.v_floor != -math.inf:
        v.clamp_min_(params.v_floor)
    return spikes_out


def lif_closed_form(v0: float, current: float, t_steps: torch.Tensor, params: LIFParams
                    ) -> torch.Tensor:
    """Sub-threshold membrane at times ``t_steps`` (no spike) from ``v0`` under constant current.

    v(t) = v_rest + (v0 - v_rest) * exp(-leak_rate*t) + I*(1 - exp(-leak_rate*t))/leak_rate
    (v0 + I*t with no leak).
    """
    t = torch.as_tensor(t_steps, dtype=torch.float64)
    lam = params.leak_rate_per_step
    if lam == 0:
        return params.v_rest + (v0 - params.v_rest) + current * t
    e = torch.exp(-lam * t)
    return params.v_rest + (v0 - params.v_rest) * e + current * (1 - e) / lam


class LIF(nn.Module):
    """Thin module around :func:`lif_step`; keeps the membranes as a (non-persistent) buffer.

    ``forward(current)`` advances one step and returns the spikes as floats (0/1) of the
    current's shape; the state is (re)allocated at the current's shape when it changes.
    Forward hooks on this module see every step's spikes (used by the learning rules).
    """

    def __init__(self, params: LIFParams):
        super().__init__()
        self.params = params
        self.register_buffer("v", torch.zeros(0), persistent=False)

    def reset_state(self) -> None:
        """Every membrane back to rest (shape kept)."""
        if self.v.numel():
            self.v = torch.full_like(self.v, float(self.params.v_rest))

    def forward(self, current: torch.Tensor) -> torch.Tensor:
        if self.v.shape != current.shape:
            self.v = lif_init(tuple(current.shape), self.params, current.dtype,
                              current.device).v
        state, spikes = lif_step(LIFState(self.v), current, self.params)
        self.v = state.v
        return spikes.to(current.dtype)


class NumpyLIF:
    """:func:`lif_step` on float32 NumPy arrays, in place: the same numbers as torch's
    float32 CPU :func:`lif_step` (used by the BDM-SNN's small-overhead fast kernel, where a
    NumPy operation on a tiny array costs about 1 us against 3-10 us for torch).

    Torch evaluates ``torch.add(v * a, current, alpha=gain)`` as a fused multiply-add
    ``fma(gain, current, v*a)`` (one rounding) with ``a``, ``gain``, ``threshold``, ``v_reset``
    and ``v_floor`` rounded to float32. NumPy has no fma: the product of two float32 values is
    exact in float64, the float64 sum is then rounded to float32. That equals the fma except
    when the float64 sum itself was inexact *and* its rounding lands exactly on a float32
    rounding midpoint (probability about 2**-29 per operation); the equality tests check it.
    """

    def __init__(self, params: LIFParams):
        self.params = params
        # 0-d arrays: NumPy converts them faster than scalars on every call.
        self.a = np.array(params.decay, dtype=np.float32)
        self.g = np.array(np.float32(params.gain), dtype=np.float64)
        self.threshold = np.array(params.threshold, dtype=np.float32)
        self.v_reset = np.array(params.v_reset, dtype=np.float32)
        self.v_rest = np.array(params.v_rest, dtype=np.float32)
        self.v_floor = (None if params.v_floor == -math.inf
                        else np.array(params.v_floor, dtype=np.float32))
        self.plain = bool(self.a == 1 and self.g == 1)
        """No leak and unit gain: v + I is a single float32 addition."""

    def step(self, v: np.ndarray, current: np.ndarray, spikes_out: np.ndarray,
             scratch32: np.ndarray, scratch64: np.ndarray) -> np.ndarray:
        """Advance float32 membranes ``v`` in place under ``current`` (same shape); spikes
        (bool) go to ``spikes_out``; ``scratch32`` / ``scratch64`` are float32 / float64
        arrays of the same shape. Returns ``spikes_out``."""
        if self.plain and self.v_rest == 0:
            np.add(v, current, out=v)
        else:
            if self.v_rest == 0:
                np.multiply(v, self.a, out=scratch32)
            else:
                np.subtract(v, self.v_rest, out=scratch32)
                np.multiply(scratch32, self.a, out=scratch32)
                np.add(scratch32, self.v_rest, out=scratch32)
            np.multiply(current, self.g, out=scratch64)
            np.add(scratch64, scratch32, out=scratch64)
            np.copyto(v, scratch64, casting="same_kind")
        np.greater(v, self.threshold, out=spikes_out)
        np.copyto(v, self.v_reset, where=spikes_out)
        if self.v_floor is not None:
            np.maximum(v, self.v_floor, out=v)
        return spikes_out


def lif_step_split_(v: torch.Tensor, current: torch.Tensor, params: LIFParams,
                    spikes_out: np.ndarray, spikes_float: torch.Tensor,
                    scratch: torch.Tensor) -> np.ndarray:
    """:func:`lif_step_` for large float32 CPU batches, bit-identical: the membrane arithmetic
    with the same torch operations, the threshold comparison (against the float32 threshold,
    as torch compares) through a NumPy view, the reset and floor as float operations (torch's
    bool kernels cost several times more at this size: masked_fill_, gt into bool, bool->float
    copies). A spiking membrane becomes ``v * 0 + v_reset * 1`` = ``v_reset``, the others
    ``v * 1 + v_reset * 0`` = ``v``, exactly.

    Args:
        v: (B, n) contiguous float32 membranes, advanced in place.
        current: (B, n) float32 input current.
        params: neuron constants.
        spikes_out: (B, n) bool NumPy array receiving the spikes.
        spikes_float: (B, n) contiguous float32 tensor receiving them as 0/1.
        scratch: (B, n) float32 tensor.
    Returns:
        ``spikes_out``.
    """
    _integrate_(v, current, params)
    np.greater(v.numpy(), np.float32(params.threshold), out=spikes_out)
    np.copyto(spikes_float.numpy(), spikes_out)
    torch.sub(1.0, spikes_float, out=scratch)
    v.mul_(scratch)
    if params.v_reset != 0.0:
        v.add_(spikes_float, alpha=params.v_reset)
    if params.v_floor != -math.inf:
        v.clamp_min_(params.v_floor)
    return spikes_out
