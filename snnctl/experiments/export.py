"""Export a trained BDM-SNN controller to NIR (the Neuromorphic Intermediate Representation).

``snnctl-export RUN --out controller.nir`` (or :func:`to_nir` on a controller) writes one NIR
graph (the ``nir`` package, HDF5) holding both axes' networks with their learned weights,
for other simulators (snnTorch, Norse, Lava, Rockpool, Sinabs, ...) and neuromorphic chips.

The graph (``A`` axes, ``N`` neurons per axis network, ``ns`` states, ``na`` actions)::

    input (A*ns) -> encoding (Affine) -> bdm (LIF, A*N) -> readout (Linear) -> output (A*na)
                                          ^          |
                                          +-synapses-+   (Linear, the recurrent edge)

* ``input``: the task's state encoding, one-hot per axis (axis x's ns states, then axis y's),
  held for every step of a decision.
* ``encoding``: Affine; its weight puts ``input_current`` into the DLPFC neuron of each
  axis' state, its bias is every neuron's tonic bias current (GPe, GPi).
* ``bdm``: every neuron of both axes as one LIF layer, axis by axis, population by population
  in network order (metadata ``populations``: each population's ``[start, stop)`` within an
  axis; axis ``k`` adds ``k * N``).
* ``synapses``: Linear ``[post, pre]``, block-diagonal by axis: every projection of the table
  in :mod:`snnctl.snn.bdm` with its sign, the learned DLPFC -> StrD1 / StrD2 weights included
  (metadata ``projections``: which block is which). It is the graph's only recurrent edge and
  carries the one-step synaptic delay: a spike of step t is its targets' current on step t + 1,
  which is how discrete-time readers run a recurrent edge (snnTorch's ``RLeaky``, Rockpool,
  Xylo-style input / recurrent / output weights).
* ``readout``: Linear selecting each axis' PM neurons, read on the step they spike.

Time: one network step is ``dt_s`` (:data:`NETWORK_STEP_S`) of the graph's time constants.
By default (``integration="exact"``) the LIF node is the continuous-time neuron whose exact
solution over a step with the input held is snnctl's step (``tau = dt_s /
leak_rate_per_step``, ``r = tau / dt_s``): a reader that integrates exactly reproduces
snnctl's membranes, a forward-Euler one approximates them. ``integration="euler"`` writes the
time constant for which a forward-Euler step at ``dt_s`` is snnctl's step instead (for
readers such as snnTorch and Norse); :func:`lif_node` gives both.

What NIR cannot express is in the graph's metadata ``not_expressed``: each entry with the
value, what snnctl does, and how a reader should treat it (membrane floor, integration,
exploration noise, first-spike readout and its tie-break, the silent fallback, decisions that
start from rest, plasticity, the observation -> state encoder and the action -> tilt decoder).
The README section "Running the controller elsewhere" says which parts are exact.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Union

import nir
import numpy as np

from snnctl import __version__
from snnctl.common.io import atomic_write_bytes, check_output_file
from snnctl.controllers.bdm_snn import RUN_ONLY_FIELDS
from snnctl.physics import decision as dp
from snnctl.runs.checkpoint import checkpoint_path
from snnctl.runs.session import load_trained as load_run
from snnctl.snn.structure import POPULATIONS, PROJECTIONS

PathLike = Union[str, "os.PathLike[str]"]

NETWORK_STEP_S = 1e-4
"""Duration (s) of one network step in the exported time constants (0.1 ms: a decision of
``max_steps`` = 40 steps then takes at most 4 ms of the 20 ms control period; also the step
that snnTorch's NIR import assumes)."""
EXPORT_FORMAT = "snnctl-bdm-snn"
"""The metadata ``format`` that marks a NIR graph written by this module."""
EXPORT_FORMAT_VERSION = 1
"""Version of the layout and metadata described in this module."""
EXACT, EULER = "exact", "euler"
INTEGRATIONS = (EXACT, EULER)
"""How the exported time constants are meant to be integrated at ``dt_s``: ``exact`` (the
default: the continuous-time neuron whose exact solution over a step with the input held is
snnctl's step; an exactly integrating reader reproduces snnctl) or ``euler`` (the time
constant for which a forward-Euler step at ``dt_s`` is snnctl's step: for readers such as
snnTorch and Norse, which integrate so)."""
AXIS_NAMES = ("x", "y")
"""Names of a plate task's networks, in network-row order."""

INPUT_NODE, ENCODING_NODE, NETWORK_NODE = "input", "encoding", "bdm"
SYNAPSE_NODE, READOUT_NODE, OUTPUT_NODE = "synapses", "readout", "output"
EDGES: tuple[tuple[str, str], ...] = (
    (INPUT_NODE, ENCODING_NODE), (ENCODING_NODE, NETWORK_NODE),
    (NETWORK_NODE, SYNAPSE_NODE), (SYNAPSE_NODE, NETWORK_NODE),
    (NETWORK_NODE, READOUT_NODE), (READOUT_NODE, OUTPUT_NODE),
)
"""The graph's edges (see the module docstring)."""

REGION_NAMES = ("far-", "near-", "target", "near+", "far+")
"""Names of the region codes of :mod:`snnctl.physics.decision` (FAR_NEG .. FAR_POS)."""
M_TO_MM = 1e3


# --- loading a trained controller ---------------------------------------------------------------
def load_trained(path: PathLike):  # -> BDMSNNController
    """The trained BDM-SNN controller of a run folder (or its ``checkpoint.pt``), weights and
    all, read without running code from the file (:func:`snnctl.runs.checkpoint.read_checkpoint`).

    A folder without a checkpoint, a file that is not an snnctl checkpoint, a run of another
    controller or a state that does not fit is a :class:`~snnctl.common.io.CheckpointError` (a
    ``ValueError``) naming the file.
    """
    return _read_trained(path)[0]


def _read_trained(path: PathLike):  # -> Tuple[BDMSNNController, Checkpoint]
    """:func:`load_trained` and the checkpoint it was read from: the network the checkpoint
    holds on the reference backend (building it compiles nothing; the export runs no
    decision)."""

    return load_run(Path(path), "bdm_snn", backend="reference")


# --- the graph -----------------------------------------------------------------------------------
def axis_weights(net, row: int) -> np.ndarray:
    """(N, N) signed weights ``[pre, post]`` of network row ``row`` of ``net`` (a
    :class:`~snnctl.snn.bdm.BDMSNN`): every fixed projection and the row's plastic weights,
    in the network's dtype."""
    if not 0 <= row < net.batch:
        raise ValueError(f"row={row!r} must be in [0, {net.batch})")
    W = net.fixed_weights().detach().cpu().to(net.dtype).clone()
    for name, proj in net.plastic.items():
        pre, post = net.synapses(name)
        W[pre.cpu(), post.cpu()] += proj.sign * proj.weight[row].detach().cpu()
    return W.numpy()


def lif_node(config, n: int, dt_s: float, integration: str = EXACT):
    """The NIR neuron of ``n`` neurons of ``config`` (a BDMSNNConfig) at ``dt_s`` seconds
    per network step: ``nir.LIF`` (``nir.IF`` without leak) whose time constant makes the
    ``integration`` scheme at ``dt_s`` give snnctl's step (see :data:`INTEGRATIONS`).

    snnctl's step is ``v' = ((v - v_rest) * decay + v_rest) + I * gain``. Exactly integrated
    over ``dt_s`` with ``I`` held, ``tau dv/dt = (v_leak - v) + r I`` gives ``decay =
    exp(-dt_s / tau)``, ``gain = r (1 - decay)``; forward Euler gives ``decay = 1 - dt_s /
    tau``, ``gain = r dt_s / tau``. Both need ``r = gain / (1 - decay)`` (= 1 /
    leak_rate_per_step); ``tau`` is ``-dt_s / ln(decay)`` or ``dt_s / (1 - decay)``.
    """

    if integration not in INTEGRATIONS:
        raise ValueError(f"integration={integration!r} is unknown; allowed: {INTEGRATIONS}")
    lif = config.lif_params()

    def full(x: float) -> np.ndarray:
        return np.full(n, float(x), dtype=np.float64)

    if lif.leak_rate_per_step == 0:       # dv/dt = r I: gain = r dt_s in both schemes
        return nir.IF(r=full(lif.gain / dt_s), v_threshold=full(lif.threshold),
                      v_reset=full(lif.v_reset))
    decay, gain = lif.decay, lif.gain
    tau_s = (-dt_s / math.log(decay)) if integration == EXACT else dt_s / (1.0 - decay)
    return nir.LIF(tau=full(tau_s), r=full(gain / (1.0 - decay)), v_leak=full(lif.v_rest),
                   v_threshold=full(lif.threshold), v_reset=full(lif.v_reset))


def to_nir(controller, plate: int = 0, run: Mapping[str, Any] | None = None,
           dt_s: float = NETWORK_STEP_S, integration: str = EXACT):  # -> nir.NIRGraph
    """The NIR graph of one plate's networks of a BDM-SNN controller (the layout of the
    module docstring), with the metadata a reader needs.

    Args:
        controller: a :class:`~snnctl.controllers.bdm_snn.BDMSNNController` (trained or not).
        plate: which plate's networks (rows ``plate * A .. plate * A + A - 1``).
        run: what to record about where the controller comes from (e.g. the run folder and
            its steps); plain values (str, int, float, bool).
        dt_s: seconds per network step in the exported time constants (> 0).
        integration: the reader's integration scheme the time constants are for
            (:data:`INTEGRATIONS`).
    """

    if isinstance(dt_s, bool) or not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s)
                                      and dt_s > 0):
        raise ValueError(f"dt_s={dt_s!r} must be a finite number of seconds > 0")
    net = controller.network
    A = int(controller.n_networks)
    if not isinstance(plate, (int, np.integer)) or not 0 <= plate < controller.n_plates:
        raise ValueError(f"plate={plate!r} must be in [0, {controller.n_plates})")
    ns, na, N = net.ns, net.na, net.n_neurons
    c = net.config
    np_dtype = np.dtype(c.dtype)
    syn = np.zeros((A * N, A * N), dtype=np_dtype)                  # [post, pre]
    enc = np.zeros((A * N, A * ns), dtype=np_dtype)
    bias = np.zeros(A * N, dtype=np_dtype)
    read = np.zeros((A * na, A * N), dtype=np_dtype)
    dl, pm = net.slices["DLPFC"], net.slices["PM"]
    axis_bias = net.bias.detach().cpu().numpy().astype(np_dtype)
    for k in range(A):
        o = k * N
        syn[o:o + N, o:o + N] = axis_weights(net, plate * A + k).T
        enc[o + dl.start + np.arange(ns), k * ns + np.arange(ns)] = c.input_current
        bias[o:o + N] = axis_bias
        read[k * na + np.arange(na), o + pm.start + np.arange(na)] = 1
    nodes = {
        INPUT_NODE: nir.Input(input_type={"input": np.array([A * ns])}),
        ENCODING_NODE: nir.Affine(weight=enc, bias=bias),
        NETWORK_NODE: lif_node(c, A * N, dt_s, integration),
        SYNAPSE_NODE: nir.Linear(weight=syn),
        READOUT_NODE: nir.Linear(weight=read),
        OUTPUT_NODE: nir.Output(output_type={"output": np.array([A * na])}),
    }
    meta = metadata(controller, plate, dt_s, integration, run or {})
    return nir.NIRGraph(nodes=nodes, edges=[tuple(e) for e in EDGES], metadata=meta)


# --- metadata ----------------------------------------------------------------------------------
def state_labels(decision: dp.DecisionParams) -> list[str]:
    """A short description of each discrete state of a decision problem."""
    n = decision.n_states
    if decision.encoder == "sliding":
        edges = [0.0, *decision.sliding_edges_m, math.inf]
        nb = len(edges) - 1
        out = []
        for s in range(n):
            b, sign = s % nb, ("<" if s < nb else ">=")
            lo, hi = edges[b] * M_TO_MM, edges[b + 1] * M_TO_MM
            span = (f"{'[' if b == 0 else '('}{lo:g}, {hi:g}{')' if hi == math.inf else ']'}"
                    f" mm")
            out.append(f"sigma {sign} 0, |sigma| in {span}")
        return out
    region = dp.state_region(np.arange(n), decision)
    out = []
    for s in range(n):
        r = int(region[s])
        offset = s - int(np.flatnonzero(region == r)[0])
        if r != dp.TARGET:
            out.append(f"{REGION_NAMES[r]}/{('toward', 'away')[offset]}")
        elif np.count_nonzero(region == r) == 1:
            out.append(REGION_NAMES[r])
        else:
            out.append(f"{REGION_NAMES[r]}/{('moving-', 'moving+')[offset]}")
    return out


def action_labels(decision: dp.DecisionParams) -> list[str]:
    """A short description of each action of a decision problem."""
    if decision.decoder == "levels":
        return [f"tilt {t:g} rad" for t in decision.tilt_levels_rad]
    if decision.decoder == "proportional":
        gains = decision.tilt_gains_rad_m
        return ([f"tilt toward - by min({g:g} rad/m |sigma|, {decision.tilt_limit_rad:g} rad)"
                 for g in gains[::-1]]
                + [f"tilt toward + by min({g:g} rad/m |sigma|, {decision.tilt_limit_rad:g} rad)"
                   for g in gains])
    return ["tilt toward -", "tilt toward +"]


def _plain(value: Any) -> Any:
    """A config value as something ``nir.write`` stores (None: left out by the caller)."""
    if isinstance(value, (tuple, list)):
        return np.asarray(value, dtype=np.float64)
    return value


def _fields(obj: Any) -> dict[str, Any]:
    """A dataclass' fields as storable values (None fields left out)."""
    return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)
            if getattr(obj, f.name) is not None}


def _indexed(labels: Sequence[str]) -> dict[str, str]:
    return {str(i): str(v) for i, v in enumerate(labels)}


def metadata(controller, plate: int, dt_s: float, integration: str,
             run: Mapping[str, Any]) -> dict[str, Any]:
    """The graph's metadata (see :func:`to_nir`): nested dicts of strings, numbers and arrays
    (what ``nir.write`` stores and ``nir.read`` gives back)."""
    net, decision = controller.network, controller.decision
    c = net.config
    ns, na, N = net.ns, net.na, net.n_neurons
    A = int(controller.n_networks)
    axes = AXIS_NAMES[:A] if A <= len(AXIS_NAMES) else tuple(str(k) for k in range(A))
    states = np.arange(ns).repeat(na)
    actions = np.tile(np.arange(na), ns)
    if decision.needs_sigma:      # the tilt follows the continuous sigma: the signed gains
        tilt = np.broadcast_to(dp.action_gains_rad_m(decision), (ns, na)).copy()
        tilt_key = "tilt_gain_rad_m"
    else:
        tilt = dp.decode_action(actions, states, decision).reshape(ns, na)
        tilt_key = "tilt_rad"
    rows = plate * A + np.arange(A)
    visits = net.visits.detach().cpu().numpy()[rows]
    horizon = net.horizon
    run_meta = {str(k): v for k, v in run.items() if v is not None}
    return {
        "format": EXPORT_FORMAT,
        "format_version": EXPORT_FORMAT_VERSION,
        "snnctl_version": __version__,
        "nir_version": str(nir.version),
        "run": run_meta,
        "plate": int(plate),
        "seed": int(controller.seed),
        "dt_s": float(dt_s),
        "layout": {
            "axes": ",".join(axes),
            "neurons_per_axis": N,
            "states": ns,
            "actions": na,
            "input": f"one-hot state of each axis: index k*{ns} + s is axis k in state s, "
                     f"held for every step of a decision",
            "output": f"PM spikes of each axis: index k*{na} + a is axis k's action a",
            "neuron_index": f"axis k's neuron i (population ranges below) is k*{N} + i",
            "weights": "synapses.weight[post, pre]: the signed weight a spike of pre on step "
                       "t adds to the current of post on step t + 1",
        },
        "populations": {p.name: np.array([net.slices[p.name].start, net.slices[p.name].stop])
                        for p in POPULATIONS},
        "projections": {s.name: {"source": s.source, "target": s.target, "pattern": s.pattern,
                                 "sign": int(s.sign), "plastic": bool(s.plastic),
                                 "weight_field": s.weight_field} for s in PROJECTIONS},
        "task": {
            "name": controller.task.name,
            "states": _indexed(state_labels(decision)),
            "actions": _indexed(action_labels(decision)),
            tilt_key: tilt,
            "max_tilt_rad": float(controller.plant.max_tilt_rad),
            "decision": _fields(decision),
        },
        "readout": {
            "kind": c.readout, "max_steps": c.max_steps, "feedback_steps": c.feedback_steps,
            "count_window_steps": c.count_window_steps, "horizon_steps": horizon,
        },
        "config": {k: v for k, v in _fields(c).items() if k not in RUN_ONLY_FIELDS},
        "not_expressed": not_expressed(c, integration, horizon, visits)
        | reflex_not_expressed(decision),
    }


def reflex_not_expressed(decision: dp.DecisionParams) -> dict[str, Any]:
    """The task's protective reflex, which overrides the graph's output (``{}``: none)."""
    if not decision.has_reflex:
        return {}
    return {"protective_reflex": {
        "value": {"edge_m": decision.reflex_edge_m, "decel_m_s2": decision.reflex_decel_m_s2,
                  "tilt_rad": decision.reflex_tilt_rad},
        "snnctl": "while an axis' stopping point p + v|v| / (2 decel_m_s2) lies beyond edge_m "
                  "from the centre, the axis is tilted by tilt_rad toward the centre instead "
                  "of by the network's action (fixed, not learned; not credited)",
        "treat": "apply the same override to the decoded tilt outside the graph"}}


def not_expressed(config: Any, integration: str, horizon: int, visits: np.ndarray
                  ) -> dict[str, Any]:
    """What the exported graph cannot express, per behaviour: what snnctl does and how a
    reader should treat it (the metadata's ``not_expressed``)."""
    c = config
    lif = c.lif_params()
    other = EULER if integration == EXACT else EXACT
    return {
        "membrane_floor": {
            "value": float(lif.v_floor),
            "snnctl": "after each step every membrane is clamped to >= v_floor (-inf: none)",
            "treat": "clamp every membrane to >= value after each step (after the reset; "
                     "in the reader's own membrane units if it rescales them, e.g. "
                     "snnTorch divides the threshold by r dt_s / tau); without the floor "
                     "a tonically inhibited neuron (Th under GPi) drifts below it and is "
                     "released late or never: decisions change",
        },
        "synaptic_delay": {
            "value": 1,
            "snnctl": "a spike of step t reaches its targets on step t + 1, on every "
                      "projection",
            "treat": "run the recurrent edge bdm -> synapses -> bdm on the previous "
                     "step's spikes, as discrete-time readers do (nirtorch, snnTorch's "
                     "RLeaky); a continuous-time reader puts a delay of dt_s on it (the "
                     "graph has no Delay node: nirtorch-based readers would then delay "
                     "twice)",
        },
        "integration": {
            "scheme": integration,
            "decay": float(lif.decay), "gain": float(lif.gain),
            "snnctl": "each step v' = ((v - v_leak) * decay + v_leak) + I * gain (I: the "
                      "step's current, held over the step), then the spike test v' > "
                      "v_threshold and the reset",
            "treat": f"the bdm node's tau is the one for which {integration} integration "
                     f"at dt_s gives exactly this step ({EXACT}: decay = exp(-dt_s/tau), "
                     f"gain = r (1 - decay); {EULER}: decay = 1 - dt_s/tau, gain = r dt_s /"
                     f" tau); a reader integrating by {other} approximates it (export "
                     f"again with --integration {other}), or use decay and gain directly",
        },
        "current_precision": {
            "dtype": c.dtype,
            "snnctl": "a neuron's current (bias + input + synaptic sum) is summed in "
                      "float64 and rounded once to dtype",
            "treat": "a float32 sum may differ in the last bit: only a membrane within "
                     "rounding of the threshold can spike differently",
        },
        "decision_start": {
            "snnctl": "each decision starts from rest: every membrane 0, no spike in "
                      "flight; the input is held for every step of the decision",
            "treat": "reset the network state before each decision",
        },
        "first_spike_readout": {
            "snnctl": "the action is the PM neuron of the first step with any PM spike; "
                      f"then feedback_steps={c.feedback_steps} more steps run (they only "
                      f"matter for learning); readout={c.readout!r}",
            "treat": "run the graph from rest with the state's input and take the output "
                     "index of the first step with a spike (count readout: the most "
                     "spikes over count_window_steps)",
        },
        "tie_break": {
            "snnctl": "several PM neurons spiking on the first step: the candidate with "
                      "the largest value of the network's seeded tie-break stream (a "
                      "fixed table of normals, not in the graph); with the noise off a "
                      "tie happens where a state's actions have equal weights",
            "treat": "choose among the tied actions yourself (e.g. uniformly at random)",
        },
        "silent_fallback": {
            "value": int(horizon),
            "snnctl": "no PM spike within max_steps: a random action (seeded)",
            "treat": "stop after horizon_steps and choose an action at random",
        },
        "exploration_noise": {
            "explore_std": float(c.explore_std),
            "explore_half_visits": float(c.explore_half_visits),
            "visits": visits,
            "snnctl": "while learning, a Gaussian current of std explore_std / sqrt(1 + "
                      "visits[s] / explore_half_visits) into each StrD1 (s, a) neuron of "
                      "the current state s, every step (visits: per axis and state)",
            "treat": "leave it out to run the learned policy (evaluation: noise off, as "
                     "exported); add it as an input current to keep exploring",
        },
        "plasticity": {
            "rule": c.rule,
            "snnctl": "R-STDP changes the DLPFC -> StrD1 / StrD2 weights after each "
                      "decision from the reward",
            "treat": "the exported weights are fixed: the graph runs the policy as "
                     "learned, it does not learn",
        },
        "state_encoder": {
            "snnctl": "the task turns each axis' error e = position - target and velocity "
                      "v (predicted over the command delay when task.decision."
                      "predict_delay) into a state: task.decision holds its thresholds "
                      "(snnctl.physics.decision.discretise)",
            "treat": "compute the state outside the graph and feed its one-hot vector",
        },
        "action_decoder": {
            "snnctl": "the action a in state s tilts the axis by task.tilt_rad[s, a], as a "
                      "fraction of max_tilt_rad; held for task.decision.hold_steps control "
                      "steps (decoder proportional: by the sign of task.tilt_gain_rad_m[s, a] "
                      "times min(|gain| |sigma|, tilt_limit_rad), sigma = e + "
                      "sliding_lambda_s v of every control step)",
            "treat": "map the output index to the tilt outside the graph",
        },
    }


# --- writing -----------------------------------------------------------------------------------
def write_nir(graph, out: PathLike, force: bool = False) -> Path:
    """Write ``graph`` to ``out`` atomically (``nir.write``); an existing regular file is only
    replaced with ``force``, and nothing else ever (:func:`snnctl.common.io.
    check_output_file`). A path that cannot be written is a ``ValueError`` naming it."""
    p = check_output_file(out, force)
    buf = io.BytesIO()
    nir.write(buf, graph)
    try:
        return atomic_write_bytes(p, buf.getvalue())
    except OSError as exc:
        raise ValueError(f"output {p} cannot be written: {exc.strerror or exc}") from None


def export_run(run: PathLike, out: PathLike, force: bool = False, plate: int = 0,
               integration: str = EXACT, dt_s: float = NETWORK_STEP_S) -> Path:
    """Export the trained BDM-SNN of run folder (or ``checkpoint.pt``) ``run`` to the NIR file
    ``out`` (:func:`to_nir`, :func:`write_nir`); returns its path. Errors are ``ValueError``
    naming the bad path or value (``out`` is checked before the run is read)."""
    p = check_output_file(out, force)
    ctrl, ck = _read_trained(run)
    info = {"folder": str(Path(run).resolve()), "checkpoint": str(checkpoint_path(Path(run))),
            "step": int(ck.step), "steps": int(ck.spec.steps), "completed": bool(ck.completed),
            "mode": ck.spec.mode}
    graph = to_nir(ctrl, plate=plate, run=info, dt_s=dt_s, integration=integration)
    return write_nir(graph, p, force=force)
