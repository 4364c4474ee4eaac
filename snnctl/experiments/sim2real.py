"""Sim-to-real transfer of a spiking controller (the paper's Section 4.2).

Weights learned in simulation are carried to the target plant (the emulator with a reality
gap, or a real plate). The topology (every projection's connectivity mask and sign) and the
learned weights are frozen; only two global factors are fitted, one multiplying every
excitatory weight and one every inhibitory weight, so that the firing-rate distribution of the
output neurons (PM) on the target plant matches the one recorded in simulation. Control then
continues with online R-STDP.

Method (:func:`run_calibration`):

1. Reference: run the controller in simulation with learning off for
   ``reference_decisions`` decisions; after each decision record the firing rate (spikes per
   network step) of every PM neuron of every network.
2. Fit: a coarse-to-fine search on a log grid of (excitatory, inhibitory) factors. Each
   candidate runs ``candidate_decisions`` decisions on the target plant with learning off;
   its distance to the reference is the sum over PM ranks (the winner's rate, the
   runner-up's, ...) of the 1-Wasserstein distance between the target and the reference
   rate distributions (rank order makes the excitatory drive, which sets the winner's rate,
   and the inhibition, which silences the losers, separately visible).
3. The best factors are applied, the rates recorded again ("after"), and the factors,
   distances, search history and the three histograms (simulation, before, after) are
   written to the run folder (``sim2real.json``, ``pm_rates_hist.png``).

What the controller must offer (a registered controller kind, :data:`snnctl.controllers.
CONTROLLERS`, whose ``set_learning`` switches its learning):

* its networks as ``torch.nn.Module`` (the controller itself, or attributes of it) built from
  :class:`snnctl.snn.projections.Projection` / ``PlasticProjection`` (their ``sign`` says
  excitatory or inhibitory);
* a method ``pm_rates() -> ndarray (..., n_actions)`` giving the last decision's PM firing
  rates (spikes per network step).

Every run of the calibration is the closed loop (:mod:`snnctl.loop`) with learning off, and
the control after it the closed loop with learning on.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.figure import Figure
from scipy.stats import wasserstein_distance
from torch import nn

from snnctl.common.figures import png_bytes
from snnctl.common.io import atomic_write_bytes, atomic_write_json
from snnctl.controllers.base import CONTROLLERS
from snnctl.loop.core import Callback, ClosedLoop, LoopOptions, LoopState, Recorder
from snnctl.plants.plate import PlatePlant
from snnctl.snn.projections import PlasticProjection, Projection
from snnctl.spec import RunSpec

RESULT_FILE = "sim2real.json"
HIST_FILE = "pm_rates_hist.png"
CONTROL_FILE = "sim2real_control.json"
HIST_FIGURE_IN = (9.0, 3.4)
"""Size of the histogram figure, inches."""
HIST_HEADROOM = 1.05
"""The histograms reach 5 % beyond the largest rate seen."""


@dataclass(frozen=True)
class Sim2RealConfig:
    """Constants of the calibration (decisions are controller decisions = env steps)."""

    reference_decisions: int = 400
    """Decisions recorded in simulation (the reference distribution)."""
    candidate_decisions: int = 80
    """Decisions on the target plant per candidate pair of factors."""
    rounds: int = 4
    """Coarse-to-fine rounds of the grid search."""
    grid_points: int = 3
    """Points per factor and round (odd, >= 3; the grid is centred on the best so far)."""
    initial_log2_span: float = 2.0
    """First round: factors from 2^-span to 2^+span around the start (x/÷4)."""
    shrink: float = 0.5
    """Span factor from one round to the next."""
    min_factor: float = 1.0 / 16.0
    max_factor: float = 16.0
    hist_bins: int = 20
    """Bins of the firing-rate histograms (spikes per network step, 0 to the largest rate)."""
    seed: int = 0
    """Seed of the env resets and controller resets during the calibration."""

    def __post_init__(self) -> None:
        for f in ("reference_decisions", "candidate_decisions", "rounds", "hist_bins"):
            v = getattr(self, f)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{f}={v!r} must be an integer >= 1")
        if not isinstance(self.grid_points, int) or self.grid_points < 3 \
                or self.grid_points % 2 == 0:
            raise ValueError(f"grid_points={self.grid_points!r} must be an odd integer >= 3")
        if not self.initial_log2_span > 0 or not 0 < self.shrink < 1:
            raise ValueError(f"need initial_log2_span > 0 and 0 < shrink < 1; got "
                             f"{self.initial_log2_span!r}, {self.shrink!r}")
        if not 0 < self.min_factor < 1 < self.max_factor:
            raise ValueError(f"need 0 < min_factor < 1 < max_factor; got "
                             f"{self.min_factor!r}, {self.max_factor!r}")


# --- access to the network ------------------------------------------------------------------
def module_roots(controller: Any) -> list[nn.Module]:
    """The ``nn.Module`` objects of a controller (itself, its attributes, lists/dicts of them)."""
    if isinstance(controller, nn.Module):
        return [controller]
    roots: list[nn.Module] = []
    for value in vars(controller).values():
        items = value.values() if isinstance(value, dict) else (
            value if isinstance(value, (list, tuple)) else [value])
        roots += [v for v in items if isinstance(v, nn.Module)]
    return roots


def _named_modules(controller: Any):
    seen = set()
    for root in module_roots(controller):
        for name, mod in root.named_modules():
            if id(mod) not in seen:
                seen.add(id(mod))
                yield name, mod


class WeightScaler:
    """Scales every excitatory and every inhibitory weight by global factors.

    Factors are relative to the weights at construction (the transferred ones). Plastic
    projections' bounds (``w_min``, ``w_max``, ``w_init``) are scaled with them, so that R-STDP
    continues in the scaled range.
    """

    def __init__(self, controller: Any):
        self.controller = controller
        self.projections = [m for _, m in _named_modules(controller)
                            if isinstance(m, (Projection, PlasticProjection))]
        if not self.projections:
            raise ValueError(
                f"{type(controller).__name__} exposes no snnctl.snn.projections Projection / "
                "PlasticProjection modules: its weights cannot be scaled")
        self._base = [m.weight.detach().clone() for m in self.projections]
        # (w_min, w_max, w_init) of a plastic projection, None for a fixed one.
        self._bounds: list[tuple[float, float, float] | None] = [
            (m.w_min, m.w_max, m.w_init) if isinstance(m, PlasticProjection) else None
            for m in self.projections]
        self.factors = (1.0, 1.0)

    @property
    def counts(self) -> dict[str, int]:
        """Number of excitatory / inhibitory projections found."""
        exc = sum(m.sign > 0 for m in self.projections)
        return {"excitatory": exc, "inhibitory": len(self.projections) - exc}

    def apply(self, excitatory: float, inhibitory: float) -> None:
        """Set the factors (relative to the transferred weights)."""
        for name, v in (("excitatory", excitatory), ("inhibitory", inhibitory)):
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}={v!r} must be a finite factor > 0")
        self.factors = (float(excitatory), float(inhibitory))
        with torch.no_grad():
            for m, base, bounds in zip(self.projections, self._base, self._bounds):
                k = excitatory if m.sign > 0 else inhibitory
                if m.weight.shape != base.shape:
                    raise ValueError(f"a projection's weight changed shape {tuple(base.shape)}"
                                     f" -> {tuple(m.weight.shape)} during the calibration "
                                     "(do not reset the controller to another batch)")
                m.weight.copy_(base * k)
                if bounds is not None and isinstance(m, PlasticProjection):
                    w_min, w_max, w_init = bounds
                    m.w_min, m.w_max, m.w_init = w_min * k, w_max * k, w_init * k


class PMRecorder:
    """Firing rates of the PM neurons during the last decision (spikes per network step),
    from the controller's ``pm_rates()``."""

    def __init__(self, controller: Any):
        rates = getattr(controller, "pm_rates", None)
        if not callable(rates):
            raise ValueError(f"{type(controller).__name__} has no pm_rates() method: its PM "
                             f"firing rates cannot be recorded")
        self.rates = rates

    def take(self) -> np.ndarray:
        """Rates ``(networks, n_actions)`` of the last decision."""
        rates = np.asarray(self.rates(), dtype=np.float64)
        return rates.reshape(-1, rates.shape[-1])


class _TakeRates(Callback):
    """After each step of the loop on which the controller decided (its record's
    ``decided``; a controller without one decides every step), that decision's PM rates: a
    decision held over several steps counts once, and a step before the first decision
    (a task that waits) has none."""

    def __init__(self, recorder: PMRecorder):
        self.recorder = recorder
        self.rates: list[np.ndarray] = []

    def on_step(self, loop: ClosedLoop, row: Mapping[str, Any]) -> None:
        if row.get("decided", True):
            self.rates.append(self.recorder.take())


# --- running ----------------------------------------------------------------------------------
@dataclass
class RunRecord:
    """What one closed-loop run on an env recorded."""

    rates: np.ndarray
    """(decisions * networks, n_actions) PM rates."""
    in_target: np.ndarray
    """(decisions,) bool: ball in the target region after each step."""
    error_m: np.ndarray
    """(decisions,) radial distance of the (measured) ball from the target after each step."""
    reward: np.ndarray
    """(decisions,) summed reward of each step."""
    episodes: int = 1


def run_controller(controller: Any, env: Any, decisions: int, recorder: PMRecorder | None,
                   learn: bool, seed: int | None = None) -> RunRecord:
    """Run ``decisions`` env steps of the closed loop (:class:`~snnctl.loop.ClosedLoop`);
    records PM rates when ``recorder`` is given.

    ``learn``: the controller learns or not (its kind's ``set_learning``). ``seed`` seeds the
    first env reset; episodes that end are reset without a seed. The controller is reset for
    one plate, keeping its weights and its random streams.
    """
    kind = CONTROLLERS.get(controller.name)
    unwrapped = getattr(env, "unwrapped", env)
    plant = PlatePlant(RunSpec(plant=unwrapped.params, task=unwrapped.decision,
                               controller=controller.name, steps=decisions))
    obs, _ = env.reset(seed=seed)
    controller.reset(batch=1)  # no seed: a new seed may give fresh networks (weights lost)
    rows, rates = Recorder(), _TakeRates(recorder) if recorder is not None else None
    callbacks: list[Callback] = [rows] + ([rates] if rates is not None else [])
    loop = ClosedLoop(env, controller, kind, plant, LoopOptions(steps=decisions, learn=learn),
                      LoopState(obs=np.asarray(obs)), callbacks)
    loop.run()
    traj = rows.arrays()
    error = np.hypot(traj["true_x_m"] - traj["target_x_m"], traj["true_y_m"] - traj["target_y_m"])
    taken = rates.rates if rates is not None else []
    n_actions = taken[0].shape[-1] if taken else 0
    return RunRecord(rates=np.concatenate(taken) if taken else np.zeros((0, n_actions)),
                     in_target=np.asarray(traj["in_target"], dtype=bool), error_m=error,
                     reward=traj["env_reward_x"] + traj["env_reward_y"],
                     episodes=loop.state.episode + 1)


def rate_distance(reference: np.ndarray, target: np.ndarray) -> float:
    """Sum over PM ranks of the 1-Wasserstein distance of the rate distributions.

    Each row (one network's PM rates in one decision) is sorted descending; column k is the
    rate of the k-th most active PM neuron.
    """
    ref = -np.sort(-np.asarray(reference), axis=1)
    tgt = -np.sort(-np.asarray(target), axis=1)
    if ref.shape[1] != tgt.shape[1] or not len(ref) or not len(tgt):
        raise ValueError(f"rate arrays {ref.shape} and {tgt.shape} cannot be compared")
    return float(sum(wasserstein_distance(ref[:, k], tgt[:, k]) for k in range(ref.shape[1])))


@dataclass
class Sim2RealResult:
    excitatory: float
    inhibitory: float
    distance_before: float
    distance_after: float
    reference_rates: np.ndarray
    before_rates: np.ndarray
    after_rates: np.ndarray
    history: list[dict[str, float]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return {"excitatory_factor": self.excitatory, "inhibitory_factor": self.inhibitory,
                "distance_before": self.distance_before, "distance_after": self.distance_after,
                "mean_pm_rate": {"simulation": float(self.reference_rates.mean()),
                                 "before": float(self.before_rates.mean()),
                                 "after": float(self.after_rates.mean())},
                "evaluations": len(self.history)}


def fit_scales(controller: Any, reference_rates: np.ndarray, target_env: Any,
               config: Sim2RealConfig = Sim2RealConfig(),
               scaler: WeightScaler | None = None,
               recorder: PMRecorder | None = None) -> Sim2RealResult:
    """Fit the excitatory and inhibitory factors on ``target_env`` (learning off)."""
    scaler = scaler or WeightScaler(controller)
    recorder = recorder or PMRecorder(controller)
    cache: dict[tuple[float, float], tuple[float, np.ndarray]] = {}
    history: list[dict[str, float]] = []

    def evaluate(log_e: float, log_i: float) -> float:
        key = (round(log_e, 9), round(log_i, 9))
        if key not in cache:
            scaler.apply(2.0 ** log_e, 2.0 ** log_i)
            rec = run_controller(controller, target_env, config.candidate_decisions, recorder,
                                 learn=False, seed=config.seed)
            d = rate_distance(reference_rates, rec.rates)
            cache[key] = (d, rec.rates)
            history.append({"excitatory": 2.0 ** log_e, "inhibitory": 2.0 ** log_i,
                            "distance": d, "in_target": float(rec.in_target.mean())})
        return cache[key][0]

    lo, hi = math.log2(config.min_factor), math.log2(config.max_factor)
    best = (0.0, 0.0)
    before = evaluate(*best)
    before_rates = cache[(0.0, 0.0)][1]
    span = config.initial_log2_span
    half = config.grid_points // 2
    for _ in range(config.rounds):
        step = span / half
        grid = [(min(hi, max(lo, best[0] + i * step)), min(hi, max(lo, best[1] + j * step)))
                for i in range(-half, half + 1) for j in range(-half, half + 1)]
        scores = [(evaluate(*g), g) for g in grid]
        best = min(scores + [(evaluate(*best), best)], key=lambda s: s[0])[1]
        span *= config.shrink
    scaler.apply(2.0 ** best[0], 2.0 ** best[1])
    d_best, rates_best = cache[(round(best[0], 9), round(best[1], 9))]
    return Sim2RealResult(excitatory=2.0 ** best[0], inhibitory=2.0 ** best[1],
                          distance_before=before, distance_after=d_best,
                          reference_rates=reference_rates, before_rates=before_rates,
                          after_rates=rates_best, history=history)


def hist_edges(result: Sim2RealResult, bins: int) -> np.ndarray:
    """Common bin edges of the three histograms: 0 to the largest rate seen (at most 1)."""
    top = max(float(r.max()) if r.size else 0.0
              for r in (result.reference_rates, result.before_rates, result.after_rates))
    top = min(1.0, top * HIST_HEADROOM) if top > 0 else 1.0
    return np.linspace(0.0, top, bins + 1)


def histograms(result: Sim2RealResult, bins: int) -> dict[str, Any]:
    """Histogram counts (rates in spikes/step) of simulation, before and after."""
    edges = hist_edges(result, bins)
    out: dict[str, Any] = {"bin_edges": edges.tolist()}
    for name, rates in (("simulation", result.reference_rates), ("before", result.before_rates),
                        ("after", result.after_rates)):
        out[name] = np.histogram(np.clip(rates.ravel(), 0, edges[-1]), bins=edges)[0].tolist()
    return out


def plot_histograms(result: Sim2RealResult, bins: int) -> bytes:
    """PNG of the PM firing-rate histograms: simulation vs target before / after."""
    edges = hist_edges(result, bins)
    fig = Figure(figsize=HIST_FIGURE_IN)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, (name, rates) in zip(axes, (("before", result.before_rates),
                                        ("after", result.after_rates))):
        ax.hist(np.clip(result.reference_rates.ravel(), 0, edges[-1]), bins=edges,
                density=True, alpha=0.5, label="simulation")
        ax.hist(np.clip(rates.ravel(), 0, edges[-1]), bins=edges, density=True, histtype="step",
                linewidth=2, label=f"target, {name}")
        ax.set_xlabel("PM firing rate (spikes / network step)")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("density")
    axes[0].set_title(f"before: distance {result.distance_before:.3f}", fontsize=9)
    axes[1].set_title(f"after: exc x{result.excitatory:.2f}, inh x{result.inhibitory:.2f}, "
                      f"distance {result.distance_after:.3f}", fontsize=9)
    fig.tight_layout()
    return png_bytes(fig)


def run_calibration(controller: Any, sim_env: Any, target_env: Any, run_dir: str,
                    config: Sim2RealConfig = Sim2RealConfig()) -> Sim2RealResult:
    """Record the reference in simulation, fit the factors on the target plant, apply them,
    write ``sim2real.json`` and ``pm_rates_hist.png`` to ``run_dir``."""
    scaler = WeightScaler(controller)
    recorder = PMRecorder(controller)
    # Everything but the two factors is restored afterwards (visit counts, rule traces, RNG
    # positions, the learning switch), so the calibration leaves only the factors behind.
    snapshot = controller.state_dict()
    kind = CONTROLLERS.get(controller.name)
    learning = kind.is_learning(controller)
    try:
        ref = run_controller(controller, sim_env, config.reference_decisions, recorder,
                             learn=False, seed=config.seed)
        result = fit_scales(controller, ref.rates, target_env, config, scaler, recorder)
    finally:
        kind.set_learning(controller, learning)
        controller.load_state_dict(snapshot)
    scaler.apply(result.excitatory, result.inhibitory)
    out = Path(run_dir)
    atomic_write_json(out / RESULT_FILE, {
        **result.summary(), "config": dataclasses.asdict(config),
        "projections": scaler.counts, "reference_in_target": float(ref.in_target.mean()),
        "histograms": histograms(result, config.hist_bins), "history": result.history})
    atomic_write_bytes(out / HIST_FILE, plot_histograms(result, config.hist_bins))
    return result


def control(controller: Any, env: Any, steps: int, seed: int | None = None) -> RunRecord:
    """Control ``env`` for ``steps`` with online learning (R-STDP) continuing."""
    return run_controller(controller, env, steps, None, learn=True, seed=seed)


def control_summary(rec: RunRecord, control_period_s: float) -> dict[str, Any]:
    """Figures of a control run: time in target and mean error over its last half, the first
    time the ball was in the target."""
    half = len(rec.in_target) // 2
    hits = np.flatnonzero(rec.in_target)
    return {"steps": int(len(rec.in_target)),
            "in_target_last_half": float(rec.in_target[half:].mean()),
            "mean_error_last_half_mm": float(rec.error_m[half:].mean() * 1e3),
            "first_in_target_s": (float((hits[0] + 1) * control_period_s) if hits.size
                                  else None),
            "reward_mean": float(rec.reward.mean()), "episodes": rec.episodes}
