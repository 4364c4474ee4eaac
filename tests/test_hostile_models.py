"""Hostile model zips, checkpoints, configs and cache entries: small inputs never exhaust
memory, and no foreign byte is used or passed on.

Each test crafts the file or value an attacker would: a model record asking for a huge
network (refused by the config's validation before any torch module exists), huge
``n_envs`` (one line, exit 2), zip bombs and lying zip headers (refused from the directory,
or stopped by the streamed read's hard limit), unknown members (refused by name), cache
entries snnctl did not write (ignored, retrained, never copied), and a cached model
(re-serialised from its weights: the run's ``ppo_model.zip`` is snnctl's own bytes).
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import Payload

from snnctl.baselines import ppo_config
from snnctl.baselines.ppo_config import MODEL_FILE, PPOConfig
from snnctl.baselines.ppo_kind import ppo_cache_path
from snnctl.common import cache_entries, safezip
from snnctl.common.io import CheckpointError, TorchArchiveLimits, safe_torch_load
from snnctl.envs import DecisionParams, PlantParams
from snnctl.metrics import MetricsParams
from snnctl.runfiles import RASTERS_FILE, read_rasters, write_rasters
from snnctl.runs import checkpoint
from snnctl.runs import session as runner
from snnctl.snn.config import BDMSNNConfig

PLANT = PlantParams()
SMALL = PPOConfig(total_timesteps=128, n_envs=2, n_steps=64, batch_size=64, n_epochs=1,
                  net_arch_pi=(16,), net_arch_vf=(16,))
"""A PPO config that trains in a second or two."""
MIB = 1 << 20
ENV = {**os.environ, "HYDRA_FULL_ERROR": "0", "PYTHONUNBUFFERED": "1"}


def run_spec(tmp_path: Path, **changes) -> runner.RunSpec:
    base = runner.RunSpec(mode="sim", seed=5, steps=200, plant=PLANT, task=DecisionParams(),
                          controller="ppo", controller_config=None, ppo=SMALL,
                          ppo_cache_dir=str(tmp_path / "cache"),
                          metrics=MetricsParams(nperseg=64), checkpoint_every=0,
                          progress="none", plots=False, tb_every=0, tb_scalar_every=0)
    return dataclasses.replace(base, **changes)


@pytest.fixture(scope="module")
def model_bytes(tmp_path_factory) -> bytes:
    """An untrained model of :data:`SMALL`, saved by snnctl."""
    from snnctl.baselines.ppo import make_model, save_model

    folder = tmp_path_factory.mktemp("model")
    return save_model(make_model(PLANT, DecisionParams(), SMALL, seeded=False),
                      folder / MODEL_FILE, SMALL).read_bytes()


@pytest.fixture(scope="module")
def good_checkpoint(tmp_path_factory) -> Path:
    """The checkpoint.pt of a short completed bdm_snn run."""
    run_dir = tmp_path_factory.mktemp("good") / "run"
    runner.run(run_spec(run_dir, controller="bdm_snn", controller_config=BDMSNNConfig(),
                        ppo=None, ppo_cache_dir=None, steps=150), run_dir)
    return run_dir / checkpoint.CHECKPOINT_FILE


def rewritten(data: bytes, replace: dict[str, bytes] | None = None,
              compress: int = zipfile.ZIP_STORED) -> bytes:
    """The zip ``data`` with the members of ``replace`` (name -> bytes) put in or added."""
    replace = replace or {}
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
        for name in src.namelist():
            dst.writestr(name, replace.get(name, src.read(name)), compress_type=compress)
        for name, blob in replace.items():
            if name not in src.namelist():
                dst.writestr(name, blob, compress_type=compress)
    return out.getvalue()


def with_zeros_member(data: bytes, name: str, size: int) -> bytes:
    """The zip ``data`` with a member ``name`` (replaced or added) of ``size`` zero bytes,
    deflated, written 1 MiB at a time (the test never holds it inflated)."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.namelist():
            if item != name:
                dst.writestr(item, src.read(item))
        info = zipfile.ZipInfo(name)
        info.compress_type = zipfile.ZIP_DEFLATED
        with dst.open(info, "w") as f:
            for _ in range(size // MIB):
                f.write(bytes(MIB))
    return out.getvalue()


def deflated_member(data: bytes, name: str, blob: bytes) -> bytes:
    """The zip ``data`` with member ``name`` (replaced or added) deflated."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.namelist():
            if item != name:
                dst.writestr(item, src.read(item))
        dst.writestr(name, blob, compress_type=zipfile.ZIP_DEFLATED)
    return out.getvalue()


def declare_size(data: bytes, name: str, size: int) -> bytes:
    """The zip ``data`` whose headers (local and central) say member ``name`` inflates to
    ``size`` bytes: a lying header."""
    out = bytearray(data)
    info = zipfile.ZipFile(io.BytesIO(data)).getinfo(name)
    struct.pack_into("<I", out, info.header_offset + 22, size)
    eocd = data.rfind(b"PK\x05\x06")
    (count,) = struct.unpack_from("<H", data, eocd + 10)
    (at,) = struct.unpack_from("<I", data, eocd + 16)
    for _ in range(count):
        n, m, k = struct.unpack_from("<HHH", data, at + 28)
        if data[at + 46:at + 46 + n].decode() == name:
            struct.pack_into("<I", out, at + 24, size)
        at += 46 + n + m + k
    return bytes(out)


def with_record(data: bytes, **ppo_changes) -> bytes:
    """The model zip ``data`` whose snnctl record's PPO config has ``ppo_changes``."""
    from snnctl.baselines.ppo import RECORD_FILE

    record = json.loads(zipfile.ZipFile(io.BytesIO(data)).read(RECORD_FILE))
    record["ppo"].update(ppo_changes)
    return rewritten(data, {RECORD_FILE: json.dumps(record).encode()})


@pytest.fixture
def no_modules_built(monkeypatch):
    """Fail the test if a policy, a PPO model or any torch layer is built."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    import snnctl.baselines.ppo as ppo

    def built(*args, **kwargs):
        raise AssertionError("a torch module was built before the sizes were checked")

    monkeypatch.setattr(ActorCriticPolicy, "__init__", built)
    monkeypatch.setattr(torch.nn.Linear, "__init__", built)
    monkeypatch.setattr(ppo, "make_model", built)


@pytest.fixture
def no_sb3_load(monkeypatch):
    """Fail the test if SB3's own (unpickling) loader is called."""
    from stable_baselines3 import PPO

    def unpickling(*args, **kwargs):
        raise AssertionError("PPO.load unpickles; snnctl must never call it")

    monkeypatch.setattr(PPO, "load", unpickling)


@pytest.fixture
def decompressed(monkeypatch) -> dict[str, int]:
    """Bytes read so far of each zip member, by name (:mod:`zipfile`'s streamed reader)."""
    sizes: dict[str, int] = {}
    original = zipfile.ZipExtFile.read

    def counting(self, n=-1):
        out = original(self, n)
        sizes[self.name] = sizes.get(self.name, 0) + len(out)
        return out

    monkeypatch.setattr(zipfile.ZipExtFile, "read", counting)
    return sizes


@pytest.fixture
def inflated(monkeypatch) -> list[int]:
    """Bytes that came out of every deflate decompressor, in one counter (``[n]``)."""
    import zlib

    total = [0]
    original = zlib.decompressobj

    class Counting:
        def __init__(self, *args):
            self._d = original(*args)

        def decompress(self, data, max_length=0):
            out = self._d.decompress(data, max_length)
            total[0] += len(out)
            return out

        def __getattr__(self, name):
            return getattr(self._d, name)

    monkeypatch.setattr(zlib, "decompressobj", Counting)
    return total


def assert_one_line(exc: BaseException, path: Path, *words: str) -> None:
    msg = str(exc)
    assert msg.startswith(f"checkpoint {path}: ") and "\n" not in msg, msg
    for w in words:
        assert w in msg, msg


# ---------------------------------------------------------------------------------------
# sizes are checked before anything is allocated
@pytest.mark.parametrize("widths", [[12000, 12000], [100000, 100000]])
def test_a_huge_network_in_a_model_record_is_refused_before_any_module_is_built(
        widths, tmp_path, model_bytes, no_modules_built):
    from snnctl.baselines.ppo import PPOController

    path = tmp_path / "huge.zip"
    path.write_bytes(with_record(model_bytes, net_arch_pi=widths, net_arch_vf=widths))
    assert path.stat().st_size < 200_000        # a small file
    with pytest.raises(CheckpointError) as info:
        PPOController.load(path)
    assert_one_line(info.value, path, f"net_arch_pi={widths}",
                    f"[1, {ppo_config.MAX_LAYER_WIDTH}]")
    with pytest.raises(CheckpointError) as info:    # handed in to a run: no folder either
        runner.run(run_spec(tmp_path, checkpoint=str(path)), tmp_path / "run")
    assert_one_line(info.value, path, "net_arch_pi")
    assert not (tmp_path / "run").exists()


def test_too_many_parameters_in_a_model_record_are_refused_before_any_module_is_built(
        tmp_path, model_bytes, no_modules_built):
    from snnctl.baselines.ppo import PPOController

    path = tmp_path / "deep.zip"
    path.write_bytes(with_record(model_bytes, net_arch_pi=[4096] * 3))
    with pytest.raises(CheckpointError) as info:
        PPOController.load(path)
    assert_one_line(info.value, path, "parameters", str(ppo_config.MAX_PARAMETERS))


@pytest.mark.parametrize("changes, words", [
    ({"n_envs": 2_000_000}, f"n_envs=2000000 is too large: at most {ppo_config.MAX_N_ENVS}"),
    ({"n_steps": 1 << 21, "batch_size": 64}, "n_steps=2097152 is too large"),
    ({"n_envs": 1024, "n_steps": 2048, "batch_size": 64}, "n_steps*n_envs=2048*1024"),
    ({"batch_size": 1 << 21}, "batch_size=2097152 is too large"),
    ({"total_timesteps": 10 ** 12}, "total_timesteps=1000000000000 is too large"),
    ({"torch_threads": 100_000}, "torch_threads=100000 is too large"),
    ({"net_arch_pi": (64,) * 9}, f"at most {ppo_config.MAX_LAYERS} are allowed"),
    ({"net_arch_vf": (100_000,)}, "net_arch_vf=[100000]: layer sizes must be integers"),
    ({"net_arch_pi": (True, 3)}, "net_arch_pi=[True, 3]"),
    ({"net_arch_pi": (2048, 2048)}, "parameters: at most 4000000 are allowed"),
])
def test_every_size_limit_is_a_one_line_value_error(changes, words):
    with pytest.raises(ValueError) as info:
        PPOConfig(**changes)
    assert words in str(info.value) and "\n" not in str(info.value), str(info.value)


def test_the_parameter_count_is_the_policys(model_bytes):
    from snnctl.baselines.ppo import make_model

    for pi, vf in [((16,), (16,)), ((64, 64), (64, 64)), ((), (8, 8, 8))]:
        config = SMALL.replace(net_arch_pi=pi, net_arch_vf=vf)
        policy = make_model(PLANT, DecisionParams(), config, seeded=False).policy
        assert ppo_config.parameter_count(pi, vf) == sum(p.numel() for p in policy.parameters())


def test_cli_refuses_two_million_envs_in_one_line_with_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "snnctl.cli", "mode=ppo",
                           "ppo.n_envs=2000000"], cwd=tmp_path, env=ENV, capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0] == (f"snnctl: error: ppo: n_envs=2000000 is too large: at most "
                        f"{ppo_config.MAX_N_ENVS} is allowed")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------
# zip members: checked from the directory, read within a hard limit
def test_a_zip_bomb_policy_is_refused_from_the_directory_without_inflating_it(
        tmp_path, model_bytes, decompressed):
    from snnctl.baselines.ppo import MODEL_MEMBER_BYTES, POLICY_FILE, PPOController

    size = 64 * MIB                         # past the policy's limit (~33 MB), ~64 kB deflated
    assert size > MODEL_MEMBER_BYTES[POLICY_FILE]
    path = tmp_path / "bomb.zip"
    path.write_bytes(with_zeros_member(model_bytes, POLICY_FILE, size))
    assert path.stat().st_size < 2 * MIB
    decompressed.clear()
    with pytest.raises(CheckpointError) as info:
        PPOController.load(path)
    assert_one_line(info.value, path, f"member '{POLICY_FILE}' declares {size} bytes")
    assert decompressed == {}


def test_a_high_ratio_member_within_its_size_is_refused_as_a_bomb(tmp_path, model_bytes,
                                                                 decompressed):
    from snnctl.baselines.ppo import POLICY_FILE, PPOController

    path = tmp_path / "ratio.zip"
    path.write_bytes(with_zeros_member(model_bytes, POLICY_FILE, 16 * MIB))
    decompressed.clear()
    with pytest.raises(CheckpointError) as info:
        PPOController.load(path)
    assert_one_line(info.value, path, f"ratio over {safezip.MAX_COMPRESSION_RATIO}",
                    "zip bomb")
    assert decompressed == {}


def test_a_policy_larger_than_its_config_needs_is_refused_before_reading(tmp_path,
                                                                        model_bytes,
                                                                        decompressed):
    from snnctl.baselines.ppo import POLICY_FILE, PPOController, policy_bytes_limit

    limit = policy_bytes_limit(SMALL)
    path = tmp_path / "fat.zip"
    path.write_bytes(rewritten(model_bytes, {POLICY_FILE: os.urandom(limit + 1)}))
    decompressed.clear()
    with pytest.raises(CheckpointError) as info:
        PPOController.load(path)
    assert_one_line(info.value, path, f"need at most {limit}")
    assert POLICY_FILE not in decompressed        # (only the record was read)


def test_a_lying_header_cannot_make_a_member_inflate_past_it(tmp_path, model_bytes,
                                                            inflated):
    """The directory says 1000 bytes; the deflated stream holds 8 MiB of zeros."""
    from snnctl.baselines.ppo import POLICY_FILE, PPOController

    path = tmp_path / "liar.zip"
    path.write_bytes(declare_size(with_zeros_member(model_bytes, POLICY_FILE, 8 * MIB),
                                  POLICY_FILE, 1000))
    inflated[0] = 0
    with pytest.raises(CheckpointError) as info:
        PPOController.load(path)
    assert_one_line(info.value, path, "not a readable zip archive", "Bad CRC-32")
    assert 0 < inflated[0] <= 1000 + safezip.READ_CHUNK_BYTES


def test_the_streamed_read_stops_at_its_limit_whatever_was_declared(model_bytes,
                                                                   decompressed, inflated):
    """:func:`safezip.read_member`'s hard limit on its own (the directory check bypassed):
    a member of 8 MiB read with a 1 MiB limit stops after at most limit + one chunk."""
    archive = zipfile.ZipFile(io.BytesIO(with_zeros_member(model_bytes, "policy.pth",
                                                           8 * MIB)))
    decompressed.clear()
    inflated[0] = 0
    with pytest.raises(safezip.ZipRefused, match="inflates past 1048576 bytes"):
        safezip.read_member(archive, "policy.pth", MIB)
    assert decompressed["policy.pth"] <= MIB + safezip.READ_CHUNK_BYTES
    assert inflated[0] <= MIB + safezip.READ_CHUNK_BYTES


@pytest.mark.parametrize("member", ["evil.bin", "data/../../x", "policy.pth.bak"])
def test_an_extra_unknown_member_of_a_model_is_refused_by_name(member, tmp_path, model_bytes,
                                                               no_modules_built):
    from snnctl.baselines.ppo import PPOController

    path = tmp_path / "extra.zip"
    path.write_bytes(declare_size(deflated_member(model_bytes, member, b"\0" * 1000), member,
                                  1 << 30))      # "a 1 GiB deflated member"
    with pytest.raises(CheckpointError) as info:
        PPOController.load(path)
    assert_one_line(info.value, path, f"unknown member {member!r}")


def test_an_oversized_sb3_data_member_is_refused(tmp_path, model_bytes, decompressed):
    from snnctl.baselines.ppo import SB3_DATA_BYTES, PPOController

    path = tmp_path / "data.zip"
    path.write_bytes(with_zeros_member(model_bytes, "data", 8 * MIB))
    decompressed.clear()
    with pytest.raises(CheckpointError) as info:
        PPOController.load(path)
    assert_one_line(info.value, path, f"at most {SB3_DATA_BYTES}")
    assert decompressed == {}


def test_a_model_file_past_its_size_is_refused_before_it_is_read(tmp_path, monkeypatch):
    import snnctl.baselines.ppo as ppo

    path = tmp_path / "big.zip"
    path.write_bytes(bytes(4096))
    monkeypatch.setattr(ppo, "MAX_MODEL_FILE_BYTES", 1000)
    with pytest.raises(CheckpointError) as info:
        ppo.PPOController.load(path)
    assert_one_line(info.value, path, "is 4096 bytes; files of at most 1000 bytes")


# --- torch checkpoints (.pt: zips too)
@pytest.fixture
def no_torch_load(monkeypatch):
    def loading(*args, **kwargs):
        raise AssertionError("torch.load ran before the archive was checked")

    monkeypatch.setattr(torch, "load", loading)


def test_a_checkpoint_with_an_extra_member_is_refused_before_torch_load(
        tmp_path, good_checkpoint, no_torch_load):
    folder = tmp_path / "extra"
    folder.mkdir()
    path = folder / checkpoint.CHECKPOINT_FILE
    path.write_bytes(rewritten(good_checkpoint.read_bytes(), {"archive/extra.bin": b"x" * 10}))
    with pytest.raises(CheckpointError) as info:
        runner.run(run_spec(tmp_path, controller="bdm_snn", controller_config=BDMSNNConfig(),
                            ppo=None, checkpoint=str(folder)), tmp_path / "run")
    assert_one_line(info.value, path, "unknown member 'archive/extra.bin'")
    assert not (tmp_path / "run").exists()


def test_a_compressed_gigabyte_section_of_a_checkpoint_is_refused_before_torch_load(
        tmp_path, good_checkpoint, no_torch_load, decompressed):
    path = tmp_path / checkpoint.CHECKPOINT_FILE
    path.write_bytes(declare_size(deflated_member(good_checkpoint.read_bytes(),
                                                  "archive/data/9", bytes(1000)),
                                  "archive/data/9", 1 << 30))
    decompressed.clear()
    with pytest.raises(CheckpointError) as info:
        checkpoint.read_checkpoint(path)
    assert_one_line(info.value, path, "'archive/data/9' uses compression method 8",
                    "stored members only")
    assert decompressed == {}


def test_an_oversized_checkpoint_section_is_refused_before_torch_load(
        tmp_path, good_checkpoint, no_torch_load, monkeypatch):
    monkeypatch.setattr(checkpoint, "CHECKPOINT_LIMITS", TorchArchiveLimits(
        max_pickle_bytes=1000, max_tensor_bytes=checkpoint.MAX_CHECKPOINT_BYTES))
    with pytest.raises(CheckpointError) as info:
        checkpoint.read_checkpoint(good_checkpoint)
    assert_one_line(info.value, good_checkpoint, "member 'archive/data.pkl' declares",
                    "at most 1000 are allowed")


def test_a_checkpoint_past_its_size_is_refused_before_it_is_read(tmp_path, good_checkpoint,
                                                                  monkeypatch):
    monkeypatch.setattr(checkpoint, "MAX_CHECKPOINT_BYTES", 1000)
    with pytest.raises(CheckpointError) as info:
        checkpoint.read_checkpoint(good_checkpoint)
    assert_one_line(info.value, good_checkpoint, "files of at most 1000 bytes")


def test_an_expanded_tensor_view_is_refused(tmp_path):
    """A one-element storage viewed as a billion elements (stride 0) would allocate 4 GB on
    its first copy."""
    buf = io.BytesIO()
    torch.save({"w": torch.zeros(1).expand(10 ** 9)}, buf)
    assert len(buf.getvalue()) < 10_000
    with pytest.raises(CheckpointError) as info:
        safe_torch_load(buf.getvalue(), tmp_path / "x.pt")
    assert_one_line(info.value, tmp_path / "x.pt", "shape (1000000000,)", "expanded view")


def test_a_good_checkpoint_still_loads(good_checkpoint):
    assert checkpoint.read_checkpoint(good_checkpoint).completed


# --- spike rasters (.npz)
def test_spike_rasters_refuse_unknown_members_bombs_and_lying_npy_headers(tmp_path):
    path = tmp_path / RASTERS_FILE
    write_rasters(path, {7: {"state": np.eye(3, dtype=bool)}})
    good = path.read_bytes()
    assert read_rasters(path)[7]["state"].tolist() == np.eye(3, dtype=bool).tolist()
    path.write_bytes(rewritten(good, {"evil.npy": b"x"}))
    with pytest.raises(safezip.ZipRefused, match="unknown member 'evil.npy'"):
        read_rasters(path)
    path.write_bytes(declare_size(good, "s7_state.npy", 1 << 30))
    with pytest.raises(safezip.ZipRefused, match="declares 1073741824 bytes"):
        read_rasters(path)
    header = io.BytesIO()          # a .npy header claiming 10^12 elements over 9 bytes of data
    np.lib.format.write_array_header_1_0(header, {"descr": "|b1", "fortran_order": False,
                                                  "shape": (10 ** 12,)})
    path.write_bytes(rewritten(good, {"s7_state.npy": header.getvalue() + bytes(9)}))
    with pytest.raises(safezip.ZipRefused, match="not a bool raster holding its shape"):
        read_rasters(path)


# ---------------------------------------------------------------------------------------
# the PPO cache holds only entries snnctl wrote; a model is re-serialised, never copied
def sb3_payload_data(marker: Path) -> bytes:
    """SB3's ``data`` entry with a cloudpickled payload (SB3's own load would run it)."""
    import base64

    import cloudpickle

    blob = base64.b64encode(cloudpickle.dumps(Payload(marker))).decode()
    return json.dumps({"policy_class": {":type:": "<class 'type'>",
                                        ":serialized:": blob}}).encode()


@pytest.mark.parametrize("record", ["none", "wrong_hash", "not_a_record"])
def test_a_planted_cache_entry_is_ignored_retrained_and_never_copied(
        record, tmp_path, model_bytes, caplog, no_sb3_load):
    from snnctl.baselines.ppo import PPOController

    marker = tmp_path / "pwned"
    spec = run_spec(tmp_path)
    cache = ppo_cache_path(spec)
    cache.parent.mkdir(parents=True)
    planted = rewritten(model_bytes, {"data": sb3_payload_data(marker)})
    cache.write_bytes(planted)
    if record == "wrong_hash":
        cache_entries.write_entry(cache, model_bytes)
        cache.write_bytes(planted)                    # changed after snnctl recorded it
    elif record == "not_a_record":
        cache_entries.record_path(cache).write_text(json.dumps(
            {"sha256": cache_entries.digest(planted)}))   # not snnctl's record format
    with caplog.at_level(logging.WARNING, logger="snnctl"):
        result = runner.run(spec, tmp_path / "run")
    assert result is not None
    assert not marker.exists()
    assert any("cache: ignoring" in r.getMessage() and str(cache) in r.getMessage()
               for r in caplog.records), caplog.text
    written = (tmp_path / "run" / MODEL_FILE).read_bytes()
    assert written != planted and sb3_payload_data(marker) not in written
    # The cache now holds what this run trained, with its record.
    assert cache_entries.read_entry(cache, len(written) * 2) == written
    PPOController.load(tmp_path / "run" / MODEL_FILE)


def test_a_run_from_a_cached_model_writes_its_own_model_from_the_weights(
        tmp_path, model_bytes, no_sb3_load):
    """A recorded cache entry whose SB3 ``data`` is a payload (as if its planter forged the
    record too): used for its weights only; the run folder gets snnctl's own bytes."""
    from snnctl.baselines.ppo import PPOController, read_model

    marker = tmp_path / "pwned"
    spec = run_spec(tmp_path)
    cache = ppo_cache_path(spec)
    planted = rewritten(model_bytes, {"data": sb3_payload_data(marker),
                                      "system_info.txt": b"planted"})
    cache_entries.write_entry(cache, planted)
    runner.run(spec, tmp_path / "run")
    assert not marker.exists()
    written = (tmp_path / "run" / MODEL_FILE).read_bytes()
    assert written != planted
    with zipfile.ZipFile(io.BytesIO(written)) as z:
        assert z.read("system_info.txt") != b"planted"
        assert sb3_payload_data(marker) not in z.read("data")
    # It loads with the pickle-free loader and acts as the cached weights do.
    obs = np.random.default_rng(0).normal(scale=[0.04, 0.04, 0.2, 0.2], size=(16, 4))
    fresh = PPOController.load(tmp_path / "run" / MODEL_FILE)
    np.testing.assert_array_equal(fresh.predict(obs),
                                  PPOController(read_model(planted, cache)).predict(obs))
    assert fresh.config == SMALL


def test_cache_records_vouch_only_for_the_bytes_written(tmp_path, caplog):
    entry = tmp_path / "entry.zip"
    assert cache_entries.read_entry(entry, 100) is None           # no entry: silently
    cache_entries.write_entry(entry, b"snnctl's bytes")
    assert cache_entries.read_entry(entry, 100) == b"snnctl's bytes"
    with caplog.at_level(logging.WARNING, logger="snnctl"):
        assert cache_entries.read_entry(entry, 5) is None          # past the size asked
        entry.write_bytes(b"other bytes")
        assert cache_entries.read_entry(entry, 100) is None
        cache_entries.record_path(entry).unlink()
        assert cache_entries.read_entry(entry, 100) is None
    assert len([r for r in caplog.records if "cache: ignoring" in r.getMessage()]) == 3
