"""Leaky integrate-and-fire neurons: a pure step function over an explicit state.

Membrane equation (per neuron, time in network steps, current in units of "threshold per
step" with unit capacitance)::

    dv/dt = -(v - v_rest) * leak_rate + I

Over one step ``dt`` with the current held constant the exact solution is::

    v(t + dt) = v_rest + (v - v_rest) * a + I * g,
    a = exp(-leak_rate * dt),   g = (1 - a) / leak_rate   (g = dt if leak_rate = 0)

A neuron spikes when ``v > threshold``; its membrane is then set to ``v_reset``; finally the
membrane is floored at ``v_floor`` (``-inf``: no floor). With ``leak_rate = 0``, ``dt = 1``,
``threshold = 0.5``, ``v_reset = 0`` and no floor this is exactly the reference's
integrate-and-fire neuron (``v += I``; spike when ``v > 0.5``; hard reset to 0).

Batch first: the state is ``(B, n)`` (or any shape); one neuron or thousands of independent
networks run through the same code.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch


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
    def integrate_and_fire(cls) -> LIFParams:
        """The reference's neuron: no leak, threshold 0.5, reset 0, no floor."""
        return cls(threshold=0.5, v_reset=0.0, v_rest=0.0, v_floor=-math.inf,
                   leak_rate_per_step=0.0, dt_steps=1.0)


class LIFState(NamedTuple):
    """Membrane potentials ``v`` (batch first, any shape)."""

    v: torch.Tensor


def lif_init(shape: tuple[int, ...], params: LIFParams, dtype: torch.dtype = torch.float32,
             device: torch.device | None = None) -> LIFState:
    """Every neuron at rest."""
    return LIFState(v=torch.full(shape, float(params.v_rest), dtype=dtype, device=device))


@functools.lru_cache(maxsize=256)
def _scalars(values: tuple[float, ...], dtype: torch.dtype, device: str
             ) -> tuple[torch.Tensor, ...]:
    return tuple(torch.tensor(x, dtype=dtype, device=device) for x in values)


def scalars(values: tuple[float, ...], dtype: torch.dtype, device: torch.device
            ) -> tuple[torch.Tensor, ...]:
    """Constants as 0-d tensors of ``dtype`` (each rounded once to it), cached."""
    return _scalars(tuple(float(x) for x in values), dtype, str(device))


def membrane_step(v, current, decay, gain, v_rest):
    """The leak and input of one step, ``((v - v_rest) * decay + v_rest) + current * gain``:
    operators only, so that the same function runs on tensors (:func:`lif_step`) and, compiled,
    on scalars in the numba backend."""
    return (v - v_rest) * decay + v_rest + current * gain


def lif_step(state: LIFState, current: torch.Tensor, params: LIFParams
             ) -> tuple[LIFState, torch.Tensor]:
    """One exact LIF step under a current held constant over the step.

    The operations, in this order and each rounded to the membranes' dtype (the numba
    backend performs the same ones): ``v' = ((v - v_rest) * decay + v_rest) + current * gain``;
    spike where ``v' > threshold``; spiking membranes set to ``v_reset``; the floor.

    Args:
        state: membranes ``v`` of shape ``S``.
        current: input current of shape ``S`` (threshold units per step).
        params: neuron constants.
    Returns:
        (new state, spikes) with spikes a bool tensor of shape ``S``.
    """
    v0 = state.v
    v_rest, decay, gain, threshold = scalars(
        (params.v_rest, params.decay, params.gain, params.threshold), v0.dtype, v0.device)
    v = membrane_step(v0, current, decay, gain, v_rest)
    spikes = v > threshold
    v = v.masked_fill(spikes, params.v_reset)
    if params.v_floor != -math.inf:
        v = v.clamp_min(params.v_floor)
    return LIFState(v=v), spikes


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
