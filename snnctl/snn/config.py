"""Configuration of the BDM-SNN and its R-STDP rules: one frozen dataclass, simple field types.

Units: time in network steps (``dt_steps`` each), currents and weights in threshold units
(a weight w adds ``w`` per pre-synaptic spike to the post-synaptic current of the next step;
the membrane gains ``current * gain`` per step, see :mod:`snnctl.snn.lif`). A Hydra layer maps
``controller.<field>=...`` onto these fields; nothing here knows about Hydra.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Any

from snnctl.snn.backends import registered
from snnctl.snn.lif import LIFParams

RULES = ("snnctl", "braincog")
READOUTS = ("first_spike", "count")
BASELINES = ("state", "none", "td")
STATE_SPACES = (9, 10)
DTYPES = ("float32", "float64")


MAX_DECISION_STEPS = 1000
"""Longest decision accepted (``max_steps``, ``count_window_steps``, ``feedback_steps``),
network steps: a recorded decision's spike raster is allocated up front for that many steps
(the default decision is bounded by 40)."""


@dataclass(frozen=True)
class BDMSNNConfig:
    """Every constant of the BDM-SNN controller (network, readout, exploration, learning)."""

    # --- encoding --------------------------------------------------------------------------
    state_space: int = 9
    """Per-axis states: 9 (the paper's) or 10 (target region split by direction). Overrides
    the ``state_space`` of the controller's DecisionParams."""
    input_current: float = 2.0
    """Current into the DLPFC neuron of the current state, every step (one-hot encoding)."""
    # --- neuron (one LIF type for every population) ------------------------------------------
    threshold: float = 1.0
    """Spike threshold (a neuron spikes when v > threshold)."""
    v_reset: float = 0.0
    """Membrane after a spike."""
    v_rest: float = 0.0
    """Resting potential."""
    v_floor: float = 0.0
    """Membrane floor (-inf: none, as in the reference); 0 stops a tonically inhibited neuron
    from drifting far below rest, so that release acts within one step."""
    leak_rate_per_step: float = 0.05
    """1/tau_m (tau_m = 20 steps, the R-SNN's); 0 gives the reference's integrate-and-fire."""
    dt_steps: float = 1.0
    """Integration step (network steps)."""
    # --- tonic drive (bias currents) ----------------------------------------------------------
    gpi_bias: float = 2.5
    """Bias current of GPi (the output nucleus is tonically active and holds Th silent)."""
    gpe_bias: float = 1.5
    """Bias current of GPe (tonically active)."""
    # --- projection weights (magnitudes; the sign is in the table of bdm.py) -----------------
    w_d1_init: float = 0.35
    """Initial DLPFC->StrD1 weight (plastic)."""
    w_d2_init: float = 0.1
    """Initial DLPFC->StrD2 weight (plastic)."""
    w_min: float = 0.1
    """Lower bound of the plastic weights (> 0 keeps every action reachable)."""
    w_max: float = 0.6
    """Upper bound of the DLPFC->StrD1 weights (a StrD1 neuron at w_max fires on its 2nd
    input)."""
    w_d2_max: float = 0.2
    """Upper bound of the DLPFC->StrD2 weights (below w_max: NoGo shapes timing and ties but
    cannot silence a state for good)."""
    w_d1_lateral: float = 2.0
    """StrD1 (s,a) -| StrD1 (s,a'): lateral inhibition within a state (winner takes all)."""
    w_dlpfc_stn: float = 1.5
    """DLPFC -> STN, all to all."""
    w_d1_gpi: float = 2.0
    """StrD1 (s,a) -| GPi a (direct pathway, Go)."""
    w_d2_gpe: float = 2.0
    """StrD2 (s,a) -| GPe a (indirect pathway, NoGo)."""
    w_gpe_gpi: float = 1.0
    """GPe a -| GPi a."""
    w_stn_gpi: float = 0.5
    """STN -> GPi, all to all."""
    w_stn_gpe: float = 0.25
    """STN -> GPe, all to all."""
    w_gpe_stn: float = 0.2
    """GPe -| STN, all to all."""
    w_gpi_th: float = 2.0
    """GPi a -| Th a."""
    w_dlpfc_th: float = 1.2
    """DLPFC -> Th, all to all (Th fires on the first step GPi releases it)."""
    w_th_pm: float = 2.0
    """Th a -> PM a."""
    w_pm_pm: float = 5.0
    """PM a -| PM a' (lateral inhibition)."""
    w_pm_str: float = 2.0
    """PM a -> StrD1 / StrD2 (s, a) of every state: efference copy of the chosen action, so
    that the striatal neurons of the chosen action fire after pre-synaptic DLPFC spikes and
    carry the eligibility (credit assignment)."""
    feedback_steps: int = 1
    """Network steps run after the first PM spike so that the efference copy reaches the
    striatum; they belong to the decision (first-spike readout)."""
    # --- readout ------------------------------------------------------------------------------
    readout: str = "first_spike"
    """"first_spike": the action of the first PM spike (ties at random, seeded); "count": the
    PM neuron with most spikes over ``count_window_steps`` (ties at random)."""
    max_steps: int = 40
    """Bound of a first-spike decision; a network silent that long takes a random action
    (seeded, counted in ``silent_decisions``)."""
    count_window_steps: int = 12
    """Window of the spike-count readout."""
    # --- exploration --------------------------------------------------------------------------
    explore_std: float = 0.3
    """Std of the Gaussian noise current into StrD1, per step, on a state never visited."""
    explore_half_visits: float = 20.0
    """Noise std = explore_std / sqrt(1 + visits/explore_half_visits), visits counted per
    network and state: exploration decays as the network learns each state."""
    # --- learning: common -------------------------------------------------------------------
    rule: str = "snnctl"
    """"snnctl" (STDP +/-, eligibility across decisions, dopamine with decay) or "braincog"
    (the reference's rule, fixed where it gives NaN)."""
    learn: bool = True
    """False: weights stay fixed (evaluation)."""
    # --- learning: snnctl rule --------------------------------------------------------------
    a_plus: float = 0.925
    """STDP potentiation amplitude A+ (pre before post)."""
    a_minus: float = 0.1
    """STDP depression amplitude A- (post before pre)."""
    tau_plus_steps: float = 10.0
    """Time constant of the pre-synaptic STDP trace."""
    tau_minus_steps: float = 10.0
    """Time constant of the post-synaptic STDP trace."""
    tau_elig_steps: float = 3.0
    """Eligibility time constant (network steps; carries across decisions)."""
    tau_dopamine_decisions: float = 0.5
    """Dopamine decay time constant, in decisions (d <- d*exp(-1/tau) + release)."""
    learning_rate: float = 0.02
    """eta in dw = eta * d * c (D1 sign +, D2 sign -)."""
    baseline: str = "td"
    """Dopamine release: "state": reward - a running reward average per network and state (a
    one-step reward-prediction error); "td": the temporal-difference error of a per-state
    critic, (1 - td_discount) * reward + td_discount * V(s') - V(s), so that reaching a state
    from which more reward follows is itself rewarding (delivered when s' is known: at the
    next decision, or at once with V(s') = 0 when the episode terminates); "none": release =
    reward."""
    baseline_rate: float = 0.05
    """Update rate of the per-state reward average ("state") or of the critic V ("td":
    V(s) <- V(s) + rate * TD error)."""
    td_discount: float = 0.9
    """"td": discount gamma per decision of the critic (V is in reward units: the
    (1 - gamma)-weighted discounted sum of future rewards)."""
    # --- learning: braincog rule -------------------------------------------------------------
    braincog_trace_decay: float = 0.99
    """Reference: pre-synaptic trace x <- 0.99*x + pre, per step."""
    braincog_elig_decay: float = 0.8
    """Reference: eligibility e <- 0.8*e + outer(x, post), per step."""
    braincog_std_eps: float = 1e-8
    """Fix of the reference: a row whose update has std below this is left unchanged (the
    reference divides by it and gives NaN)."""
    # --- numerics -----------------------------------------------------------------------------
    dtype: str = "float32"
    """Tensor dtype of the network: "float32" or "float64"."""
    backend: str = "auto"
    """How the network runs (:mod:`snnctl.snn.backends`): "auto" (numba where it can run,
    else the reference, said in the log), "reference" (the step-by-step definition in torch:
    any device and dtype) or "numba" (compiled, CPU, float32). Every backend gives the same
    decisions."""
    fast_path: bool | None = None
    """Deprecated (before the backends): False meant the reference; mapped to ``backend``
    with a warning, then cleared."""
    compiled: bool | None = None
    """Deprecated (the ctypes C kernel): mapped to ``backend`` with a warning, then cleared."""

    def __post_init__(self) -> None:
        choices = {"rule": RULES, "readout": READOUTS, "baseline": BASELINES,
                   "dtype": DTYPES, "state_space": STATE_SPACES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} is not allowed; "
                                 f"allowed: {allowed}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.type in ("float", float):
                if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v):
                    raise ValueError(f"{f.name}={v!r} must be a number")
                if f.name != "v_floor" and not math.isfinite(v):
                    raise ValueError(f"{f.name}={v!r} must be finite")
        non_negative = [f.name for f in dataclasses.fields(self)
                        if f.type in ("float", float) and f.name.startswith(("w_", "a_"))]
        non_negative += ["explore_std", "learning_rate", "leak_rate_per_step",
                         "input_current", "gpi_bias", "gpe_bias", "tau_dopamine_decisions"]
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 0")
        positive = ["tau_plus_steps", "tau_minus_steps", "tau_elig_steps", "dt_steps",
                    "explore_half_visits", "threshold"]
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be > 0")
        for name, low in (("max_steps", 1), ("count_window_steps", 1), ("feedback_steps", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) \
                    or not low <= v <= MAX_DECISION_STEPS:
                raise ValueError(f"{name}={v!r} must be an integer in [{low}, "
                                 f"{MAX_DECISION_STEPS}]")
        if not 0 <= self.w_min <= min(self.w_d1_init, self.w_d2_init):
            raise ValueError(f"need 0 <= w_min <= w_d1_init, w_d2_init; got w_min={self.w_min!r}")
        if self.w_d1_init > self.w_max:
            raise ValueError(f"w_d1_init={self.w_d1_init!r} must be <= w_max={self.w_max!r}")
        if not self.w_min <= self.w_d2_init <= self.w_d2_max:
            raise ValueError(f"w_d2_init={self.w_d2_init!r} must be in [w_min, w_d2_max]="
                             f"[{self.w_min!r}, {self.w_d2_max!r}]")
        for name in ("baseline_rate", "td_discount", "braincog_trace_decay",
                     "braincog_elig_decay"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name}={getattr(self, name)!r} must be in [0, 1]")
        if not isinstance(self.learn, bool):
            raise ValueError(f"learn={self.learn!r} must be a bool")
        self._map_deprecated()
        if self.backend not in registered():
            raise ValueError(f"backend={self.backend!r} is not registered; registered: "
                             f"{registered()}")
        self.lif_params()  # validates the neuron fields

    def _map_deprecated(self) -> None:
        """``fast_path`` / ``compiled`` of an old config or checkpoint, mapped to ``backend``
        (fast_path=False: "reference", otherwise "auto")."""
        fast, comp = self.fast_path, self.compiled
        if fast is None and comp is None:
            return
        for name, v in (("fast_path", fast), ("compiled", comp)):
            if v is not None and not isinstance(v, bool):
                raise ValueError(f"{name}={v!r} must be a bool (deprecated: use backend=)")
        if self.backend == "auto":
            mapped = "reference" if fast is False else "auto"
            object.__setattr__(self, "backend", mapped)
        warnings.warn(f"BDMSNNConfig fast_path={fast!r} / compiled={comp!r} are deprecated; "
                      f"mapped to backend={self.backend!r}", DeprecationWarning, stacklevel=4)
        object.__setattr__(self, "fast_path", None)
        object.__setattr__(self, "compiled", None)

    def lif_params(self) -> LIFParams:
        """The neuron constants as :class:`~snnctl.snn.lif.LIFParams`."""
        return LIFParams(threshold=self.threshold, v_reset=self.v_reset, v_rest=self.v_rest,
                         v_floor=self.v_floor, leak_rate_per_step=self.leak_rate_per_step,
                         dt_steps=self.dt_steps)

    def replace(self, **changes: Any) -> BDMSNNConfig:
        """A validated copy with ``changes``."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
