"""Checkpoints and models are data, never code.

Every path that reads a file a user names — ``checkpoint=``, ``resume=``, the PPO cache,
``sim2real --checkpoint``, ``snnctl-compare`` — is given a *payload*: a pickle that, if it
were unpickled, would create a marker file. Each must refuse it (or ignore it) without the
marker appearing. Damaged and foreign files get the one-line ``checkpoint PATH: ...`` error,
and no run folder is left behind; a good checkpoint still resumes bit for bit.
"""

from __future__ import annotations

import base64
import contextlib
import copy
import dataclasses
import io
import json
import os
import subprocess
import sys
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import Payload

from snnctl.baselines.ppo_config import MODEL_FILE
from snnctl.baselines.ppo_kind import ppo_cache_path
from snnctl.common import cache_entries, plaindata
from snnctl.common.io import CheckpointError, safe_torch_load
from snnctl.envs import BallOnPlateEnv, DecisionParams, PlantParams
from snnctl.metrics import MetricsParams
from snnctl.physics.state_io import (
    BIT_GENERATORS,
    generator_from_data,
    generator_to_data,
    plate_batch_from_data,
    plate_batch_to_data,
)
from snnctl.runfiles import read_trajectory_csv
from snnctl.runs import checkpoint
from snnctl.runs import session as runner
from snnctl.snn.config import BDMSNNConfig

PLANT = PlantParams(turbulence_rate_hz=1.0)
METRICS = MetricsParams(nperseg=64)
STEPS = 300
"""Steps of the fixture runs (the evaluation window, 150 steps, holds a 64-sample segment)."""
ENV = {**os.environ, "HYDRA_FULL_ERROR": "0", "PYTHONUNBUFFERED": "1"}


def spec(**changes) -> runner.RunSpec:
    base = runner.RunSpec(mode="sim", seed=5, steps=STEPS, plant=PLANT, task=DecisionParams(),
                          controller="bdm_snn", controller_config=BDMSNNConfig(),
                          metrics=METRICS, checkpoint_every=0, progress="none", plots=False,
                          tb_every=0, tb_scalar_every=0)
    return dataclasses.replace(base, **changes)


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """A completed bdm_snn run folder."""
    run_dir = tmp_path_factory.mktemp("good") / "run"
    runner.run(spec(), run_dir)
    return run_dir


@pytest.fixture(scope="module")
def region_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("region") / "run"
    runner.run(spec(controller="region_policy", controller_config=None), run_dir)
    return run_dir


@contextlib.contextmanager
def format_1_names():
    """Pickle as format 1 did: every snnctl class under the module it lived in while snnctl
    wrote format 1 (RunSpec as snnctl.runner.RunSpec, PPOConfig as baselines.ppo.PPOConfig;
    many have moved since)."""
    from snnctl.runs.migrate import LEGACY_MODULES, legacy_globals

    classes = {obj.__qualname__: obj for obj, _ in legacy_globals()
               if isinstance(obj, type) and obj.__qualname__ in LEGACY_MODULES}
    saved = {name: cls.__module__ for name, cls in classes.items()}
    stubs: dict[str, types.ModuleType] = {}
    for name, cls in classes.items():
        module = LEGACY_MODULES[name][-1]   # the last: RunSpec's snnctl.runner
        cls.__module__ = module
        if module not in sys.modules:       # (the pickler imports the module to find it)
            stubs.setdefault(module, types.ModuleType(module))
        if module in stubs:
            setattr(stubs[module], name, cls)
    for module in list(stubs):            # (and their parents: "baselines" of "baselines.ppo")
        parent = module.rpartition(".")[0]
        while parent and parent not in sys.modules and parent not in stubs:
            stubs[parent] = types.ModuleType(parent)
            parent = parent.rpartition(".")[0]
    sys.modules.update(stubs)
    try:
        yield
    finally:
        for name, cls in classes.items():
            cls.__module__ = saved[name]
        for module in stubs:
            del sys.modules[module]


def format_1_spec(spec_obj):
    """``spec_obj`` as format 1 pickled it: without the fields added since (the training
    phase, whose class a format-1 checkpoint cannot name); migration gives them defaults."""
    old = copy.copy(spec_obj)
    vars(old).pop("train", None)
    return old


def payload_checkpoint(folder: Path, marker: Path, legacy: bool = False) -> Path:
    """A run folder whose checkpoint.pt looks like snnctl's and holds a payload."""
    folder.mkdir(parents=True, exist_ok=True)
    if legacy:  # format 1 (a pickled RunSpec) with one more object
        state = {"version": 1, "spec": format_1_spec(spec()), "controller_name": "bdm_snn",
                 "env": Payload(marker)}
    else:
        state = {"format": checkpoint.CHECKPOINT_FORMAT, "version": checkpoint.CHECKPOINT_VERSION,
                 "spec": Payload(marker), "controller_name": "bdm_snn", "step": 0}
    with format_1_names():
        torch.save(state, folder / checkpoint.CHECKPOINT_FILE)
    return folder


def write_v1(ck_dir: Path, out: Path) -> Path:
    """The run state of ``ck_dir``'s checkpoint in format 1: the layout snnctl wrote before
    plain data (the RunSpec, the env's PlateBatch and numpy arrays, pickled)."""
    ck = checkpoint.read_checkpoint(ck_dir)
    env = BallOnPlateEnv(params=ck.spec.plant, decision=ck.spec.task)
    env.set_state(ck.env)
    out.parent.mkdir(parents=True, exist_ok=True)
    with format_1_names():
        torch.save({"version": 1, "spec": format_1_spec(ck.spec), "step": ck.step,
                    "episode": ck.episode,
                    "completed": ck.completed, "controller_name": ck.controller_name,
                    "controller": ck.controller,
                    "env": {"batch": env.batch, "needs_reset": ck.env["needs_reset"]},
                    "obs": ck.obs, "trajectory": ck.trajectory,
                    "config_text": ck.config_text}, out)
    return out


def test_the_payload_is_live(tmp_path):
    """The guard of every test below: unpickling the payload does create its file."""
    marker = tmp_path / "pwned"
    ckpt = payload_checkpoint(tmp_path / "p", marker) / checkpoint.CHECKPOINT_FILE
    torch.load(ckpt, weights_only=False)
    assert marker.exists()


# ---------------------------------------------------------------------------------------
# payloads on every path
@pytest.mark.parametrize("legacy", [False, True])
def test_checkpoint_option_refuses_a_payload_without_running_it(tmp_path, legacy):
    marker = tmp_path / "pwned"
    folder = payload_checkpoint(tmp_path / "evil", marker, legacy)
    with pytest.raises(CheckpointError) as info:
        runner.run(spec(checkpoint=str(folder)), tmp_path / "new")
    assert not marker.exists()
    assert not (tmp_path / "new").exists()
    msg = str(info.value)
    assert msg.startswith(f"checkpoint {folder / checkpoint.CHECKPOINT_FILE}: ") and "\n" not in msg
    assert "refused" in msg and "io.open" in msg


def test_resume_refuses_a_payload_without_running_it(tmp_path):
    marker = tmp_path / "pwned"
    folder = payload_checkpoint(tmp_path / "evil", marker)
    before = sorted(p.name for p in folder.iterdir())
    with pytest.raises(CheckpointError, match="refused: it holds pickled Python objects"):
        runner.resume(folder)
    assert not marker.exists()
    assert sorted(p.name for p in folder.iterdir()) == before


def test_sim2real_refuses_a_payload_without_running_it(tmp_path, capsys):
    from snnctl.cli import sim2real as s2r

    marker = tmp_path / "pwned"
    folder = payload_checkpoint(tmp_path / "evil", marker)
    loose = tmp_path / "model.pt"  # a pickle under another name than checkpoint.pt
    torch.save({"plant": Payload(marker), "state": {}}, loose)
    for given in (folder, loose):
        code = s2r.main(["--checkpoint", str(given), "--run-dir", str(tmp_path / "s2r"),
                         "--url", "loop://"])
        err = capsys.readouterr().err
        assert code == 2
        assert err.count("\n") == 1 and err.startswith("snnctl: error: checkpoint ")
        assert "refused" in err
    assert not marker.exists() and not (tmp_path / "s2r").exists()


# --- PPO models
def small_ppo():
    from snnctl.baselines.ppo import PPOConfig

    return PPOConfig(total_timesteps=128, n_envs=2, n_steps=64, batch_size=64, n_epochs=1,
                     net_arch_pi=(16,), net_arch_vf=(16,))


def ppo_spec(tmp_path: Path) -> runner.RunSpec:
    return spec(controller="ppo", controller_config=None, ppo=small_ppo(),
                ppo_cache_dir=str(tmp_path / "cache"))


def rewritten_zip(data: bytes, replace: dict) -> bytes:
    """The zip ``data`` with the entries of ``replace`` (name -> bytes) put in its place."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
        for name in src.namelist():
            dst.writestr(name, replace.get(name, src.read(name)))
        for name, blob in replace.items():
            if name not in src.namelist():
                dst.writestr(name, blob)
    return out.getvalue()


def untrained_model_bytes(config, tmp_path: Path) -> bytes:
    from snnctl.baselines.ppo import make_model, save_model

    path = save_model(make_model(PLANT, DecisionParams(), config), tmp_path / "m.zip", config)
    return path.read_bytes()


def sb3_payload_data(marker: Path) -> bytes:
    """SB3's ``data`` entry with a cloudpickled payload (SB3's own load would run it)."""
    import cloudpickle

    blob = base64.b64encode(cloudpickle.dumps(Payload(marker))).decode()
    return json.dumps({"policy_class": {":type:": "<class 'type'>",
                                        ":serialized:": blob}}).encode()


def test_sb3s_own_load_would_run_the_data_payload(tmp_path):
    """Why snnctl never calls ``PPO.load``: the guard of the PPO tests below."""
    from stable_baselines3 import PPO

    marker = tmp_path / "pwned"
    doctored = tmp_path / "doctored.zip"
    doctored.write_bytes(rewritten_zip(untrained_model_bytes(small_ppo(), tmp_path),
                                       {"data": sb3_payload_data(marker)}))
    try:
        PPO.load(str(doctored), device="cpu")
    except Exception:  # noqa: BLE001 - the payload ran before whatever failed next
        pass
    assert marker.exists()


def test_ppo_cache_refuses_a_payload_without_running_it(tmp_path):
    from snnctl.baselines.ppo import POLICY_FILE

    marker = tmp_path / "pwned"
    s = ppo_spec(tmp_path)
    cache = ppo_cache_path(s)
    cache.parent.mkdir(parents=True)
    buf = io.BytesIO()
    torch.save({"weight": Payload(marker)}, buf)
    good = untrained_model_bytes(s.ppo, tmp_path)
    # With a record of its hash (as if whoever planted it forged that too: a planted entry
    # without one is never read, tests/test_hostile_models.py), snnctl's reader refuses it.
    cache_entries.write_entry(cache, rewritten_zip(good, {"data": sb3_payload_data(marker),
                                                          POLICY_FILE: buf.getvalue()}))
    with pytest.raises(CheckpointError) as info:
        runner.run(s, tmp_path / "run")
    assert not marker.exists() and not (tmp_path / "run").exists()
    msg = str(info.value)
    assert msg.startswith(f"checkpoint {cache}: {POLICY_FILE}: refused") and "\n" not in msg


def test_ppo_model_data_entry_is_never_read(tmp_path):
    """A cached model (with its hash record) whose SB3 ``data`` entry is a payload loads from
    its weights and record alone: the run completes, the payload never runs, and the run
    folder gets a model written afresh from the weights, not the cached bytes."""
    from snnctl.baselines.ppo import PPOController

    marker = tmp_path / "pwned"
    s = ppo_spec(tmp_path)
    cache = ppo_cache_path(s)
    cache.parent.mkdir(parents=True)
    plain = untrained_model_bytes(s.ppo, tmp_path)
    payload = sb3_payload_data(marker)
    cache_entries.write_entry(cache, rewritten_zip(plain, {"data": payload}))
    runner.run(s, tmp_path / "run")
    assert not marker.exists()
    written = (tmp_path / "run" / MODEL_FILE).read_bytes()
    assert written != cache.read_bytes() and payload not in written
    obs = np.random.default_rng(0).normal(scale=[0.04, 0.04, 0.2, 0.2], size=(16, 4))
    (tmp_path / "plain.zip").write_bytes(plain)
    np.testing.assert_array_equal(PPOController.load(cache).predict(obs),
                                  PPOController.load(tmp_path / "plain.zip").predict(obs))


def test_ppo_model_without_snnctl_record_or_fitting_weights_is_refused(tmp_path):
    from snnctl.baselines.ppo import RECORD_FILE, PPOController, make_model

    config = small_ppo()
    model = make_model(PLANT, DecisionParams(), config)
    model.save(tmp_path / "sb3.zip")  # SB3's own writer: no snnctl record
    with pytest.raises(CheckpointError, match=f"no {RECORD_FILE}"):
        PPOController.load(tmp_path / "sb3.zip")
    obs = np.zeros((3, 4))
    loaded = PPOController.load(tmp_path / "sb3.zip", config=config)  # the run's own config
    np.testing.assert_array_equal(loaded.predict(obs), PPOController(model).predict(obs))
    other = config.replace(net_arch_pi=(8, 8))
    with pytest.raises(CheckpointError, match="do not fit the PPO config"):
        PPOController.load(tmp_path / "sb3.zip", config=other)
    (tmp_path / "cut.zip").write_bytes((tmp_path / "sb3.zip").read_bytes()[:500])
    with pytest.raises(CheckpointError, match="not a readable zip archive"):
        PPOController.load(tmp_path / "cut.zip", config=config)


def test_compare_never_unpickles_a_run_folder(tmp_path, good):
    from snnctl.experiments.compare import compare

    marker = tmp_path / "pwned"
    run = tmp_path / "runs" / "a"
    payload_checkpoint(run, marker)
    for name in ("metrics.json", "trajectory.csv"):
        (run / name).write_bytes((good / name).read_bytes())
    groups, records = compare([tmp_path / "runs"], tmp_path / "report")
    assert [r.status for r in records] == ["ok"] and groups
    assert not marker.exists()


# ---------------------------------------------------------------------------------------
# damaged and foreign files: one line, nothing left behind
def _member_offset(data: bytes) -> int:
    """Offset of a byte in the middle of the largest tensor of a torch archive."""
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename),
                   key=lambda i: i.file_size)
        header = data[info.header_offset:info.header_offset + 30]
        n, m = int.from_bytes(header[26:28], "little"), int.from_bytes(header[28:30], "little")
        return info.header_offset + 30 + n + m + info.file_size // 2


def bad_checkpoint(kind: str, tmp_path: Path, good: Path, region_run: Path):
    """(path given, path named in the error, words the error must hold) of a bad file."""
    raw = (good / checkpoint.CHECKPOINT_FILE).read_bytes()
    folder = tmp_path / kind
    folder.mkdir()
    ckpt = folder / checkpoint.CHECKPOINT_FILE
    if kind == "missing":
        return tmp_path / "nowhere", tmp_path / "nowhere", "no such file"
    if kind == "folder_without_checkpoint":
        return folder, folder, "no checkpoint.pt in this folder"
    if kind == "empty":
        ckpt.write_bytes(b"")
        return folder, ckpt, "empty"
    if kind == "truncated":
        ckpt.write_bytes(raw[:len(raw) // 2])
        return folder, ckpt, "not a zip archive"
    if kind == "foreign_text":
        ckpt.write_text("a shopping list\n" * 50)
        return folder, ckpt, "not a zip archive"
    if kind == "foreign_pt":
        torch.save({"state_dict": {"w": torch.ones(3)}, "epoch": 3}, ckpt)
        return folder, ckpt, "not an snnctl checkpoint"
    if kind == "damaged":
        flipped = bytearray(raw)
        flipped[_member_offset(raw)] ^= 0xFF
        ckpt.write_bytes(bytes(flipped))
        return folder, ckpt, "fails its CRC-32 check"
    data = safe_torch_load(raw, ckpt)
    tree = json.loads(data["json"])
    if kind == "tampered":
        tree["step"] = "many"
        torch.save({**data, "json": json.dumps(tree)}, ckpt)
        return folder, ckpt, "malformed: step: str 'many', expected an integer"
    if kind == "tampered_config":
        tree["spec"]["plant"]["delay_steps"] = -3
        torch.save({**data, "json": json.dumps(tree)}, ckpt)
        return folder, ckpt, "malformed: spec.plant: delay_steps=-3"
    if kind == "tampered_tensor_ref":
        tree["obs"][plaindata.TENSOR_REF][1] = 10 ** 9
        torch.save({**data, "json": json.dumps(tree)}, ckpt)
        return folder, ckpt, "does not name a part of a tensor buffer"
    if kind == "newer_version":
        data["version"] = checkpoint.CHECKPOINT_VERSION + 1
        torch.save(data, ckpt)
        return folder, ckpt, "is newer than this snnctl reads"
    if kind == "version_1":
        write_v1(good, ckpt)
        return folder, ckpt, "format version 1 (pickled Python objects)"
    if kind == "other_controller":
        ckpt.write_bytes((region_run / checkpoint.CHECKPOINT_FILE).read_bytes())
        return folder, ckpt, "holds a 'region_policy' controller, not 'bdm_snn'"
    raise AssertionError(kind)


BAD = ["missing", "folder_without_checkpoint", "empty", "truncated", "foreign_text",
       "foreign_pt", "damaged", "tampered", "tampered_config", "tampered_tensor_ref",
       "newer_version", "version_1", "other_controller"]


def assert_one_line(exc: BaseException, path: Path, words: str) -> None:
    msg = str(exc)
    assert isinstance(exc, CheckpointError) and isinstance(exc, ValueError)
    assert msg.startswith(f"checkpoint {path}: "), msg
    assert words in msg and "\n" not in msg, msg


@pytest.mark.parametrize("kind", BAD)
def test_bad_checkpoint_option_is_refused_before_the_run_folder_exists(kind, tmp_path, good,
                                                                      region_run):
    given, named, words = bad_checkpoint(kind, tmp_path, good, region_run)
    with pytest.raises(CheckpointError) as info:
        runner.run(spec(checkpoint=str(given)), tmp_path / "new")
    assert_one_line(info.value, named, words)
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("kind", [k for k in BAD if k != "other_controller"])
def test_bad_resume_is_refused_and_writes_nothing(kind, tmp_path, good, region_run):
    given, named, words = bad_checkpoint(kind, tmp_path, good, region_run)
    before = sorted(p.name for p in given.iterdir()) if given.is_dir() else None
    with pytest.raises(CheckpointError) as info:
        runner.resume(given)
    assert_one_line(info.value, named, words)
    if before is not None:
        assert sorted(p.name for p in given.iterdir()) == before


@pytest.mark.parametrize("kind", ["truncated", "foreign_pt", "damaged", "version_1"])
def test_bad_sim2real_checkpoint_is_refused(kind, tmp_path, good, region_run):
    from snnctl.runs.session import load_trained

    given, named, words = bad_checkpoint(kind, tmp_path, good, region_run)
    with pytest.raises(CheckpointError) as info:
        load_trained(str(given), "bdm_snn")
    assert_one_line(info.value, named, words)


def test_controller_state_that_does_not_fit_is_a_checkpoint_error(tmp_path, good):
    ck = checkpoint.read_checkpoint(good)
    network = dict(ck.controller["network"])
    name = next(k for k in network if k.endswith(".weight"))
    network[name] = torch.zeros(7, 7)
    bad = dataclasses.replace(ck, controller={**ck.controller, "network": network})
    checkpoint.save_checkpoint(tmp_path / "x" / checkpoint.CHECKPOINT_FILE, bad)
    with pytest.raises(CheckpointError) as info:
        runner.run(spec(checkpoint=str(tmp_path / "x")), tmp_path / "new")
    assert_one_line(info.value, tmp_path / "x" / checkpoint.CHECKPOINT_FILE,
                    "its controller state does not fit this bdm_snn controller")
    assert not (tmp_path / "new").exists()


def test_env_state_that_does_not_fit_is_a_checkpoint_error(tmp_path, good):
    ck = checkpoint.read_checkpoint(good)
    env = {**ck.env, "batch": {**ck.env["batch"], "pos_meas": torch.zeros(3, 2)}}
    bad = dataclasses.replace(ck, env=env, completed=False,
                              spec=dataclasses.replace(ck.spec, steps=STEPS + 10))
    folder = tmp_path / "x"
    checkpoint.save_checkpoint(folder / checkpoint.CHECKPOINT_FILE, bad)
    with pytest.raises(CheckpointError) as info:
        runner.resume(folder)
    assert_one_line(info.value, folder / checkpoint.CHECKPOINT_FILE,
                    "its env state does not fit this run's env: env state pos_meas: float32 "
                    "(3, 2), expected float64 (1, 2)")
    assert sorted(p.name for p in folder.iterdir()) == [checkpoint.CHECKPOINT_FILE]


# --- the command line
def snnctl(args, cwd: Path):
    return subprocess.run([sys.executable, "-m", "snnctl.cli", *args], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=240)


@pytest.mark.parametrize("option", ["checkpoint", "resume"])
def test_cli_refuses_a_payload_in_one_line_and_leaves_no_run_folder(option, tmp_path):
    marker = tmp_path / "pwned"
    folder = payload_checkpoint(tmp_path / "evil", marker)
    settings = ["steps=300", "eval.nperseg=64"] if option == "checkpoint" else []
    proc = snnctl([f"{option}={folder}", *settings, "progress=none"], tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"snnctl: error: checkpoint {folder / 'checkpoint.pt'}: ")
    assert not marker.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evil"]  # no runs/ left behind


def test_cli_refuses_a_truncated_checkpoint_and_keeps_other_folders(tmp_path, good):
    raw = (good / checkpoint.CHECKPOINT_FILE).read_bytes()
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / checkpoint.CHECKPOINT_FILE).write_bytes(raw[:len(raw) // 3])
    (tmp_path / "runs" / "keep").mkdir(parents=True)  # a folder the failed run must not touch
    proc = snnctl([f"checkpoint={tmp_path / 'cut'}", "hydra.run.dir=runs/new", "steps=300",
                   "eval.nperseg=64"],
                  tmp_path)
    assert proc.returncode == 2 and "not a zip archive" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["keep"]


# ---------------------------------------------------------------------------------------
# good checkpoints: resume bit for bit, also from a migrated format-1 file
def _flat_tensors(state, prefix=""):
    out = {}
    for k, v in state.items():
        if isinstance(v, dict):
            out.update(_flat_tensors(v, f"{prefix}{k}."))
        elif isinstance(v, torch.Tensor):
            out[prefix + k] = v
    return out


@pytest.mark.parametrize("via", ["format_2", "migrated_format_1"])
def test_resume_from_a_good_checkpoint_is_bit_exact(via, tmp_path):
    """Run 300 steps, declare them the first part of a 600-step run, resume: the result equals
    an uninterrupted 600-step run bit for bit (trajectory, weights, rule state, streams)."""
    from snnctl.runs.migrate import migrate_checkpoint

    cut = tmp_path / "cut"
    runner.run(spec(), cut)
    ck = checkpoint.read_checkpoint(cut)
    longer = dataclasses.replace(ck, spec=dataclasses.replace(ck.spec, steps=2 * STEPS),
                                 completed=False)
    checkpoint.save_checkpoint(cut / checkpoint.CHECKPOINT_FILE, longer)
    if via == "migrated_format_1":
        legacy = write_v1(cut, tmp_path / "v1" / checkpoint.CHECKPOINT_FILE)
        with pytest.raises(CheckpointError, match="snnctl-migrate-checkpoint"):
            checkpoint.read_checkpoint(legacy)
        (cut / checkpoint.CHECKPOINT_FILE).unlink()
        migrate_checkpoint(legacy, cut / checkpoint.CHECKPOINT_FILE)
    runner.resume(cut)
    runner.run(spec(steps=2 * STEPS), tmp_path / "whole")
    a = read_trajectory_csv(cut / "trajectory.csv")
    b = read_trajectory_csv(tmp_path / "whole" / "trajectory.csv")
    assert a["step"].size == 2 * STEPS
    for col in b:
        if col != "decision_us":
            np.testing.assert_array_equal(a[col], b[col], err_msg=col)
    ca, cb = checkpoint.read_checkpoint(cut), checkpoint.read_checkpoint(tmp_path / "whole")
    wa, wb = _flat_tensors(ca.controller), _flat_tensors(cb.controller)
    assert wa.keys() == wb.keys() and len(wa) > 10
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    ea, eb = _flat_tensors(ca.env), _flat_tensors(cb.env)
    for k in eb:
        assert torch.equal(ea[k], eb[k]), k
    assert ca.env["batch"]["noise"]["generators"] == cb.env["batch"]["noise"]["generators"]


def test_checkpoint_file_is_plain_data(good):
    """Nothing in the file names a class or function; torch's own check agrees."""
    path = good / checkpoint.CHECKPOINT_FILE
    assert torch.serialization.get_unsafe_globals_in_checkpoint(path) == []
    data = torch.load(path, weights_only=True)
    assert sorted(data) == sorted(checkpoint.CHECKPOINT_KEYS)
    assert data["format"] == checkpoint.CHECKPOINT_FORMAT
    assert data["version"] == checkpoint.CHECKPOINT_VERSION
    assert all(isinstance(t, torch.Tensor) for t in data["tensors"].values())
    tree = json.loads(data["json"])
    assert tree["spec"][plaindata.TAG] == "RunSpec"
    assert tree["spec"]["controller_config"][plaindata.TAG] == "BDMSNNConfig"


def test_migration_refuses_what_is_not_a_format_1_snnctl_checkpoint(tmp_path, good):
    from snnctl.runs.migrate import migrate_checkpoint

    marker = tmp_path / "pwned"
    evil = payload_checkpoint(tmp_path / "evil", marker)
    with pytest.raises(CheckpointError, match="names no snnctl.runner.RunSpec"):
        migrate_checkpoint(evil, tmp_path / "out.pt")
    # A format-1 checkpoint with one more global is refused before unpickling.
    v1 = write_v1(good, tmp_path / "v1.pt")
    with format_1_names():
        state = torch.load(v1, weights_only=False)
        state["extra"] = Payload(marker)
        torch.save(state, tmp_path / "v1_evil.pt")
    with pytest.raises(CheckpointError, match=r"it names \['io.open'\]"):
        migrate_checkpoint(tmp_path / "v1_evil.pt", tmp_path / "out.pt")
    assert not marker.exists() and not (tmp_path / "out.pt").exists()
    with pytest.raises(CheckpointError, match="already plain data"):
        migrate_checkpoint(good, tmp_path / "out.pt")
    with pytest.raises(ValueError, match="exists"):
        migrate_checkpoint(v1, v1)


def test_migration_command_warns_converts_and_the_result_loads(tmp_path, good):
    v1 = write_v1(good, tmp_path / "old.pt")
    proc = subprocess.run([sys.executable, "-m", "snnctl.cli.migrate", str(v1),
                           str(tmp_path / "new.pt")], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "WARNING" in proc.stderr and "trust" in proc.stderr
    old, new = checkpoint.read_checkpoint(good), checkpoint.read_checkpoint(tmp_path / "new.pt")
    assert new.spec == old.spec and repr(new.spec) == repr(old.spec)
    assert new.step == old.step and new.completed == old.completed
    for k in old.trajectory:
        np.testing.assert_array_equal(new.trajectory[k], old.trajectory[k])


# ---------------------------------------------------------------------------------------
# the codec and the env state
def test_plain_data_codec_round_trips_every_config():
    from snnctl.baselines.classical import LQRConfig
    from snnctl.baselines.ppo import PPOConfig
    from snnctl.hardware.config import SerialConfig

    s = spec(plant=PlantParams(init_pos_m=(0.08, -0.06), delay_steps=3), mode="serial",
             controller="lqr", controller_config=LQRConfig(), serial=SerialConfig(url="loop://"),
             ppo=PPOConfig(net_arch_pi=(32, 32)), checkpoint="somewhere")
    back = plaindata.from_plain(stored_round_trip(s), runner.RunSpec)
    assert back == s and repr(back) == repr(s)
    assert isinstance(back.plant.init_pos_m, tuple) and isinstance(back.serial, SerialConfig)
    as_json = json.loads(json.dumps(plaindata.to_plain(s.ppo)))  # tuples become lists
    assert plaindata.from_plain(as_json, PPOConfig) == s.ppo


@pytest.mark.parametrize("change, words", [
    (lambda d: d.update(steps="5000"), "steps: str '5000', expected an integer"),
    (lambda d: d["plant"].update(nonlinear=1), "plant.nonlinear: int 1, expected a bool"),
    (lambda d: d.update(extra=1), "unknown field(s) ['extra'] for RunSpec"),
    (lambda d: d["metrics"].update({plaindata.TAG: "PlantParams"}),
     "metrics: holds a 'PlantParams', expected a MetricsParams"),
    (lambda d: d["controller_config"].update({plaindata.TAG: "os.system"}),
     "controller_config: __dataclass__='os.system' is not a known dataclass"),
    (lambda d: d["plant"].update(init_pos_m=[0.1]), "plant.init_pos_m: 1 items, expected 2"),
])
def test_plain_data_that_does_not_fit_its_type_names_where(change, words):
    data = plaindata.to_plain(spec())
    change(data)
    with pytest.raises(plaindata.PlainDataError) as info:
        plaindata.from_plain(data, runner.RunSpec, "spec")
    assert words in str(info.value)


def test_to_plain_refuses_objects_that_are_not_plain_data():
    @dataclasses.dataclass
    class Unregistered:
        x: int = 1

    with pytest.raises(plaindata.PlainDataError, match="not registered"):
        plaindata.to_plain({"a": Unregistered()})
    with pytest.raises(plaindata.PlainDataError, match="is not plain data"):
        plaindata.to_plain({"a": object()})


def stored_round_trip(tree):
    """``tree`` through a checkpoint's storage: packed, JSON, torch.save, weights_only."""
    buf = io.BytesIO()
    torch.save(plaindata.to_stored(plaindata.to_plain(tree)), buf)
    return plaindata.from_stored(torch.load(io.BytesIO(buf.getvalue()), weights_only=True))


@pytest.mark.parametrize("name", sorted(BIT_GENERATORS))
def test_generator_state_round_trips_through_the_stored_form(name):
    gen = np.random.Generator(BIT_GENERATORS[name](1234))
    gen.standard_normal(7)
    back = generator_from_data(stored_round_trip(generator_to_data(gen)))
    np.testing.assert_array_equal(back.standard_normal(50), gen.standard_normal(50))


def test_env_state_round_trips_through_weights_only_bit_for_bit():
    env = BallOnPlateEnv(params=PLANT)
    env.reset(seed=9)
    actions = np.random.default_rng(2).uniform(-1, 1, size=(400, 2)).astype(np.float32)
    for a in actions[:150]:
        if env.step(a)[2]:
            env.reset()
    other = BallOnPlateEnv(params=PLANT)
    other.reset(seed=123)
    other.set_state(stored_round_trip(env.get_state()))
    for a in actions[150:]:
        x, y = env.step(a), other.step(a)
        np.testing.assert_array_equal(x[0], y[0])
        assert x[2] == y[2]
        if x[2]:
            np.testing.assert_array_equal(env.reset()[0], other.reset()[0])


def test_env_state_is_a_snapshot_and_rejects_what_does_not_fit():
    batch = BallOnPlateEnv(params=PLANT).batch
    data = plate_batch_to_data(batch)
    batch.steps += 5  # the saved data does not follow the live batch
    assert int(data["steps"][0]) == 0
    restored = plate_batch_from_data(data, PLANT, DecisionParams())
    restored.steps += 1
    assert int(data["steps"][0]) == 0  # nor does the restored batch share memory with it
    other_delay = PlantParams(turbulence_rate_hz=1.0, delay_steps=PLANT.delay_steps + 1)
    with pytest.raises(ValueError, match="state.cmd_queue_rad"):
        plate_batch_from_data(data, other_delay, DecisionParams())
    bad = {**data, "noise": {**data["noise"], "generators": [{"bit_generator": "os.system"}]}}
    with pytest.raises(ValueError, match="bit_generator='os.system' is not one of"):
        plate_batch_from_data(bad, PLANT, DecisionParams())


def test_a_format_1_checkpoint_naming_the_old_ppo_config_migrates(tmp_path):
    """PPOConfig moved from baselines.ppo to baselines.ppo_config (now snnctl.baselines); a
    format-1 checkpoint that pickled it under the old name still migrates, with the same
    config."""
    from snnctl.baselines.ppo_config import PPOConfig
    from snnctl.runs.migrate import migrate_checkpoint

    cut = tmp_path / "cut"
    runner.run(spec(), cut)
    ck = checkpoint.read_checkpoint(cut)
    ppo = PPOConfig(n_envs=4, learning_rate=1e-4)
    checkpoint.save_checkpoint(cut / checkpoint.CHECKPOINT_FILE,
                               dataclasses.replace(ck, spec=dataclasses.replace(ck.spec, ppo=ppo)))
    legacy = write_v1(cut, tmp_path / "v1" / checkpoint.CHECKPOINT_FILE)
    out = tmp_path / "out" / checkpoint.CHECKPOINT_FILE
    migrate_checkpoint(legacy, out)
    assert checkpoint.read_checkpoint(out).spec.ppo == ppo
