"""Sim-to-real calibration: fit of the two global weight factors, files written, transfer.

The BDM-SNN controller is written elsewhere; these tests use a small spiking controller built
from the same parts (``snnctl.snn.projections``, ``snnctl.snn.lif``) through the interface
documented in :mod:`snnctl.experiments.sim2real`.
"""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from torch import nn

from snnctl.controllers.base import CONTROLLERS, ControllerKind
from snnctl.envs import BallOnPlateEnv, DecisionParams, PlantParams
from snnctl.experiments import sim2real as s2r
from snnctl.hardware import SerialConfig, SerialPlateEnv
from snnctl.physics import decision as dp
from snnctl.snn.lif import LIFParams, lif_init, lif_step
from snnctl.snn.projections import EXCITATORY, INHIBITORY, Projection, make_mask
from snnctl.tasks.plate import as_batch

PLANT = PlantParams()
DEC = DecisionParams()


class TinySNN:
    """Per axis: one-hot state -> PM (2 LIF neurons) through an excitatory drive, a
    feed-forward inhibition and lateral inhibition; spike-count readout over a fixed window;
    a reward-modulated update of the drive weight of the chosen (state, action)."""

    name = "tiny_snn"
    STEPS = 20
    W_CHOSEN, W_OTHER, W_FF, W_LAT = 0.6, 0.35, 0.15, 0.5
    LEARNING_RATE = 0.01
    LIF = LIFParams(threshold=1.0, leak_rate_per_step=0.1)

    def __init__(self, plant=PLANT, decision=DEC):
        ns, na = decision.n_states, dp.N_ACTIONS
        self.plant, self.decision = plant, decision
        self.target = np.asarray(plant.target_m)
        self.network = nn.Module()
        mask = make_mask("all_to_all", ns, na, na)
        self.network.drive = Projection(mask, EXCITATORY, self.W_OTHER)
        correct = dp.correct_action(np.arange(ns), decision)
        self.network.drive.weight[torch.arange(ns), torch.as_tensor(correct)] = self.W_CHOSEN
        self.network.ff_inh = Projection(mask, INHIBITORY, self.W_FF)
        self.network.lateral = Projection(make_mask("all_but_self", na, na, na), INHIBITORY,
                                          self.W_LAT)
        self.learn = True
        self._last = None
        self._rates = None

    def reset(self, batch=1, seed=None):
        self._last = None

    def predict(self, obs):
        o = as_batch(obs)
        state = dp.discretise(o[:, :2] - self.target, o[:, 2:], self.decision)  # (B, 2)
        flat = torch.as_tensor(state.reshape(-1))
        x = nn.functional.one_hot(flat, self.decision.n_states).to(torch.float32)
        net = self.network
        lif = lif_init((x.shape[0], dp.N_ACTIONS), self.LIF)
        spikes = torch.zeros(x.shape[0], dp.N_ACTIONS)
        counts = torch.zeros_like(spikes)
        with torch.no_grad():
            feed = x @ net.drive.effective() + x @ net.ff_inh.effective()
            for _ in range(self.STEPS):
                lif, fired = lif_step(lif, feed + spikes @ net.lateral.effective(), self.LIF)
                spikes = fired.to(torch.float32)
                counts += spikes
        action = counts.argmax(dim=1).numpy().reshape(state.shape)
        self._last = (state, action)
        self._rates = (counts / self.STEPS).numpy()
        tilt = dp.decode_action(action, state, self.decision)
        return np.clip(tilt / self.plant.max_tilt_rad, -1.0, 1.0)

    def pm_rates(self):
        return self._rates

    def observe(self, obs_next, axis_reward, info, terminated):
        if not self.learn or self._last is None:
            return
        state, action = self._last
        w = self.network.drive.weight
        for s, a, r in zip(state.reshape(-1), action.reshape(-1), axis_reward.reshape(-1)):
            w[s, a] = min(max(float(w[s, a]) + self.LEARNING_RATE * float(r), 0.0), 1.0)

    def state_dict(self):
        return {"network": self.network.state_dict()}

    def load_state_dict(self, state):
        self.network.load_state_dict(state["network"])


class TinyKind(ControllerKind):
    name = "tiny_snn"

    def build(self, spec, run_dir):
        return TinySNN(spec.plant, spec.task)

    def is_learning(self, controller):
        return controller.learn

    def set_learning(self, controller, flag):
        controller.learn = bool(flag)


CONTROLLERS.unregister(TinyKind.name)
CONTROLLERS.register(TinyKind.name, TinyKind())


CONFIG = s2r.Sim2RealConfig(reference_decisions=200, candidate_decisions=60, rounds=3)


def test_fit_recovers_known_factors():
    """Weights off by known factors (excitatory x0.5, inhibitory x2): the fit finds the
    inverse factors and the PM rate distribution matches the reference again."""
    ctl = TinySNN()
    sim = BallOnPlateEnv(params=PLANT.replace(init_pos_m=(0.07, -0.05)), decision=DEC)
    recorder = s2r.PMRecorder(ctl)
    ref = s2r.run_controller(ctl, sim, CONFIG.reference_decisions, recorder, learn=False,
                             seed=0)
    assert ref.rates.shape == (2 * CONFIG.reference_decisions, 2)
    assert 0.1 < ref.rates.max(axis=1).mean() < 0.9  # neither silent nor saturated
    perturbed = s2r.WeightScaler(ctl)
    assert perturbed.counts == {"excitatory": 1, "inhibitory": 2}
    perturbed.apply(0.5, 2.0)
    result = s2r.fit_scales(ctl, ref.rates, sim, CONFIG, recorder=recorder)
    assert result.distance_before > 0.1
    assert result.distance_after < 0.2 * result.distance_before
    assert result.excitatory == pytest.approx(2.0, rel=0.2)
    assert result.inhibitory == pytest.approx(0.5, rel=0.2)
    # Applied relative to the transferred weights: drive back to its original values.
    w = ctl.network.drive.weight
    assert float(w.max()) == pytest.approx(0.5 * TinySNN.W_CHOSEN * result.excitatory)


def test_rate_distance_properties():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (500, 2))
    assert s2r.rate_distance(a, a) == 0.0
    assert s2r.rate_distance(a, a[:, ::-1]) == 0.0  # ranks, not neuron identities
    assert s2r.rate_distance(a, a * 0.5) > s2r.rate_distance(a, a * 0.9) > 0
    with pytest.raises(ValueError):
        s2r.rate_distance(a, np.zeros((3, 3)))


def test_missing_interface_is_reported():
    class Plain:
        pass

    with pytest.raises(ValueError, match="cannot be scaled"):
        s2r.WeightScaler(Plain())
    with pytest.raises(ValueError, match="PM firing rates cannot be recorded"):
        s2r.PMRecorder(Plain())
    with pytest.raises(ValueError, match="grid_points"):
        s2r.Sim2RealConfig(grid_points=4)


# With double friction the dead zone is mu_r*(1+kappa) = 0.0056 rad: the default near-region
# tilt (0.006 rad, less the servo's 0.0005 rad dead band) no longer moves a ball at rest, and
# a fixed two-action policy sticks ~2 cm from the target. The decoder's near tilt is raised.
DEC_GAP = DecisionParams(tilt_near_rad=0.008)
TRANSFER_CONFIG = s2r.Sim2RealConfig(reference_decisions=200, candidate_decisions=50, rounds=2)


def test_transfer_against_the_emulator_with_a_reality_gap(tmp_path):
    """The paper's transfer end to end over a pseudo-terminal: an emulator with 2 delay
    steps, double friction and 3x sensor noise; calibrate, then control with learning on."""
    emu = subprocess.Popen([sys.executable, "-m", "snnctl.cli.emulator", "--seed", "1",
                            "--delay-steps", "2", "--friction-scale", "2", "--noise-scale", "3",
                            "--exit-after-s", "120"], stdout=subprocess.PIPE, text=True)
    try:
        url = emu.stdout.readline().strip()
        ctl = TinySNN(decision=DEC_GAP)
        sim = BallOnPlateEnv(params=PLANT, decision=DEC_GAP)
        with SerialPlateEnv(SerialConfig(url=url), params=PLANT, decision=DEC_GAP) as env:
            result = s2r.run_calibration(ctl, sim, env, str(tmp_path), TRANSFER_CONFIG)
            rec = s2r.control(ctl, env, 1000, seed=0)
    finally:
        emu.kill()
        emu.wait(timeout=10)
    saved = json.loads((tmp_path / s2r.RESULT_FILE).read_text())
    assert saved["excitatory_factor"] == result.excitatory
    assert saved["distance_after"] <= saved["distance_before"]
    hist = saved["histograms"]
    assert len(hist["bin_edges"]) == TRANSFER_CONFIG.hist_bins + 1
    for name in ("simulation", "before", "after"):
        assert sum(hist[name]) > 0
    assert (tmp_path / s2r.HIST_FILE).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert rec.in_target[500:].mean() > 0.5


def test_interface_with_the_bdm_snn_controller():
    """The real spiking controller: its projections are found and scaled by sign, its PM
    rates recorded per network, its learning switched (the interface this module relies on)."""
    from snnctl.controllers.bdm_snn import BDMSNNController
    from snnctl.snn import BDMSNNConfig

    ctl = BDMSNNController(PLANT, DEC, BDMSNNConfig(), seed=3)
    with torch.no_grad():  # "learned" weights, distinguishable from the initial ones
        for proj in ctl.network.plastic.values():
            proj.weight.uniform_(proj.w_min, proj.w_max)
    learned = {k: v.copy() for k, v in ctl.weights().items()}
    # Running it (learning off) keeps the weights: nothing resets the networks.
    rec = s2r.run_controller(ctl, BallOnPlateEnv(params=PLANT, decision=DEC), 20,
                             s2r.PMRecorder(ctl), learn=False, seed=0)
    assert rec.rates.shape == (40, dp.N_ACTIONS)
    for k, v in ctl.weights().items():
        np.testing.assert_array_equal(v, learned[k])
    scaler = s2r.WeightScaler(ctl)
    assert scaler.counts["excitatory"] > 0 and scaler.counts["inhibitory"] > 0
    recorder = s2r.PMRecorder(ctl)
    obs = np.array([[0.05, -0.02, 0.0, 0.0]])
    ctl.reset(batch=1)
    ctl.predict(obs)
    rates = recorder.take()
    assert rates.shape == (2, dp.N_ACTIONS) and np.all((rates >= 0) & (rates <= 1))
    assert rates.sum() > 0
    before = [p.weight.clone() for p in scaler.projections]
    scaler.apply(2.0, 0.5)
    for p, w in zip(scaler.projections, before):
        torch.testing.assert_close(p.weight, w * (2.0 if p.sign > 0 else 0.5))
    scaler.apply(1.0, 1.0)
    for p, w in zip(scaler.projections, before):
        torch.testing.assert_close(p.weight, w)
    kind = CONTROLLERS.get("bdm_snn")
    kind.set_learning(ctl, False)
    assert kind.is_learning(ctl) is False


ROBUST_GAP = ("--plant rolling_resistance=0.0 --plant viscous_friction=0.15 "
              "--plant servo_tau_s=0.045 --delay-steps 2 --noise-scale 1.6 "
              "--inertia-factor 0.5 --walls")
"""An emulated plate nobody tuned to: viscous friction only (no rolling dead zone), a 45 ms
servo, two command delays, 1.6x sensor noise, a lighter ball (inertia factor 0.5), walls."""


def test_the_robust_snn_trained_in_simulation_holds_an_emulated_plate_nobody_tuned_to(
        tmp_path):
    """task=robust trained in simulation (the recipe of +experiment=train_robust, shortened),
    moved by ``python -m snnctl.experiments.sim2real`` to the emulator over a pty: calibrated,
    then 1500 lock-step steps with R-STDP on; the last half in the target >= 80 %."""
    from snnctl.cli.schemas import preset
    from snnctl.runs import session as runner
    from snnctl.snn import BDMSNNConfig

    spec = runner.RunSpec(seed=3, steps=20000, episode_steps=250,
                          plant=preset("plant", "turbulent"), task=preset("task", "robust"),
                          controller_config=BDMSNNConfig(), checkpoint_every=0, tb_every=0,
                          tb_scalar_every=0, progress="none", plots=False)
    runner.run(spec, tmp_path / "train")
    out = tmp_path / "s2r"
    proc = subprocess.run([sys.executable, "-m", "snnctl.cli.sim2real", "--checkpoint",
                           str(tmp_path / "train"), "--seed", "5", "--run-dir", str(out),
                           "--steps", "1500", "--emulate", ROBUST_GAP],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / s2r.CONTROL_FILE).read_text())
    assert summary["calibrated"] and summary["control"]["steps"] == 1500
    assert summary["control"]["in_target_last_half"] >= 0.8
