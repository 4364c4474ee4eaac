"""Training before scoring (snnctl.experiments.training): snapshots equal trainings of their
budget, the cache trains once, an interrupted training resumes, a failed one leaves
nothing behind."""

from __future__ import annotations

import dataclasses
import json
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import register_snn_wrapper

from snnctl.envs import DecisionParams, PlantParams
from snnctl.experiments import training
from snnctl.metrics import MetricsParams
from snnctl.runs import checkpoint, session
from snnctl.snn.config import BDMSNNConfig
from snnctl.spec import RunSpec, TrainingSpec

METRICS = MetricsParams(nperseg=128)
PLANT = PlantParams(turbulence_rate_hz=0.5)
BUDGETS = (300, 600)
"""Snapshot budgets of the SNN trainings here (a fraction of a second each)."""


def spec(**changes) -> RunSpec:
    base = RunSpec(mode="sim", seed=11, steps=300, plant=PLANT, task=DecisionParams(),
                   controller="bdm_snn", controller_config=BDMSNNConfig(), metrics=METRICS,
                   checkpoint_every=0, progress="none", plots=False, tb_every=0,
                   tb_scalar_every=0)
    return dataclasses.replace(base, **changes)


def tensors(state, prefix=""):
    out = {}
    for k, v in state.items():
        if isinstance(v, dict):
            out.update(tensors(v, f"{prefix}{k}."))
        elif isinstance(v, torch.Tensor):
            out[prefix + k] = v
    return out


def assert_same_controller(a: Path, b: Path) -> None:
    ta = tensors(checkpoint.load_checkpoint(a)["controller"])
    tb = tensors(checkpoint.load_checkpoint(b)["controller"])
    assert ta.keys() == tb.keys() and len(ta) > 0
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k


def train(tmp_path: Path, name: str = "cache", **changes) -> training.Training:
    return training.train(spec(**changes), BUDGETS, seed=5, episode_steps=100,
                          cache_dir=str(tmp_path / name), work_dir=tmp_path)


def test_snn_snapshot_is_the_controller_of_a_training_of_that_budget(tmp_path):
    done = train(tmp_path)
    assert [s.budget for s in done.snapshots] == list(BUDGETS)
    assert [s.env_steps for s in done.snapshots] == list(BUDGETS)
    assert 0 < done.snapshots[0].wall_s < done.snapshots[1].wall_s
    # a plain run of 300 steps in 100-step episodes, seed 5, learning on: the same weights
    training.run_with_training(spec(seed=5, episode_steps=100), tmp_path / "plain")
    assert_same_controller(done.snapshot(300).path, tmp_path / "plain")
    record = json.loads((done.entry / training.TRAINING_RECORD).read_text())
    assert record["env_steps"] == 600 and record["budgets"] == list(BUDGETS)


def test_training_phase_trains_once_and_the_metrics_state_it(tmp_path, caplog):
    phase = TrainingSpec(steps=300, episode_steps=100, seed=5, cache_dir=str(tmp_path / "c"))
    caplog.set_level("INFO", logger="snnctl")
    first = training.run_with_training(spec(train=phase, seed=1), tmp_path / "a")
    entries = [p for p in (tmp_path / "c").iterdir() if p.is_dir()]
    assert len(entries) == 1
    stamp = (entries[0] / training.TRAINING_RECORD).stat().st_mtime_ns
    caplog.clear()
    second = training.run_with_training(spec(train=phase, seed=2), tmp_path / "b")
    assert "reusing" in caplog.text
    assert (entries[0] / training.TRAINING_RECORD).stat().st_mtime_ns == stamp
    assert first["train_env_steps"] == second["train_env_steps"] == 300
    assert first["train_wall_s"] == second["train_wall_s"] > 0
    # the scored run starts from the trained controller: its checkpoint keeps that training
    # (as numbers: a checkpoint carries no path)
    ck = checkpoint.read_checkpoint(tmp_path / "a")
    assert ck.spec.checkpoint is None
    assert ck.trained == {"train_env_steps": 300, "train_wall_s": first["train_wall_s"]}
    # another training seed is another entry; a controller without training states 0
    training.run_with_training(spec(train=dataclasses.replace(phase, seed=6)), tmp_path / "c2")
    assert len([p for p in (tmp_path / "c").iterdir() if p.is_dir()]) == 2
    fresh = training.run_with_training(spec(), tmp_path / "fresh")
    assert fresh["train_env_steps"] == 0 and fresh["train_wall_s"] == 0.0


class _Stopper:
    """Wraps the BDM-SNN controller; at its ``at``-th decision raises SIGINT or an error."""

    armed = True

    def __init__(self, inner, at: int, error: bool):
        self.inner, self.at, self.calls, self.error = inner, at, 0, error
        self.name = inner.name

    def reset(self, batch=1, seed=None):
        self.inner.reset(batch=batch, seed=seed)

    def predict(self, obs):
        self.calls += 1
        if self.calls == self.at and _Stopper.armed:
            _Stopper.armed = False
            if self.error:
                raise RuntimeError("the controller broke")
            signal.raise_signal(signal.SIGINT)
        return self.inner.predict(obs)

    def observe(self, obs_next, axis_reward, info, terminated):
        self.inner.observe(obs_next, axis_reward, info, terminated)

    def state_dict(self):
        return self.inner.state_dict()

    def load_state_dict(self, state):
        self.inner.load_state_dict(state)


def _stopping(error: bool):
    def wrap(controller, spec):
        return _Stopper(controller, at=450, error=error)
    return wrap


@pytest.fixture
def stopping_snn():
    """controller=bdm_snn_stop: the BDM-SNN, stopped once at its 450th decision."""
    _Stopper.armed = True
    yield lambda error: register_snn_wrapper("bdm_snn_stop", _stopping(error))
    _Stopper.armed = False


def test_an_interrupted_training_resumes_to_the_uninterrupted_controller(tmp_path,
                                                                         stopping_snn):
    stopping_snn(False)
    with pytest.raises(training.TrainingInterrupted) as info:
        train(tmp_path, "cut", controller="bdm_snn_stop")
    assert info.value.exit_code == 130 and "again" in str(info.value)
    entry = info.value.entry
    assert not (entry / training.TRAINING_RECORD).exists()      # nothing counts as trained
    assert training.read_snapshot(training.snapshot_dir(entry, 300)) is not None
    resumed = train(tmp_path, "cut", controller="bdm_snn_stop")  # resumes from step 450
    assert not resumed.reused and resumed.entry == entry
    whole = train(tmp_path, "whole", controller="bdm_snn_stop")  # not armed: uninterrupted
    for b in BUDGETS:
        assert_same_controller(resumed.snapshot(b).path, whole.snapshot(b).path)


def test_a_failed_training_records_nothing_and_the_run_writes_no_metrics(tmp_path,
                                                                         stopping_snn):
    stopping_snn(True)
    phase = TrainingSpec(steps=600, episode_steps=100, cache_dir=str(tmp_path / "c"))
    with pytest.raises(RuntimeError, match="broke"):
        training.run_with_training(spec(controller="bdm_snn_stop", train=phase), tmp_path / "run")
    assert not (tmp_path / "run" / "metrics.json").exists()
    entry = next(p for p in (tmp_path / "c").iterdir() if p.is_dir())
    assert not (entry / training.TRAINING_RECORD).exists()
    assert training.read_training(entry, (600,)) is None


def test_ppo_snapshot_is_the_model_of_a_training_with_that_budget(tmp_path):
    from snnctl.baselines.ppo import PPOConfig, PPOController, train_ppo

    config = PPOConfig(total_timesteps=2048, n_envs=4, n_steps=256, batch_size=256,
                       n_epochs=2, train_episode_steps=300, seed=3)
    done = training.train(spec(controller="ppo", ppo=config), (1000, 2048), seed=3,
                          episode_steps=250, cache_dir=None, work_dir=tmp_path)
    assert done.entry == tmp_path / training.TRAIN_DIR
    # the first update at or past 1000 steps: after the first rollout of 4 x 256 steps
    assert [s.env_steps for s in done.snapshots] == [1024, 2048]
    alone = train_ppo(PLANT, DecisionParams(), config.replace(total_timesteps=1000),
                      tmp_path / "alone")
    snap = PPOController.load(done.snapshot(1000).path / "ppo_model.zip")
    assert snap.training["env_steps"] == 1024 and alone.training["env_steps"] == 1024
    a, b = snap.model.policy.state_dict(), alone.model.policy.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # an evaluation from the snapshot states the training it had
    m = training.run_with_training(spec(controller="ppo", ppo=config,
                                        checkpoint=str(done.snapshot(1000).path)),
                                   tmp_path / "eval")
    assert m["train_env_steps"] == 1024 and m["train_wall_s"] == done.snapshot(1000).wall_s


def test_bad_training_settings_are_refused_with_the_value():
    with pytest.raises(ValueError, match="lqr"):
        training.train(spec(controller="lqr"), (300,), seed=0, episode_steps=100,
                       cache_dir=None, work_dir=Path("."))
    with pytest.raises(ValueError, match="budgets"):
        training.train(spec(), (600, 300), seed=0, episode_steps=100, cache_dir=None,
                       work_dir=Path("."))
    with pytest.raises(ValueError, match="ppo.total_timesteps"):
        session.kind_of(spec(controller="ppo", train=TrainingSpec(steps=1000)))
    with pytest.raises(ValueError, match="snapshot_steps"):
        spec(snapshot_steps=(100, 400))
    with pytest.raises(ValueError, match="train.episode_steps"):
        TrainingSpec(steps=10, episode_steps=0)
    with pytest.raises(ValueError, match="cannot start from checkpoint"):
        training.with_training(spec(train=TrainingSpec(steps=300), checkpoint="x"), Path("."))


def test_snapshot_steps_write_loadable_snapshots(tmp_path):
    training.run_with_training(spec(snapshot_steps=(100, 300)), tmp_path / "run")
    snap = training.read_snapshot(training.snapshot_dir(tmp_path / "run", 100))
    assert snap is not None and snap.env_steps == 100 and snap.seed == 11
    ck = checkpoint.read_checkpoint(snap.path)
    assert ck.step == 100 and not ck.completed and ck.trajectory["step"].size == 100
    np.testing.assert_array_equal(ck.trajectory["step"], np.arange(100))
    final = checkpoint.read_checkpoint(training.snapshot_dir(tmp_path / "run", 300))
    assert final.completed
    assert_same_controller(training.snapshot_dir(tmp_path / "run", 300), tmp_path / "run")
