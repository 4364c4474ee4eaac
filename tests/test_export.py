"""Export to NIR: the graph read back with ``nir.read`` holds every weight, bias and
time constant of the trained networks; simulated by another framework it takes snnctl's
decisions.

The independent simulation: snnTorch's neuron modules (its NIR converter
``snntorch.import_nir._nir_to_snntorch_module``, one node at a time) run by nirtorch's graph
interpreter (``nirtorch.nir_to_torch``, the NIR project's executor for torch), which evaluates
the graph's recurrent edge from the previous step's spikes. snnTorch's own ``import_from_nir``
cannot load recurrent graphs yet: it regroups a LIF <-> Linear cycle into a subgraph that
nirtorch 2.x fails to build (snnTorch's RLeaky NIR import is an open issue), so the test maps
the nodes with the same converter and calls nirtorch itself. Norse is not used: its
``torchvision`` requirement pulls a CUDA torch on this CPU-only machine.

Trained networks: ``task=paper`` with 9 and 10 states and ``task=robust`` (the setting of
``+experiment=train_robust``), a few thousand steps each through ``snnctl.runs.session.run``.
"""

from __future__ import annotations

import contextlib
import io
import math
from pathlib import Path

import nir
import nirtorch
import numpy as np
import pytest
import snntorch.utils
import torch
from snntorch.import_nir import _nir_to_snntorch_module

from snnctl import __version__
from snnctl.cli import export as export_cli
from snnctl.cli.schemas import preset
from snnctl.experiments import export
from snnctl.metrics import MetricsParams
from snnctl.physics.decision import DecisionParams
from snnctl.runs import session as runner
from snnctl.snn.bdm import BDMSNN, PROJECTIONS
from snnctl.snn.config import BDMSNNConfig

TRAIN_STEPS = 2500
EPISODE_STEPS = 250
METRICS = MetricsParams(nperseg=128)
NETWORKS = {
    "paper9": (DecisionParams(), BDMSNNConfig()),
    "paper10": (DecisionParams(), BDMSNNConfig(state_space=10)),
    "robust": (preset("task", "robust"), BDMSNNConfig()),
}
"""The trained networks: (task, controller config) by name."""

FirstSpike = tuple[int, frozenset[int]]
"""A decision's first PM spike: (step, the PM neurons that spiked on it); (-1, {}) silent."""
Decisions = dict[tuple[int, int], FirstSpike]
"""By (axis, state)."""


def train(run_dir: Path, task: DecisionParams, config: BDMSNNConfig) -> Path:
    spec = runner.RunSpec(mode="sim", seed=2, steps=TRAIN_STEPS, episode_steps=EPISODE_STEPS,
                          task=task, controller="bdm_snn", controller_config=config,
                          metrics=METRICS, checkpoint_every=0, progress="none", plots=False,
                          tb_every=0, tb_scalar_every=0)
    runner.run(spec, run_dir)
    return run_dir


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("trained")
    return {name: train(root / name, task, config) for name, (task, config) in NETWORKS.items()}


# --- the two simulations ------------------------------------------------------------------------
def reference(ctrl, plate: int = 0, **changes) -> Decisions:
    """First PM spikes of snnctl's ``reference`` backend, noise off, in every state (a copy of
    the controller's networks; ``changes``: config fields changed in the copy)."""
    net = ctrl.network
    config = net.config.replace(backend="reference", **changes)
    copy = BDMSNN(config, net.ns, net.na, batch=net.batch, seeds=net.seeds.tolist())
    copy.load_state_dict(net.state_dict())
    copy.explore = False
    pm = copy.slices["PM"]
    out: Decisions = {}
    A = ctrl.n_networks
    for s in range(net.ns):
        d = copy(torch.full((net.batch,), s), record=True)
        for k in range(A):
            spikes = d.raster[:, plate * A + k, pm]
            steps = torch.nonzero(spikes.any(1)).flatten()
            if d.silent[plate * A + k]:
                out[(k, s)] = (-1, frozenset())
            else:
                t = int(steps[0])
                out[(k, s)] = (t, frozenset(torch.nonzero(spikes[t]).flatten().tolist()))
    return out


def euler_equivalent(config: BDMSNNConfig) -> dict[str, float]:
    """Config changes under which snnctl's exact step equals a forward-Euler step of the
    exported neuron: decay 1 - leak * dt, and every voltage scaled by the ratio of the gains
    (so that the Euler gain dt maps onto snnctl's)."""
    lam, dt = config.leak_rate_per_step, config.dt_steps
    leak = -math.log(1.0 - lam * dt) / dt
    scale = (lam * dt / leak) / dt
    return {"leak_rate_per_step": leak, "threshold": config.threshold * scale,
            "v_reset": config.v_reset * scale, "v_rest": config.v_rest * scale,
            "v_floor": config.v_floor * scale}


def independent(graph: nir.NIRGraph, floor: bool) -> Decisions:
    """First output spikes of the NIR graph simulated by snnTorch + nirtorch in every state,
    from rest, for the readout's horizon; ``floor``: apply the metadata's membrane floor as it
    says (clamp after each step)."""
    meta = graph.metadata
    ns = int(meta["layout"]["states"])
    na = int(meta["layout"]["actions"])
    A = len(str(meta["layout"]["axes"]).split(","))
    horizon = int(meta["readout"]["horizon_steps"])
    node_map = {t: (lambda n: _nir_to_snntorch_module(n, init_hidden=True))
                for t in (nir.Affine, nir.Linear, nir.LIF, nir.IF)}
    with contextlib.redirect_stdout(io.StringIO()):     # snnTorch prints its scalings
        module = nirtorch.nir_to_torch(graph, node_map)
    lif = module.bdm
    value = float(meta["not_expressed"]["membrane_floor"]["value"])
    if floor and value != -math.inf:
        # snnTorch may run the membrane rescaled: its threshold / the node's is the scale.
        scale = float(lif.threshold) / float(graph.nodes["bdm"].v_threshold[0])

        def clamp(mod, inputs, output):
            mod.mem.clamp_(min=value * scale)       # returns None: the spikes stay the output

        lif.register_forward_hook(clamp)
    x = torch.zeros(ns, A * ns)
    for k in range(A):
        x[torch.arange(ns), k * ns + torch.arange(ns)] = 1.0
    snntorch.utils.reset(module)
    state: dict = {}     # a fresh dict: nirtorch's default state is shared between calls
    first: Decisions = {}
    with torch.no_grad():
        for t in range(horizon):
            y, state = module(x, state)
            for k in range(A):
                for s in range(ns):
                    spk = y[s, k * na:(k + 1) * na]
                    if (k, s) not in first and bool(spk.any()):
                        first[(k, s)] = (t, frozenset(torch.nonzero(spk).flatten().tolist()))
    return {(k, s): first.get((k, s), (-1, frozenset())) for k in range(A) for s in range(ns)}


def explain(ours: Decisions, theirs: Decisions, causes: dict[str, Decisions]
            ) -> dict[tuple[int, int], str]:
    """For each (axis, state) where ``theirs`` does not take ``ours``' decision (the same
    first PM neurons), the cause: the name of the first entry of ``causes`` (snnctl's
    reference with that approximation made) that equals ``theirs`` there; "UNEXPLAINED"
    otherwise. States whose first spike is a tie in both are not differences (snnctl breaks
    it by its tie-break stream, a reader by its own: the metadata's ``tie_break``)."""
    out = {}
    for key, mine in ours.items():
        if theirs[key][1] == mine[1]:
            continue
        out[key] = next((name for name, ref in causes.items() if ref[key] == theirs[key]),
                        "UNEXPLAINED")
    return out


def table(ours: Decisions, theirs: Decisions) -> str:
    return "; ".join(f"axis {k} state {s}: snnctl {ours[(k, s)][0]} {sorted(ours[(k, s)][1])}"
                     f" reader {theirs[(k, s)][0]} {sorted(theirs[(k, s)][1])}"
                     for (k, s) in sorted(ours))


# --- the graph's content ------------------------------------------------------------------------
def test_graph_read_back_holds_every_weight_bias_and_time_constant(trained, tmp_path):
    path = export.export_run(trained["paper9"], tmp_path / "controller.nir")
    graph = nir.read(path)
    ctrl = export.load_trained(trained["paper9"])
    net, c = ctrl.network, ctrl.network.config
    ns, na, N = net.ns, net.na, net.n_neurons
    assert set(graph.edges) == set(export.EDGES)
    nodes = graph.nodes
    assert {k: type(v).__name__ for k, v in nodes.items()} == {
        "input": "Input", "encoding": "Affine", "bdm": "LIF", "synapses": "Linear",
        "readout": "Linear", "output": "Output"}
    assert list(nodes["input"].input_type["input"]) == [2 * ns]
    assert list(nodes["output"].output_type["output"]) == [2 * na]
    # Time constants: the exact solution over dt_s of tau dv/dt = (v_leak - v) + r I is
    # snnctl's step (decay, gain).
    lif, dt = nodes["bdm"], graph.metadata["dt_s"]
    p = c.lif_params()
    assert lif.tau.shape == (2 * N,)
    np.testing.assert_allclose(np.exp(-dt / lif.tau), p.decay, rtol=1e-12)
    np.testing.assert_allclose(lif.r * (1 - np.exp(-dt / lif.tau)), p.gain, rtol=1e-12)
    assert np.all(lif.v_leak == c.v_rest) and np.all(lif.v_threshold == c.threshold)
    assert np.all(lif.v_reset == c.v_reset)
    # Input: input_current into DLPFC[s] of each axis; bias: the tonic currents.
    enc = nodes["encoding"]
    expect = np.zeros((2 * N, 2 * ns))
    for k in range(2):
        for s in range(ns):
            expect[k * N + net.slices["DLPFC"].start + s, k * ns + s] = c.input_current
    np.testing.assert_array_equal(enc.weight, expect)
    bias = net.bias.numpy()
    np.testing.assert_array_equal(enc.bias, np.concatenate([bias, bias]))
    assert bias[net.slices["GPi"]].tolist() == [c.gpi_bias] * na
    assert bias[net.slices["GPe"]].tolist() == [c.gpe_bias] * na
    # Synapses [post, pre]: every fixed projection's block, every learned synapse of each
    # axis' row, nothing else (axes do not connect).
    W = nodes["synapses"].weight
    seen = np.zeros(W.shape, dtype=bool)
    for k in range(2):
        o = k * N
        for name, proj in net.fixed.items():
            spec = net.specs[name]
            pre, post = net.slices[spec.source], net.slices[spec.target]
            block = W[o + post.start:o + post.stop, o + pre.start:o + pre.stop]
            np.testing.assert_array_equal(block, proj.effective().numpy().T, err_msg=name)
            seen[o + post.start:o + post.stop, o + pre.start:o + pre.stop] = True
        for name, proj in net.plastic.items():
            pre, post = net.synapses(name)
            got = W[o + post.numpy(), o + pre.numpy()]
            np.testing.assert_array_equal(got, proj.sign * proj.weight[k].numpy(), err_msg=name)
            seen[o + post.numpy(), o + pre.numpy()] = True
    assert not np.any(W[~seen]), "weights outside the projections"
    learned = ctrl.weights()["StrD1"][0, 0]
    assert not np.allclose(learned, c.w_d1_init), "the network did not learn: a weak check"
    # Readout: each axis' PM neurons.
    R = nodes["readout"].weight
    for k in range(2):
        for a in range(na):
            row = np.zeros(2 * N)
            row[k * N + net.slices["PM"].start + a] = 1
            np.testing.assert_array_equal(R[k * na + a], row)


def test_metadata_records_task_run_version_and_what_nir_cannot_express(trained, tmp_path):
    path = export.export_run(trained["robust"], tmp_path / "robust.nir")
    meta = nir.read(path).metadata
    ctrl = export.load_trained(trained["robust"])
    d = ctrl.decision
    assert meta["format"] == export.EXPORT_FORMAT and meta["snnctl_version"] == __version__
    assert meta["run"]["folder"] == str(trained["robust"].resolve())
    assert meta["run"]["step"] == TRAIN_STEPS and bool(meta["run"]["completed"])
    task = meta["task"]
    assert len(task["states"]) == d.n_states == 10
    assert task["states"]["0"] == "sigma < 0, |sigma| in [0, 2] mm"
    assert task["states"]["9"] == "sigma >= 0, |sigma| in (20, inf) mm"
    k, limit = d.tilt_gains_rad_m[0], d.tilt_limit_rad
    assert task["actions"] == {"0": f"tilt toward - by min({k:g} rad/m |sigma|, {limit:g} rad)",
                               "1": f"tilt toward + by min({k:g} rad/m |sigma|, {limit:g} rad)"}
    np.testing.assert_array_equal(task["tilt_gain_rad_m"], np.tile([-k, k], (d.n_states, 1)))
    assert task["decision"]["encoder"] == "sliding" and task["decision"]["hold_steps"] == 1
    np.testing.assert_array_equal(task["decision"]["sliding_edges_m"], d.sliding_edges_m)
    layout = meta["layout"]
    assert layout["axes"] == "x,y" and layout["neurons_per_axis"] == ctrl.network.n_neurons
    for p, sl in ctrl.network.slices.items():
        assert list(meta["populations"][p]) == [sl.start, sl.stop]
    assert set(meta["projections"]) == {p.name for p in PROJECTIONS}
    assert bool(meta["projections"]["DLPFC_StrD1"]["plastic"])
    missing = meta["not_expressed"]
    for key in ("membrane_floor", "synaptic_delay", "integration", "exploration_noise",
                "first_spike_readout", "tie_break", "silent_fallback", "plasticity",
                "decision_start", "state_encoder", "action_decoder", "current_precision",
                "protective_reflex"):
        assert missing[key]["treat"] and missing[key]["snnctl"], key
    assert float(missing["membrane_floor"]["value"]) == ctrl.config.v_floor
    assert meta["config"]["w_max"] == ctrl.config.w_max and "backend" not in meta["config"]
    np.testing.assert_array_equal(missing["exploration_noise"]["visits"],
                                  ctrl.network.visits.numpy()[:2])
    assert missing["exploration_noise"]["visits"].sum() > 0


def test_state_labels_of_the_paper_tasks():
    nine = export.state_labels(DecisionParams())
    assert nine[:5] == ["far-/toward", "far-/away", "near-/toward", "near-/away", "target"]
    assert nine[8] == "far+/away"
    ten = export.state_labels(DecisionParams(state_space=10))
    assert ten[4:6] == ["target/moving-", "target/moving+"] and ten[9] == "far+/away"
    levels = DecisionParams(tilt_levels_rad=(-0.02, 0.0, 0.02), decoder="levels")
    assert export.action_labels(levels) == ["tilt -0.02 rad", "tilt 0 rad", "tilt 0.02 rad"]


def test_integrate_and_fire_exports_as_if(tmp_path):
    """Without leak the neuron is NIR's IF; dv/dt = r I over dt_s is snnctl's v + I * dt."""
    from snnctl.controllers.bdm_snn import BDMSNNController
    from snnctl.physics.params import PlantParams

    config = BDMSNNConfig(leak_rate_per_step=0.0, backend="reference")
    ctrl = BDMSNNController(PlantParams(), DecisionParams(), config)
    graph = export.to_nir(ctrl, dt_s=2e-3)
    node = graph.nodes["bdm"]
    assert isinstance(node, nir.IF)
    np.testing.assert_allclose(node.r * 2e-3, config.dt_steps)
    export.write_nir(graph, tmp_path / "if.nir")
    assert isinstance(nir.read(tmp_path / "if.nir").nodes["bdm"], nir.IF)


# --- the independent framework takes snnctl's decisions ----------------------------------------
@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_independent_framework_takes_the_same_decisions(trained, tmp_path, name):
    """In every state, noise off, at the same step: the first PM neurons to spike in the
    snnTorch + nirtorch simulation of the graph are snnctl's ``reference`` backend's.

    * ``--integration euler`` (the time constant for snnTorch's forward Euler) with the
      metadata's membrane floor applied as it says: the same first step and neurons in
      every state (the graph is exact for that reader).
    * The default (``exact``) export: every state where the reader differs is named, with
      its cause checked: snnctl's reference made to integrate like the reader (forward
      Euler) takes the reader's decision there.
    * The graph alone, without the floor: the reader equals snnctl's reference without a
      floor in every state; where that differs from the trained network, the cause is the
      floor (the metadata's ``membrane_floor``).
    """
    ctrl = export.load_trained(trained[name])
    ours = reference(ctrl)
    euler = {"integration (forward Euler)": reference(ctrl, **euler_equivalent(ctrl.config))}
    no_floor = reference(ctrl, v_floor=-math.inf)

    g_euler = nir.read(export.export_run(trained[name], tmp_path / "e.nir", integration="euler"))
    theirs = independent(g_euler, floor=True)
    assert theirs == ours, table(ours, theirs)

    g_exact = nir.read(export.export_run(trained[name], tmp_path / "x.nir"))
    theirs = independent(g_exact, floor=True)
    diff = explain(ours, theirs, euler)
    assert "UNEXPLAINED" not in diff.values(), (diff, table(ours, theirs))
    print(f"\n{name}: exact export, snnTorch (forward Euler) + floor: "
          f"{2 * ctrl.network.ns - len(diff)}/{2 * ctrl.network.ns} states agree; "
          f"named differences: {diff}")

    theirs = independent(g_euler, floor=False)
    assert theirs == no_floor, table(no_floor, theirs)
    diff = explain(ours, theirs, {"membrane floor": no_floor})
    assert "UNEXPLAINED" not in diff.values(), diff
    assert set(diff.values()) <= {"membrane floor"}
    print(f"{name}: without the floor: {len(diff)} states differ, all by the membrane floor")


def test_ties_are_the_same_in_both(trained):
    """A tie (several PM neurons first) is a tie in the reader too: the graph gives both
    candidates, the tie-break is the reader's (metadata ``tie_break``)."""
    ctrl = export.load_trained(trained["paper10"])
    ours = reference(ctrl)
    graph = export.to_nir(ctrl, integration="euler")
    theirs = independent(graph, floor=True)
    ties = {k for k, v in ours.items() if len(v[1]) > 1}
    assert ties == {k for k, v in theirs.items() if len(v[1]) > 1}


# --- bad input ----------------------------------------------------------------------------------
def test_a_folder_without_a_bdm_snn_checkpoint_is_named(tmp_path):
    empty = tmp_path / "not_a_run"
    empty.mkdir()
    with pytest.raises(ValueError, match="not_a_run.*no checkpoint.pt"):
        export.export_run(empty, tmp_path / "out.nir")
    spec = runner.RunSpec(mode="sim", seed=0, steps=300, controller="region_policy",
                          metrics=METRICS, checkpoint_every=0, progress="none", plots=False,
                          tb_every=0, tb_scalar_every=0)
    runner.run(spec, tmp_path / "policy_run")
    with pytest.raises(ValueError, match=r"policy_run.*'region_policy'.*not controller=bdm_snn"):
        export.export_run(tmp_path / "policy_run", tmp_path / "out.nir")
    assert not (tmp_path / "out.nir").exists()


def test_unwritable_output_is_named_and_existing_output_needs_force(trained, tmp_path, capsys):
    run = trained["paper9"]
    with pytest.raises(ValueError, match="no_such_folder.*does not exist"):
        export.export_run(run, tmp_path / "no_such_folder" / "c.nir")
    with pytest.raises(ValueError, match="is a folder"):
        export.export_run(run, tmp_path)
    out = tmp_path / "c.nir"
    out.write_text("keep me")
    with pytest.raises(ValueError, match="c.nir already exists.*--force"):
        export.export_run(run, out)
    assert out.read_text() == "keep me"
    assert export_cli.main([str(run), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert export_cli.main([str(run), "--out", str(out), "--force"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert nir.read(out).metadata["format"] == export.EXPORT_FORMAT
    assert export_cli.main([str(tmp_path / "missing_run"), "--out", str(tmp_path / "d.nir")]) == 2
    assert "missing_run" in capsys.readouterr().err


def test_bad_arguments_are_named(trained):
    ctrl = export.load_trained(trained["paper9"])
    with pytest.raises(ValueError, match="plate=1"):
        export.to_nir(ctrl, plate=1)
    with pytest.raises(ValueError, match="integration='rk4'"):
        export.to_nir(ctrl, integration="rk4")
    with pytest.raises(ValueError, match="dt_s=0"):
        export.to_nir(ctrl, dt_s=0)


def test_a_batched_controller_exports_the_chosen_plate(trained):
    """Plate p's networks are rows 2p, 2p + 1 (each plate learns on its own)."""
    ctrl = export.load_trained(trained["paper9"])
    state = ctrl.state_dict()
    net = ctrl.network
    ctrl.reset(batch=2)
    for name, p in net.plastic.items():
        p.weight.copy_(torch.cat([state["network"][f"plastic.{name}.weight"]] * 2))
        p.weight[2:] = p.w_max
    g0, g1 = export.to_nir(ctrl, plate=0), export.to_nir(ctrl, plate=1)
    N = net.n_neurons
    pre, post = net.synapses("DLPFC_StrD1")
    np.testing.assert_array_equal(g1.nodes["synapses"].weight[post.numpy(), pre.numpy()],
                                  np.float32(net.config.w_max))
    np.testing.assert_array_equal(g0.nodes["synapses"].weight[post.numpy(), pre.numpy()],
                                  state["network"]["plastic.DLPFC_StrD1.weight"][0].numpy())
    assert g0.nodes["synapses"].weight.shape == (2 * N, 2 * N)
