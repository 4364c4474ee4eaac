"""The runner in-process: interrupt + resume is bit-exact; the comparison over real runs."""

from __future__ import annotations

import dataclasses
import json
import signal

import numpy as np
import pytest
from conftest import register_snn_wrapper

from snnctl.envs import DecisionParams, PlantParams
from snnctl.metrics import MetricsParams, compute_metrics
from snnctl.runfiles import read_trajectory_csv
from snnctl.runs import checkpoint
from snnctl.runs import session as runner
from snnctl.snn.config import BDMSNNConfig

METRICS = MetricsParams(nperseg=128)
PLANT = PlantParams(turbulence_rate_hz=1.0)


class _Interrupter:
    """Wraps a controller and raises SIGINT in the process at its ``at``-th decision, once."""

    fired = False

    def __init__(self, inner, at: int):
        self.inner, self.at, self.calls = inner, at, 0
        self.name = "interrupting"

    def reset(self, batch=1, seed=None):
        self.inner.reset(batch=batch, seed=seed)

    def predict(self, obs):
        self.calls += 1
        if self.calls == self.at and not _Interrupter.fired:
            _Interrupter.fired = True
            signal.raise_signal(signal.SIGINT)
        return self.inner.predict(obs)

    def observe(self, obs_next, axis_reward, info, terminated):
        self.inner.observe(obs_next, axis_reward, info, terminated)

    def state_dict(self):
        return self.inner.state_dict()

    def load_state_dict(self, state):
        self.inner.load_state_dict(state)

    def weights(self):
        return self.inner.weights()


def _snn(controller, spec):
    return _Interrupter(controller, at=333)


def spec(**changes) -> runner.RunSpec:
    base = runner.RunSpec(mode="sim", seed=4, steps=800, plant=PLANT, task=DecisionParams(),
                          controller="interrupting", controller_config=BDMSNNConfig(),
                          metrics=METRICS, checkpoint_every=100,
                          progress="none", plots=False, tb_every=0, tb_scalar_every=0)
    return dataclasses.replace(base, **changes)


@pytest.mark.parametrize("episode_steps", [0, 150])
def test_sigint_then_resume_equals_uninterrupted_run(tmp_path, episode_steps):
    """Also with short episodes: the cut (step 333) falls inside the third 150-step one."""
    register_snn_wrapper("interrupting", _snn)
    _Interrupter.fired = False
    with pytest.raises(runner.RunInterrupted) as info:
        runner.run(spec(episode_steps=episode_steps), tmp_path / "cut")
    assert info.value.step == 333 and info.value.exit_code == 130
    assert "resume=" in str(info.value)
    partial = json.loads((tmp_path / "cut" / "metrics.json").read_text())
    assert partial["completed"] is False
    assert read_trajectory_csv(tmp_path / "cut" / "trajectory.csv")["step"].size == 333

    runner.resume(tmp_path / "cut")
    runner.run(spec(episode_steps=episode_steps), tmp_path / "whole")  # no interrupt this time
    cut = read_trajectory_csv(tmp_path / "cut" / "trajectory.csv")
    whole = read_trajectory_csv(tmp_path / "whole" / "trajectory.csv")
    assert cut["step"].size == 800
    if episode_steps:
        lengths = np.bincount(whole["episode"].astype(np.int64))
        assert lengths.max() == episode_steps and len(lengths) >= 800 // episode_steps + 1
        # An episode shorter than episode_steps ended by a failure (or is the last one).
        assert all(whole["failed"][np.cumsum(lengths)[:-1] - 1][lengths[:-1] < episode_steps])
    for col in whole:
        if col != "decision_us":
            np.testing.assert_array_equal(cut[col], whole[col], err_msg=col)
    a = checkpoint.load_checkpoint(tmp_path / "cut")
    b = checkpoint.load_checkpoint(tmp_path / "whole")
    assert a["completed"] and b["completed"]
    import torch

    def flat(state, prefix=""):
        out = {}
        for k, v in state.items():
            if isinstance(v, dict):
                out.update(flat(v, f"{prefix}{k}."))
            elif isinstance(v, torch.Tensor):
                out[prefix + k] = v
        return out

    wa, wb = flat(a["controller"]), flat(b["controller"])
    assert wa.keys() == wb.keys() and len(wa) > 0
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def test_resume_of_a_completed_run_is_refused(tmp_path):
    runner.run(spec(controller="lqr", controller_config=_lqr_config(), steps=300,
                    checkpoint_every=0), tmp_path / "done")
    with pytest.raises(ValueError, match="nothing to resume"):
        runner.resume(tmp_path / "done")


def _lqr_config():
    from snnctl.baselines.classical import LQRConfig

    return LQRConfig()


def _pd_config():
    from snnctl.baselines.classical import PDConfig

    return PDConfig()


def test_comparison_over_real_runner_folders(tmp_path):
    """Run folders written by the real runner: the table equals the recomputed metrics."""
    from snnctl.experiments.compare import compare

    for name, cfg in (("lqr", _lqr_config()), ("pd", _pd_config())):
        for seed in (0, 1, 2):
            runner.run(spec(controller=name, controller_config=cfg, seed=seed, steps=400,
                            plots=True, checkpoint_every=0), tmp_path / "sweep" / f"{name}_{seed}")
    groups, records = compare([tmp_path / "sweep"], tmp_path / "report")
    summary = (tmp_path / "report" / "summary.csv").read_text().splitlines()
    assert len(summary) == 1 + 2
    header = summary[0].split(",")
    for line in summary[1:]:
        row = dict(zip(header, line.split(",")))
        ctrl = row["controller"]
        values = []
        for seed in (0, 1, 2):
            traj = read_trajectory_csv(tmp_path / "sweep" / f"{ctrl}_{seed}" / "trajectory.csv")
            m = compute_metrics(traj, METRICS, meta={"seed": seed, "controller": ctrl,
                                                     "mode": "sim", "completed": True})
            values.append(m["std_error_x_m"])
        assert float(row["std_error_x_m"]) == pytest.approx(np.mean(values), rel=1e-9)
        assert int(row["n_runs"]) == 3
    pngs = list((tmp_path / "report").glob("*.png"))
    assert pngs and all(p.stat().st_size > 1000 for p in pngs)


@pytest.mark.parametrize("controller", ["ppo", "lqr", "pd", "bdm_snn"])
def test_every_controller_goes_through_the_same_runner_and_files(tmp_path, controller):
    """mode=ppo trains (a tiny budget here) then evaluates; every controller's run folder has
    the same files and metric keys."""
    from snnctl.metrics import REQUIRED_METRIC_KEYS
    from snnctl.plants.plate import TRAJECTORY_COLUMNS

    cfg, ppo, mode = None, None, "sim"
    if controller == "ppo":
        from snnctl.baselines.ppo import PPOConfig

        ppo, mode = PPOConfig(total_timesteps=2048), "ppo"
    elif controller == "lqr":
        cfg = _lqr_config()
    elif controller == "pd":
        cfg = _pd_config()
    else:
        from snnctl.snn.config import BDMSNNConfig

        cfg = BDMSNNConfig()
    run_dir = tmp_path / controller
    metrics = runner.run(spec(controller=controller, controller_config=cfg, ppo=ppo, mode=mode,
                              steps=300, checkpoint_every=0, plots=True), run_dir)
    assert metrics["controller"] == controller and metrics["completed"] is True
    for key in REQUIRED_METRIC_KEYS:
        assert key in json.loads((run_dir / "metrics.json").read_text())
    traj = read_trajectory_csv(run_dir / "trajectory.csv")
    assert all(c in traj for c in TRAJECTORY_COLUMNS) and traj["step"].size == 300
    assert len(list((run_dir / "plots").glob("*.png"))) >= 4
    assert checkpoint.load_checkpoint(run_dir)["completed"]
    if controller == "ppo":
        assert (run_dir / "ppo_model.zip").is_file()


COMPILE_S = 0.3
"""How long the stand-in's first decision in a process takes (a kernel compiling)."""


def test_no_timed_decision_includes_compilation(tmp_path):
    """A controller whose first decision in the process compiles (slow, once): its kind's
    warm-up runs that first decision on a copy before the first timed step, so no
    ``decision_us`` includes it and ``compile_s`` does."""
    import copy
    import time

    from conftest import register_kind

    from snnctl.controllers.region_policy import RegionPolicyController, RegionPolicyKind

    state = {"compiled": False}

    class Compiling(RegionPolicyController):
        def predict(self, obs):
            if not state["compiled"]:
                time.sleep(COMPILE_S)
                state["compiled"] = True
            return super().predict(obs)

    def warm_up(self, controller, obs, env_reward):
        copy.deepcopy(controller).predict(np.asarray(obs)[None])

    register_kind("compiling", lambda s: Compiling(s.plant, s.task), base=RegionPolicyKind,
                  warm_up=warm_up)
    m = runner.run(spec(controller="compiling", controller_config=None, steps=300,
                        checkpoint_every=0), tmp_path / "run")
    assert state["compiled"] and m["compile_s"] >= COMPILE_S
    assert m["decision_us_max"] < COMPILE_S * 1e6 / 3
