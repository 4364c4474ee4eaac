"""The ``snnctl`` command line: runs, run folders, bad input, interrupt/resume, sweeps."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from snnctl.metrics import REQUIRED_METRIC_KEYS
from snnctl.plants.plate import TRAJECTORY_COLUMNS
from snnctl.runfiles import read_trajectory_csv

SHORT = ["steps=1100", "progress=none", "checkpoint_every=500"]
ENV = {**os.environ, "HYDRA_FULL_ERROR": "0", "PYTHONUNBUFFERED": "1"}


def snnctl(args, cwd: Path, timeout: float = 240, check: bool = True):
    proc = subprocess.run([sys.executable, "-m", "snnctl.cli", *args], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"snnctl {args} failed ({proc.returncode}):\n{proc.stdout}\n"
                             f"{proc.stderr}")
    return proc


def run_dirs(root: Path):
    return sorted(p.parent for p in root.rglob("metrics.json"))


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("default")
    proc = snnctl(SHORT + ["hydra.run.dir=run", "tb_every=200"], cwd)
    return cwd / "run", proc


def test_default_run_writes_a_complete_run_folder(default_run):
    run, proc = default_run
    assert "bdm_snn" in proc.stdout
    for name in (".hydra/config.yaml", ".hydra/overrides.yaml", "trajectory.csv",
                 "metrics.json", "checkpoint.pt"):
        assert (run / name).is_file(), name
    traj = read_trajectory_csv(run / "trajectory.csv")
    for col in TRAJECTORY_COLUMNS:
        assert col in traj and traj[col].shape == (1100,)
    np.testing.assert_array_equal(traj["step"], np.arange(1100))
    metrics = json.loads((run / "metrics.json").read_text())
    for key in REQUIRED_METRIC_KEYS:
        assert key in metrics, key
    assert metrics["completed"] is True and metrics["mode"] == "sim"
    assert metrics["controller"] == "bdm_snn" and metrics["steps"] == 1100
    for key in ("std_error_x_m", "hf_power_ratio_x", "time_in_target_frac", "decision_us_p50"):
        assert isinstance(metrics[key], float)
    assert metrics["params"]["fs_hz"] == pytest.approx(50.0)
    plots = list((run / "plots").glob("*.png"))
    assert len(plots) >= 4 and all(p.stat().st_size > 1000 for p in plots)


def test_tensorboard_events_are_readable(default_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run, _ = default_run
    acc = EventAccumulator(str(run / "tb"), size_guidance={"histograms": 0, "images": 0,
                                                           "scalars": 0, "tensors": 0})
    acc.Reload()
    tags = acc.Tags()
    for tag in ("env_reward/x", "env_reward/y", "error_m/x", "in_target", "decision_us"):
        assert tag in tags["scalars"], tag
    assert len(acc.Scalars("env_reward/x")) == 110
    assert any(t.startswith("weights/") for t in tags["histograms"])
    assert "spike_raster" in tags["images"]
    image = acc.Images("spike_raster")[-1]
    assert image.step == 1000 and image.width > 500       # a labelled figure, not 28 pixels
    assert "config/text_summary" in tags["tensors"]
    assert (run / "plots" / "spike_raster.png").stat().st_size > 5000


def test_checkpoint_loads_and_restarts_a_controller(default_run, tmp_path):
    from snnctl.runs.checkpoint import load_checkpoint

    run, _ = default_run
    state = load_checkpoint(run)
    assert state["step"] == 1100 and state["completed"] is True
    assert state["controller_name"] == "bdm_snn"
    # checkpoint=PATH starts a new run from the saved weights.
    proc = snnctl(SHORT + [f"checkpoint={run}", "hydra.run.dir=warm", "plots=false"], tmp_path)
    assert (tmp_path / "warm" / "metrics.json").is_file(), proc.stdout


def test_overrides_take_effect(tmp_path):
    snnctl(SHORT + ["controller=lqr", "plant.delay_steps=3", "plant.init_pos_m=[0.08,-0.06]",
                    "plant.turbulence_rate_hz=0.5", "seed=7", "hydra.run.dir=r",
                    "plots=false"], tmp_path)
    from snnctl.runs.checkpoint import load_checkpoint

    spec = load_checkpoint(tmp_path / "r")["spec"]
    assert spec.plant.delay_steps == 3 and spec.plant.turbulence_rate_hz == 0.5
    assert spec.plant.init_pos_m == (0.08, -0.06) and spec.seed == 7
    assert spec.controller == "lqr"
    traj = read_trajectory_csv(tmp_path / "r" / "trajectory.csv")
    assert abs(traj["true_x_m"][0] - 0.08) < 0.01


@pytest.mark.parametrize("override, words", [
    ("plant.delay_steps=-1", ["delay_steps", "-1"]),
    ("plant.observer=magic", ["observer", "magic"]),
    ("plant.not_a_field=1", ["not_a_field"]),
    ("steps=abc", ["steps", "abc"]),
    ("controller=nonexistent", ["controller", "nonexistent"]),
    ("episode_steps=-5", ["episode_steps", "-5"]),
])
def test_bad_input_fails_with_a_message_naming_it(tmp_path, override, words):
    proc = snnctl(SHORT + [override], tmp_path, check=False)
    assert proc.returncode != 0
    out = proc.stdout + proc.stderr
    for w in words:
        assert w in out, out


def test_help_says_what_it_does_lists_the_options_and_the_other_commands(tmp_path):
    from snnctl.cli.main import OTHER_SCRIPTS

    text = snnctl(["--help"], tmp_path).stdout
    lines = text.splitlines()
    assert len(lines) <= 60 and "spiking basal-ganglia" in lines[0]
    for group, option in (("plant", "turbulent"), ("controller", "lqr"), ("mode", "serial"),
                          ("task", "robust"), ("experiment", "cartpole")):
        at = next(i for i, ln in enumerate(lines) if ln.strip().startswith(group))
        block = " ".join(lines[at:at + 3])          # (a group's options may wrap)
        assert option in block, block
    assert "schema" not in text                       # internal schemas are not options
    for name, _ in OTHER_SCRIPTS:
        assert name in text
        script_help = subprocess.run([sys.executable, "-m", f"snnctl.cli.{name[7:]}"
                                      if name != "snnctl-migrate-checkpoint"
                                      else "snnctl.cli.migrate", "--help"],
                                     capture_output=True, text=True, timeout=120)
        assert script_help.returncode == 0 and "usage:" in script_help.stdout
    job = snnctl(["--cfg", "job", "mode=ppo"], tmp_path).stdout
    assert "name: ppo" in job and "total_timesteps" in job


def test_every_option_of_the_emulator_has_help():
    from snnctl.cli.emulator import build_parser

    parser = build_parser()
    assert parser.description and parser.description.endswith(".")
    missing = [a.dest for a in parser._actions if a.dest != "help" and not a.help]
    assert missing == []


@pytest.mark.parametrize("args, words", [
    (["+stepz=100"], ["stepz", "steps"]),
    (["stepz=100"], ["stepz"]),
    (["controller=lqr_schema"], ["controller=lqr_schema", "allowed", "lqr"]),
    (["plant.rolling_resistanc=0.1"], ["rolling_resistanc", "rolling_resistance"]),
    (["mode=serial", "serial.url=/dev/no_such_port"], ["/dev/no_such_port", "cannot open"]),
])
def test_a_bad_input_is_one_line_exit_2_and_leaves_no_folder(tmp_path, args, words):
    proc = snnctl(SHORT + args + ["hydra.run.dir=runs/x"], tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip()
    assert err.count("\n") == 0 and err.startswith("snnctl: error: "), err
    for w in words:
        assert w in err, err
    assert not (tmp_path / "runs").exists()


def compose(overrides):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from snnctl.cli.schemas import CONF_DIR, build_spec, register_schemas

    register_schemas()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = hydra_compose(config_name="config", overrides=overrides)
    return build_spec(cfg)


@pytest.mark.parametrize("overrides, mode, controller", [
    ([], "sim", "bdm_snn"),
    (["mode=ppo"], "ppo", "ppo"),
    (["mode=serial", "serial.url=loop://"], "serial", "bdm_snn"),
    (["controller=pd"], "sim", "pd"),
    (["controller=lqr", "plant=frictionless"], "sim", "lqr"),
    (["controller.state_space=10"], "sim", "bdm_snn"),
])
def test_every_mode_composes_into_typed_objects(overrides, mode, controller):
    spec = compose(overrides)
    assert spec.mode == mode and spec.controller == controller
    if "plant=frictionless" in overrides:
        assert spec.plant.rolling_resistance == 0 and spec.plant.viscous_friction == 0
    if "controller.state_space=10" in overrides:
        assert spec.task.state_space == 10
    if mode == "serial":
        assert spec.serial.url == "loop://"
    if mode == "ppo":
        assert spec.ppo.total_timesteps > 0


def test_optional_fields_keep_their_type():
    """A ``str | None`` or ``tuple[...] | None`` field is typed in the schema, not Any: a path
    that looks like a number stays a string, and a value of the wrong type fails when the
    config is composed, naming the override."""
    from hydra.errors import ConfigCompositionException

    spec = compose(["checkpoint=123", "train.cache_dir=7"])
    assert spec.checkpoint == "123" and spec.train.cache_dir == "7"
    with pytest.raises(ConfigCompositionException, match="plant.init_pos_m"):
        compose(["plant.init_pos_m=[0.08,abc]"])


def test_sigterm_saves_then_resume_equals_uninterrupted(tmp_path):
    args = ["steps=1500", "progress=none", "checkpoint_every=100", "plots=false",
            "plant.turbulence_rate_hz=1.0", "seed=3"]
    proc = subprocess.Popen([sys.executable, "-m", "snnctl.cli", *args, "hydra.run.dir=cut"],
                            cwd=tmp_path, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    ckpt = tmp_path / "cut" / "checkpoint.pt"
    deadline = time.time() + 120
    while not ckpt.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, (out, err)
    assert "resume=" in err
    metrics = json.loads((tmp_path / "cut" / "metrics.json").read_text())
    assert metrics["completed"] is False
    partial = read_trajectory_csv(tmp_path / "cut" / "trajectory.csv")
    assert 0 < partial["step"].size < 1500

    before = sorted(p.name for p in tmp_path.iterdir())
    snnctl([f"resume={tmp_path / 'cut'}"], tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == before    # no folder of its own
    snnctl(args + ["hydra.run.dir=whole"], tmp_path)
    cut = read_trajectory_csv(tmp_path / "cut" / "trajectory.csv")
    whole = read_trajectory_csv(tmp_path / "whole" / "trajectory.csv")
    assert json.loads((tmp_path / "cut" / "metrics.json").read_text())["completed"] is True
    for col in whole:
        if col != "decision_us":
            np.testing.assert_array_equal(cut[col], whole[col], err_msg=col)
    from snnctl.runs.checkpoint import load_checkpoint

    a = load_checkpoint(tmp_path / "cut")["controller"]
    b = load_checkpoint(tmp_path / "whole")["controller"]
    for name in ("weights",):
        if name in a:
            for k in a[name]:
                np.testing.assert_array_equal(np.asarray(a[name][k]), np.asarray(b[name][k]))


def test_a_run_never_overwrites_another(tmp_path):
    snnctl(SHORT + ["controller=lqr", "hydra.run.dir=same", "plots=false"], tmp_path)
    proc = snnctl(SHORT + ["controller=lqr", "hydra.run.dir=same"], tmp_path, check=False)
    assert proc.returncode != 0 and "already holds a run" in proc.stderr


@pytest.mark.parametrize("launcher", ["basic", "joblib", "submitit_local"])
def test_sweep_2x2_writes_four_complete_folders(tmp_path, launcher):
    args = ["-m", "seed=0,1", "controller=pd,lqr", "steps=1100", "progress=none",
            "plots=false", f"hydra/launcher={launcher}", "hydra.sweep.dir=sweep"]
    if launcher == "joblib":
        args.append("hydra.launcher.n_jobs=2")
    snnctl(args + ["report.out=report"], tmp_path)
    dirs = run_dirs(tmp_path / "sweep")
    assert len(dirs) == 4
    assert "| lqr" in (tmp_path / "sweep" / "report" / "summary.md").read_text()
    seen = set()
    for d in dirs:
        m = json.loads((d / "metrics.json").read_text())
        assert m["completed"] is True
        seen.add((m["seed"], m["controller"]))
    assert seen == {(0, "pd"), (1, "pd"), (0, "lqr"), (1, "lqr")}


def test_preset_of_a_controller_is_its_config_dataclass_with_the_files_values():
    from snnctl.cli.schemas import preset
    from snnctl.snn import BDMSNNConfig

    cfg = preset("controller", "bdm_snn_cartpole")
    assert isinstance(cfg, BDMSNNConfig)
    assert (cfg.tau_elig_steps, cfg.learning_rate, cfg.explore_std) == (50.0, 0.25, 0.15)
    assert preset("controller", "bdm_snn") == BDMSNNConfig()
    with pytest.raises(ValueError, match="'ppo' has no config dataclass.*'bdm_snn'"):
        preset("controller", "ppo")
