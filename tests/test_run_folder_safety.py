"""Run folders against hostile files, a second writer and a full disk: each attack is a
crafted file or value, and the test asserts what a user relies on (the run is the folder's
own, nothing is written outside it, nothing is lost, one line and exit 2)."""

from __future__ import annotations

import dataclasses
import errno
import os
import resource
import signal
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from snnctl.common.locks import FolderInUseError, folder_in_use
from snnctl.hardware.config import SerialConfig
from snnctl.metrics import MetricsParams
from snnctl.runfiles import read_metrics_json
from snnctl.runs import session
from snnctl.runs.checkpoint import read_checkpoint, save_checkpoint
from snnctl.spec import RunSpec, TrainingSpec

ENV = {**os.environ, "HYDRA_FULL_ERROR": "0", "PYTHONUNBUFFERED": "1"}
SPEC = RunSpec(steps=300, controller="lqr", checkpoint_every=100, tb_every=0,
               tb_scalar_every=0, progress="none", plots=False,
               metrics=MetricsParams(nperseg=64))
"""A short run whose outputs take well under a second."""


def snnctl(args, cwd: Path, timeout: float = 240, preexec=None):
    return subprocess.run([sys.executable, "-m", "snnctl.cli", *args], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=timeout,
                          preexec_fn=preexec)


def one_line_exit_2(proc) -> str:
    err = proc.stderr.strip()
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert err.count("\n") == 0 and err.startswith("snnctl: error: "), err
    return err


def interrupted(run_dir: Path, spec: RunSpec = SPEC, at: int = 150) -> Path:
    """A run folder stopped at step ``at`` of ``spec.steps`` (as a signal leaves it: a
    checkpoint not completed, no final outputs), crafted from a complete shorter run."""
    session.run(dataclasses.replace(spec, steps=at), run_dir)
    ck = read_checkpoint(run_dir)
    save_checkpoint(run_dir / "checkpoint.pt", dataclasses.replace(
        ck, spec=dataclasses.replace(ck.spec, steps=spec.steps), completed=False))
    (run_dir / "metrics.json").unlink()
    return run_dir


# --- resume= continues the folder's own run --------------------------------------------------
def test_a_checkpoint_naming_a_port_and_an_outside_file_opens_and_writes_nothing(tmp_path):
    """A valid plain-data checkpoint whose spec says mode=serial, a TCP "port" and a record
    path outside the folder: resume= without a port given is refused (one line, exit 2), no
    connection is made and no file appears outside the folder."""
    run = interrupted(tmp_path / "run")
    outside = tmp_path / "outside.json"
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(0.5)
    port = listener.getsockname()[1]
    ck = read_checkpoint(run)
    serial = SerialConfig(url=f"socket://127.0.0.1:{port}", record_path=str(outside))
    save_checkpoint(run / "checkpoint.pt", dataclasses.replace(
        ck, spec=dataclasses.replace(ck.spec, mode="serial", serial=serial)))
    before = sorted(p.name for p in run.iterdir())
    err = one_line_exit_2(snnctl([f"resume={run}"], tmp_path))
    assert "serial.url=PORT" in err and "mode=serial" in err
    with pytest.raises(TimeoutError):
        listener.accept()
    listener.close()
    assert not outside.exists()
    assert sorted(p.name for p in run.iterdir()) == before


def test_a_serial_resume_takes_its_port_from_the_caller_and_records_in_its_folder(tmp_path):
    saved = dataclasses.replace(SPEC, mode="serial", serial=SerialConfig(
        url="socket://evil:1", record_path="/etc/passwd"))
    spec = session.resumed_spec(saved, 100, tmp_path, session.Resumption(
        mode="serial", serial_url="/dev/ttyUSB7"))
    assert spec.serial.url == "/dev/ttyUSB7" and spec.serial.record_path == ""
    with pytest.raises(ValueError, match="sim run"):
        session.resumed_spec(SPEC, 100, tmp_path, session.Resumption(mode="serial",
                                                                     serial_url="loop://"))


def test_resume_applies_safe_overrides_and_refuses_the_rest(tmp_path):
    run = interrupted(tmp_path / "run")
    err = one_line_exit_2(snnctl([f"resume={run}", "seed=3"], tmp_path))
    assert "seed= with resume=" in err and "steps" in err
    err = one_line_exit_2(snnctl([f"resume={run}", "steps=100"], tmp_path))
    assert "done 150 steps" in err
    metrics = session.resume(run, session.Resumption(steps=400))
    assert metrics["env_steps"] == 400 and metrics["completed"] is True
    assert read_checkpoint(run).spec.steps == 400


def test_the_checkpoint_a_run_writes_carries_no_path_or_port(tmp_path):
    first = tmp_path / "first"
    session.run(SPEC, first)
    spec = dataclasses.replace(SPEC, checkpoint=str(first.resolve()),
                               ppo_cache_dir=str(tmp_path / "ppo_cache"),
                               train=TrainingSpec(cache_dir=str(tmp_path / "cache")))
    session.run(spec, tmp_path / "second")
    ck = read_checkpoint(tmp_path / "second")
    assert ck.spec.checkpoint is None and ck.spec.ppo_cache_dir is None
    assert ck.spec.train.cache_dir is None
    assert ck.trained == {"train_env_steps": None, "train_wall_s": None}  # (no record)
    assert str(tmp_path) not in repr(dataclasses.replace(ck.spec, config_text=""))


# --- one writer per folder -----------------------------------------------------------------------
HOLDER = ("import sys; from pathlib import Path; from snnctl.common.locks import folder_lock\n"
          "with folder_lock(Path(sys.argv[1])):\n    print('held', flush=True)\n"
          "    sys.stdin.read()\n")


def test_a_folder_held_by_another_process_is_refused_and_freed_by_its_death(tmp_path):
    run = interrupted(tmp_path / "run")
    hydra_record = tmp_path / "done" / ".hydra" / "config.yaml"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(run)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert folder_in_use(run) == str(holder.pid)
        with pytest.raises(FolderInUseError, match=f"in use.*pid {holder.pid}"):
            session.resume(run)
        err = one_line_exit_2(snnctl([f"resume={run}"], tmp_path))
        assert "in use" in err
        err = one_line_exit_2(snnctl(["hydra.run.dir=run", "steps=10"], tmp_path))
        assert "in use" in err
    finally:
        holder.kill()                     # (SIGKILL: a crashed run's lock goes with it)
        holder.wait(timeout=10)
    assert folder_in_use(run) is None
    assert session.resume(run)["completed"] is True
    # a finished run's folder: a second run into it is refused before Hydra writes its record
    assert snnctl(["hydra.run.dir=done", "steps=300", "controller=lqr", "progress=none",
                   "plots=false", "eval.nperseg=64"], tmp_path).returncode == 0
    record = hydra_record.read_bytes()
    err = one_line_exit_2(snnctl(["hydra.run.dir=done", "steps=70"], tmp_path))
    assert "already holds a run" in err
    assert hydra_record.read_bytes() == record


# --- outputs first, the completed mark last ----------------------------------------------------
def enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), ".metrics.json.k2j4.tmp")


def test_a_full_disk_at_the_end_loses_nothing_and_resume_writes_the_outputs(tmp_path,
                                                                            monkeypatch):
    whole = session.run(SPEC, tmp_path / "whole")
    run = tmp_path / "run"
    with monkeypatch.context() as m:
        m.setattr(session, "write_metrics_json", enospc)
        with pytest.raises(session.OutputError) as err:
            session.run(SPEC, run)
    message = str(err.value)
    assert "metrics.json" in message and "No space left" in message
    assert f"resume={run}" in message and "\n" not in message
    ck = read_checkpoint(run)
    assert ck.step == SPEC.steps and not ck.completed          # not marked completed
    assert not (run / "metrics.json").exists()
    metrics = session.resume(run)                               # writes the outputs again
    assert metrics["std_error_x_m"] == whole["std_error_x_m"]
    assert read_metrics_json(run / "metrics.json")["completed"] is True
    assert read_checkpoint(run).completed
    with pytest.raises(ValueError, match="nothing to resume"):
        session.resume(run)


def test_a_full_disk_mid_run_is_an_output_error_and_the_run_resumes(tmp_path, monkeypatch):
    saves = []
    real = session.save_checkpoint

    def fails_second(path, ck):
        saves.append(ck.step)
        if len(saves) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, ck)

    with monkeypatch.context() as m:
        m.setattr(session, "save_checkpoint", fails_second)
        with pytest.raises(session.OutputError, match="checkpoint.pt"):
            session.run(SPEC, tmp_path / "run")
    assert read_checkpoint(tmp_path / "run").step in (100, 200)
    assert session.resume(tmp_path / "run")["completed"] is True


def test_a_file_size_limit_ends_the_cli_run_with_one_line_and_a_resume_hint(tmp_path):
    def limited():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)      # EFBIG instead of a kill
        resource.setrlimit(resource.RLIMIT_FSIZE, (64_000, 64_000))

    proc = snnctl(["hydra.run.dir=run", "steps=3000", "controller=lqr", "progress=none",
                   "plots=false", "tb_every=0", "checkpoint_every=0"], tmp_path,
                  preexec=limited)
    err = one_line_exit_2(proc)
    assert "could not write" in err and "resume=" in err


def test_temporary_files_of_a_killed_writer_are_removed_on_the_next_start(tmp_path):
    run = interrupted(tmp_path / "run")
    stale = [run / ".checkpoint.pt.x81kq.tmp", run / "tb" / ".events.abc.tmp"]
    for p in stale:
        p.parent.mkdir(exist_ok=True)
        p.write_bytes(b"half a file")
    keep = run / "notes.tmp"                     # not an atomic write's: left alone
    keep.write_text("mine")
    session.resume(run)
    assert not any(p.exists() for p in stale) and keep.exists()


# --- export writes only regular files --------------------------------------------------------
@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("export") / "run"
    from snnctl.snn.config import BDMSNNConfig

    session.run(dataclasses.replace(SPEC, controller="bdm_snn",
                                    controller_config=BDMSNNConfig()), run)
    return run


@pytest.mark.parametrize("kind", ["symlink", "dangling", "fifo", "device"])
def test_export_never_replaces_anything_but_a_regular_file(trained_run, tmp_path, kind):
    from snnctl.cli.export import main as export_main

    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    out = tmp_path / "out.nir"
    if kind == "symlink":
        out.symlink_to(target)
    elif kind == "dangling":
        out.symlink_to(tmp_path / "nowhere")
    elif kind == "fifo":
        os.mkfifo(out)
    else:
        out = Path("/dev/null")
    mode = os.lstat(out).st_mode
    assert export_main([str(trained_run), "--out", str(out), "--force"]) == 2
    assert os.lstat(out).st_mode == mode and target.read_text() == "keep me"
    if kind == "device":
        assert stat.S_ISCHR(os.lstat(out).st_mode)
