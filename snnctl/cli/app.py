"""``snnctl``: the Hydra command line over ``conf/``. The only module that touches Hydra.

Typed configs: the schema of every config node is generated from the library's own frozen
dataclasses (``PlantParams``, ``DecisionParams``, ``MetricsParams``, the controllers' configs,
``SerialConfig``, ``PPOConfig``) and registered in Hydra's ConfigStore, so a wrong type or an
unknown key fails at start-up with Hydra's message, and there is one list of fields (the
dataclass). Value checks (ranges, choices) are the dataclasses' own and raise ``ValueError``
naming the field. The library receives typed objects (:class:`snnctl.runs.session.RunSpec`).

    snnctl                                  # mode=sim: the BDM-SNN learns online, 5000 steps
    snnctl mode=ppo                         # train PPO, then evaluate it on the same plate
    snnctl mode=serial serial.url=/dev/ttyUSB0 checkpoint=runs/.../  # a real plate
    snnctl -m seed=0,1,2,3 mode=sim,ppo     # a sweep (hydra/launcher=joblib: in parallel)
    snnctl resume=runs/2026-12-14/...       # continue an interrupted run
"""

from __future__ import annotations

import dataclasses
import difflib
import io
import logging
import os
import re
import shutil
import sys
import threading
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import OmegaConf

from snnctl.cli.schemas import (
    CONF_DIR,
    SUMMARY_KEYS,
    build_spec,
    container,
    kind_schemas,
    register_schemas,
    run_schema,
    typed,
)
from snnctl.common.locks import RUN_LOCK_FILE, folder_in_use
from snnctl.experiments.compare import compare
from snnctl.experiments.curves import LearningCurveSpec, run_learning_curve
from snnctl.experiments.training import TrainingInterrupted, run_with_training
from snnctl.hardware.link import SerialLinkError
from snnctl.runs import session
from snnctl.runs.checkpoint import checkpoint_path


def _job(cfg: Any) -> int:
    """One job: a run (with its training phase, if any), a resumed run, or a learning-curve
    job, into Hydra's job folder; returns the exit status."""
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    start_files = _hydra_start_files(hydra_cfg)
    fresh = _holds_only(run_dir, start_files) and _empty_or_missing(
        run_dir / f"{hydra_cfg.job.name}.log")
    try:
        check_keys(cfg)
        if cfg.resume:
            run_dir = checkpoint_path(cfg.resume).parent
            metrics = session.resume(cfg.resume,
                                     resumption(cfg, list(hydra_cfg.overrides.task)))
        elif cfg.learning_curve is not None:
            return _learning_curve_job(cfg, hydra_cfg, run_dir)
        else:
            spec = build_spec(cfg, OmegaConf.to_yaml(cfg))
            metrics = run_with_training(spec, run_dir)
    except (session.RunInterrupted, TrainingInterrupted) as exc:
        print(f"snnctl: {exc}", file=sys.stderr)
        return exc.exit_code
    except session.OutputError as exc:   # a full disk, a quota: the data so far is on disk
        print(f"snnctl: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except ValueError as exc:  # bad config or checkpoint: the run could not start
        print(f"snnctl: error: {exc}", file=sys.stderr)
        if fresh and _holds_only(run_dir, start_files):
            _remove_failed_start(run_dir, Path(hydra_cfg.runtime.cwd))
        elif cfg.resume:         # (a resume that could not start leaves its folder as it was)
            log_file = run_dir / f"{hydra_cfg.job.name}.log"
            if _empty_or_missing(log_file):
                log_file.unlink(missing_ok=True)
        return 2
    except SerialLinkError as exc:  # a serial link fault; the data so far is on disk
        print(f"snnctl: error: {exc} (the run's data so far is in {run_dir})", file=sys.stderr)
        return 1
    summary = {k: metrics.get(k) for k in SUMMARY_KEYS if k in metrics}
    print(f"snnctl: {metrics.get('mode')}:{metrics.get('controller')} seed "
          f"{metrics.get('seed')} done in {run_dir}: "
          + ", ".join(f"{k}={_fmt(v)}" for k, v in summary.items()))
    return 0


def check_keys(cfg: Any) -> None:
    """Refuse a top-level key the schema does not have (``+stepz=100`` adds one without
    Hydra's check): ``ValueError`` naming it and the closest known key."""
    known = {f.name for f in dataclasses.fields(RUN_SCHEMA)} | {"hydra"}
    for key in cfg:
        if key not in known:
            close = difflib.get_close_matches(str(key), sorted(known), n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ValueError(f"{key}= is not a key of snnctl's config{hint}; see snnctl --help")


RESUME_KEYS = (*session.RESUME_SETTINGS, "mode", "serial.url")
"""The keys a ``resume=`` takes from the command line (:class:`snnctl.runs.session.
Resumption`)."""


def resumption(cfg: Any, overrides: list[str]) -> session.Resumption:
    """What the command line gives ``resume=`` (the Hydra ``overrides`` of the job besides
    ``resume=`` itself): the keys of :data:`RESUME_KEYS`, typed; any other key is a
    ``ValueError`` naming it (a resume continues the run as it was configured)."""
    given: dict[str, Any] = {}
    for item in overrides:
        key = item.split("=", 1)[0].lstrip("+~")
        if key == "resume":
            continue
        if key in session.RESUME_SETTINGS:
            given[key] = OmegaConf.to_object(cfg[key]) if OmegaConf.is_config(cfg[key]) \
                else cfg[key]
        elif key == "mode":
            given["mode"] = str(cfg.mode.name)
        elif key == "serial.url":
            given["serial_url"] = str(cfg.serial.url)
        else:
            raise ValueError(f"{key}= with resume=: a resume continues the run as it was "
                             f"configured; it takes only {', '.join(RESUME_KEYS)}")
    return session.Resumption(**given)


def _learning_curve_job(cfg: Any, hydra_cfg: Any, run_dir: Path) -> int:
    """One job of ``+experiment=learning_curves`` (:func:`snnctl.experiments.curves.
    run_learning_curve`); a bad config raises ``ValueError`` before anything runs."""
    curve = typed("learning_curve", LearningCurveSpec,
                  container(cfg.learning_curve, "learning_curve"))
    spec = build_spec(cfg, OmegaConf.to_yaml(cfg))
    plant = str(hydra_cfg.runtime.choices.get("plant", "?"))
    code = run_learning_curve(spec, curve, run_dir, plant_name=plant)
    print(f"snnctl: learning curve {spec.controller} on {plant}, training seed {spec.seed}: "
          f"{'done' if code == 0 else 'see learning_curve.json'} in {run_dir}")
    return code


def _hydra_start_files(hydra_cfg: Any) -> tuple[str, ...]:
    """What Hydra writes into a job's folder before the job starts: its config folder
    (``.hydra``) and the job's log file."""
    names = [f"{hydra_cfg.job.name}.log", RUN_LOCK_FILE]
    if hydra_cfg.output_subdir:
        names.append(str(hydra_cfg.output_subdir))
    return tuple(names)


def _holds_only(folder: Path, names: tuple[str, ...]) -> bool:
    """True if ``folder`` exists and holds nothing but (some of) ``names``."""
    try:
        return set(p.name for p in folder.iterdir()) <= set(names)
    except OSError:
        return False


def _empty_or_missing(path: Path) -> bool:
    try:
        return path.stat().st_size == 0
    except FileNotFoundError:
        return True


def _remove_failed_start(run_dir: Path, cwd: Path) -> None:
    """Remove the folder Hydra made for a run that could not start (it holds only Hydra's own
    start files), and the folders above it that are left empty, up to ``cwd``."""
    shutil.rmtree(run_dir, ignore_errors=True)
    parent, cwd = run_dir.resolve().parent, cwd.resolve()
    while parent != cwd and cwd in parent.parents:
        try:
            parent.rmdir()  # only if empty
        except OSError:
            break
        parent = parent.parent


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


RUN_SCHEMA = run_schema()
"""The top-level keys' schema (:func:`snnctl.cli.schemas.run_schema`)."""
EXIT_USAGE = 2
"""Exit status of a run that could not start: a bad config value, key, file or port."""
HYDRA_NOISE = ("Set the environment variable HYDRA_FULL_ERROR", "full_key:", "object_type=",
               "reference_type=", "Traceback", "See https://hydra.cc")
"""Lines of Hydra's error reports left out of the one line snnctl prints."""


def hydra_error_line(text: str) -> str:
    """Hydra's multi-line report of a config it could not compose as one line (the known
    ways it says so made plain: an unknown key, an unknown option)."""
    lines = [ln.strip() for ln in text.splitlines()
             if ln.strip() and not any(ln.strip().startswith(n) for n in HYDRA_NOISE)]
    joined = " ".join(lines)
    option = re.search(r"Could not find '([^'/]+)/([^']+)'.*?Available options in '[^']+': "
                       r"(.*?) Config search path", joined)
    if option:
        group, name, allowed = option.groups()
        return (f"{group}={name} is not an option of {group}; allowed: "
                f"{', '.join(allowed.split())}")
    unknown = re.search(r"Key '([^']+)' (?:is )?not in '(\w+)'", joined)
    if unknown:
        key, schema = unknown.groups()
        full = re.search(r"full_key: (\S+)", text)
        name = full.group(1) if full else key
        close = difflib.get_close_matches(key, schema_fields(schema), n=1)
        hint = f"did you mean {name.rsplit('.', 1)[0] + '.' if '.' in name else ''}{close[0]}?" \
            if close else "see snnctl --help, or snnctl --cfg job for every key"
        return f"{name}=... is not a key of snnctl's config; {hint}"
    return joined


def schema_fields(schema: str) -> list[str]:
    """The keys of the generated schema named ``schema`` (``RunSchema``, ``plant_plate_schema``,
    ...: :func:`snnctl.cli.schemas.register_schemas`)."""
    if schema == "RunSchema":
        return [f.name for f in dataclasses.fields(RUN_SCHEMA)]
    for group, kinds in kind_schemas().items():
        for name, (cls, _) in kinds.items():
            if f"{group}_{name}_schema" == schema:
                return [f.name for f in dataclasses.fields(cls)]
    return []


class _Stderr:
    """Where ``sys.stderr`` is while Hydra composes (:func:`main`): held, so that a config
    it cannot compose ends in one line. Module state, not a closure: a launcher that runs
    jobs in other processes (joblib, submitit) pickles the task function, and an open
    stream cannot be pickled."""

    real: Any = None
    held: io.StringIO | None = None

    @classmethod
    def hold(cls) -> None:
        cls.real, cls.held = sys.stderr, io.StringIO()
        sys.stderr = cls.held

    @classmethod
    def release(cls) -> None:
        """Pass on what was held (once a job starts, or when composing ends)."""
        if cls.held is not None and sys.stderr is cls.held:
            sys.stderr = cls.real
            cls.real.write(cls.held.getvalue())
        cls.held = None

    @classmethod
    def holding(cls) -> bool:
        return cls.held is not None and sys.stderr is cls.held


_results: list[tuple[bool, int]] = []
"""(single run?, exit status) of each job this process ran."""


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _app(cfg: Any) -> int:
    """Hydra's task function: one job (:func:`_job`)."""
    _Stderr.release()
    code = _job(cfg)
    _results.append((HydraConfig.get().mode == RunMode.RUN, code))
    return code


def main() -> bool:
    """``snnctl`` in this process. Exits with the first failed job's code; returns True when
    one single (not multirun) job ran and succeeded. While Hydra composes the config its
    error output is held: a config it cannot compose ends in one line and exit status 2; once
    a job starts, what it held is passed on. (Jobs a launcher runs in other processes report
    their failures in their own logs.)"""
    register_schemas()
    _results.clear()
    _Stderr.hold()
    try:
        _app()
    except SystemExit as exc:
        if _Stderr.holding() and exc.code not in (0, None):   # no job started: a bad config
            held = _Stderr.held.getvalue() if _Stderr.held is not None else ""
            sys.stderr = _Stderr.real
            _Stderr.held = None
            print(f"snnctl: error: {hydra_error_line(held)}", file=sys.stderr)
            sys.exit(EXIT_USAGE)
        raise
    finally:
        _Stderr.release()
    bad = [code for _, code in _results if code]
    if bad:
        sys.exit(bad[0])
    return [single for single, _ in _results] == [True] and bad == []


def _last_value(argv: list[str], key: str) -> str | None:
    """The value of the last ``key=value`` in ``argv`` (None: not given)."""
    given = [a.split("=", 1)[1] for a in argv if a.startswith(f"{key}=")]
    return given[-1] if given else None


def _resumed_folder(argv: list[str]) -> Path | None:
    """The run folder a ``resume=`` in ``argv`` names (None: no resume)."""
    given = _last_value(argv, "resume")
    if not given or given == "null":
        return None
    folder = Path(given)
    return folder.parent if folder.is_file() else folder


def in_resumed_folder(argv: list[str]) -> list[str]:
    """``argv`` with, for ``resume=RUN``, Hydra's job folder set to the resumed run's own and
    no ``.hydra`` record written over the run's (a resumed run writes into its folder only;
    Hydra's log of the job is appended to the run's)."""
    folder = _resumed_folder(argv)
    if folder is None:
        return argv
    return [*argv, f"hydra.run.dir={folder}", "hydra.output_subdir=null"]


def refuse_run_folder(argv: list[str]) -> str | None:
    """Why the run folder that ``argv`` names may not be written (None: it may), checked
    before Hydra writes its record into it: another snnctl holds it; a new run's folder
    already holds a run (Hydra would write its record over that run's); a resume given a
    folder of its own (``hydra.run.dir=``: a resume writes into its run's folder only)."""
    if any(a in ("-m", "--multirun") for a in argv):
        return None
    resumed = _resumed_folder(argv)
    given = _last_value(argv, "hydra.run.dir")
    if resumed is not None and given is not None:
        return (f"hydra.run.dir={given} with resume={resumed}: a resume writes into its "
                f"run's folder only")
    folder = resumed if resumed is not None else Path(given) if given and "${" not in given \
        else None
    if folder is None:
        return None
    holder = folder_in_use(folder)
    if holder is not None:
        return (f"run folder {folder} is in use by a running snnctl (pid {holder}); wait for "
                f"it to end, or choose another hydra.run.dir")
    if resumed is None:
        try:
            session.refuse_taken(folder)
        except ValueError as exc:
            return str(exc)
    return None


def console_main() -> None:
    """Console entry point ``snnctl``: :func:`main`, then, after a single successful run with
    every output written, flushed and closed, exit without the interpreter's teardown of
    torch, numba and the rest (0.3-0.5 s that do nothing for a finished run). A multirun, a
    failure, or a process with other threads still running exits the usual way."""
    refused = refuse_run_folder(sys.argv[1:])
    if refused is not None:
        print(f"snnctl: error: {refused}", file=sys.stderr)
        sys.exit(EXIT_USAGE)
    sys.argv[1:] = in_resumed_folder(sys.argv[1:])
    if main() and threading.active_count() == 1:
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


if __name__ == "__main__":
    console_main()


class CompareOnMultirunEnd(Callback):
    """Hydra callback of snnctl's own config (``conf/config.yaml``): when a sweep ends and its
    config names a report folder (``report.out=report`` on any sweep; set by
    ``+experiment=paper_comparison`` and ``+experiment=learning_curves``), write the
    comparison report into
    ``<sweep dir>/<report.out>``, grouped by ``report.group_by`` too."""

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        report = config.get("report")
        if report is None or report.get("out") is None:
            return
        sweep_dir = Path(config.hydra.sweep.dir)
        command = " ".join(["snnctl", "-m", *config.hydra.overrides.task])
        out = sweep_dir / str(report.out)
        compare([sweep_dir], out, group_by=list(report.group_by), command=command)
        print(f"snnctl: comparison report written to {out}")
