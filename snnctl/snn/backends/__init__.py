"""How a BDM-SNN runs: the backend protocol and its registry.

A backend simulates the decisions of a :class:`~snnctl.snn.bdm.BDMSNN` (and integrates a
rule's eligibility traces during them) and runs the rule's reward bookkeeping (the TD
settlement and the dopamine release of :mod:`snnctl.snn.plasticity`). Registered backends:

* ``reference`` (:mod:`.reference`): the step-by-step definition in torch; any device and
  dtype. Every other backend is tested against it.
* ``numba`` (:mod:`.numba`): compiled kernels (numba, no compiler needed), CPU, float32; each
  network runs until its own decision is over; large batches split over threads. Its spikes,
  decisions, visits and noise positions equal the reference's, and its traces, weights and
  critic too (the same operations in the same order and precision).

``backend="auto"`` (the default) picks ``numba`` where it can run and ``reference``
otherwise, and says which in the log (a fallback names the reason). A name that is not
registered, or a backend that cannot run the network (``numba`` without numba, or for a
float64 or non-CPU network), is a ``ValueError`` saying why - never a silent fallback.

A new backend registers itself with :func:`register_backend` (the ``register_controller``
idiom of :mod:`snnctl.runs.session`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import torch

from snnctl.snn.backends import numba as numba_backend
from snnctl.snn.backends import reference

if TYPE_CHECKING:
    from snnctl.snn.bdm import BDMSNN, Decision, Traces
    from snnctl.snn.rstdp import RSTDPRule

log = logging.getLogger("snnctl")

AUTO = "auto"
"""The backend name that picks a registered backend by what the network needs."""
AUTO_ORDER = ("numba", "reference")
"""What ``auto`` tries, fastest first."""


class Backend(Protocol):
    """What a backend does for one network (one instance per network: it may cache)."""

    name: str

    def decide(self, net: BDMSNN, state: torch.Tensor, explore: bool,
               traces: Traces | None, record: bool) -> Decision:
        """One decision of every network for its validated (B,) int64 ``state``; updates the
        visits and noise positions, and ``traces.eligibility`` when given. With
        ``traces.settle``, first ``settle(traces.settle, its has_pending, state)``."""
        ...

    def prepare(self, net: BDMSNN) -> None:
        """Build now what the backend caches for ``net``'s structure and fixed weights, so
        that its first decision does not (a controller's warm-up before the first timed
        step)."""
        ...

    def settle(self, rule: RSTDPRule, rows: torch.Tensor,
               next_state: torch.Tensor | None) -> None:
        """The TD settlement of the pending rewards of ``rows`` (B,) bool given each row's
        next state (None: the episode ended, V(s') = 0), then their dopamine release."""
        ...

    def stage_reward(self, rule: RSTDPRule, reward: Any, active: Any, terminal: Any,
                     discount: Any) -> None:
        """Hold the TD rewards (B,) of the ``active`` rows until the next state is known,
        with the factor ``discount`` (B,) of V(s') in their TD errors; settle at once
        (V(s') = 0) the rows whose episode ended (``terminal``). Per-network inputs are
        tensors or arrays."""
        ...

    def release(self, rule: RSTDPRule, release: torch.Tensor, rows: torch.Tensor) -> None:
        """Dopamine ``release`` (B,) into ``rows`` (B,) bool and the bounded weight change."""
        ...


Factory = Callable[["BDMSNN"], Backend]
Availability = Callable[["BDMSNN"], str | None]
_REGISTRY: dict[str, tuple[Factory, Availability]] = {}


def register_backend(name: str, factory: Factory, unavailable: Availability) -> None:
    """Make ``backend=<name>`` available: ``factory(net)`` builds it for a network;
    ``unavailable(net)`` says why it cannot run that network (None: it can)."""
    if name == AUTO:
        raise ValueError(f"backend name {AUTO!r} is reserved")
    _REGISTRY[name] = (factory, unavailable)


def registered() -> tuple[str, ...]:
    """Names a config may give: ``auto`` and every registered backend."""
    return (AUTO,) + tuple(sorted(_REGISTRY))


def select_backend(name: str, net: BDMSNN) -> Backend:
    """The backend ``name`` for ``net`` (``auto``: the first of :data:`AUTO_ORDER` that can
    run it, logged)."""
    if name == AUTO:
        reasons: list[str] = []
        for cand in AUTO_ORDER:
            factory, unavailable = _REGISTRY[cand]
            why = unavailable(net)
            if why is None:
                if reasons:
                    log.info("BDM-SNN backend: %s (auto; not %s)", cand, "; ".join(reasons))
                else:
                    log.debug("BDM-SNN backend: %s (auto)", cand)
                return factory(net)
            reasons.append(f"{cand}: {why}")
        raise ValueError(f"no backend can run this network: {'; '.join(reasons)}")
    if name not in _REGISTRY:
        raise ValueError(f"backend={name!r} is not registered; registered: {registered()}")
    factory, unavailable = _REGISTRY[name]
    why = unavailable(net)
    if why is not None:
        raise ValueError(f"backend={name!r} cannot run this network: {why}")
    return factory(net)


register_backend("reference", reference.ReferenceBackend, lambda net: None)
register_backend("numba", numba_backend.NumbaBackend, numba_backend.unavailable)
