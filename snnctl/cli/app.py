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
import importlib
import logging
import os
import sys
import threading
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"
"""The Hydra config directory (``snnctl/conf/``, package data)."""

# group -> (module, class, fields left out of the CLI because the runner derives them)
NODES: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "plant": ("snnctl.physics.params", "PlantParams", ()),
    "task": ("snnctl.physics.decision", "DecisionParams", ()),
    "eval": ("snnctl.metrics", "MetricsParams", ("fs_hz", "target_half_width_m")),
    "serial": ("snnctl.hardware.config", "SerialConfig", ()),
    "ppo": ("snnctl.baselines.ppo_config", "PPOConfig", ()),
}
"""Config nodes whose schema is a library dataclass."""

SUMMARY_KEYS = ("time_in_target_frac", "time_to_target_s", "std_error_x_m", "std_error_y_m",
                "episodes", "solved_at_episode", "decision_us_p50")
"""The metrics a finished run prints (those its plant has)."""

TASKS: dict[str, tuple[str, str]] = {
    "plate": ("snnctl.physics.decision", "DecisionParams"),
    "cartpole": ("snnctl.tasks.cartpole", "CartPoleParams"),
}
"""``task.kind`` -> the dataclass of its fields (the plate's by default; schema
``<kind>_schema`` in the task group, ``task_schema`` for the plate)."""

CONTROLLERS: dict[str, tuple[str, str] | None] = {
    "bdm_snn": ("snnctl.snn.config", "BDMSNNConfig"),
    "pd": ("snnctl.baselines.classical", "PDConfig"),
    "lqr": ("snnctl.baselines.classical", "LQRConfig"),
    "ppo": None,
    "region_policy": None,
}
"""``controller=<name>`` options and the dataclass holding each one's fields."""


@dataclasses.dataclass
class ModeSchema:
    name: str = "sim"


@dataclasses.dataclass
class ComparisonSchema:
    """The training budgets of ``+experiment=paper_comparison``'s rows (``comparison.*``),
    read by the ``method`` configs (``conf/method/``) through interpolation."""

    ppo_steps: int = 500_000
    """PPO's budget in the paper (``method=ppo``), env steps."""
    matched_steps: int = 100_000
    """The SNN's training budget (``+experiment=train_robust``), given to the SNN
    (``method=bdm_snn_trained``) and to PPO (``method=ppo_matched``), env steps."""


def _load(module: str, name: str) -> Any:
    return getattr(importlib.import_module(module), name)


_SCALARS = (int, float, bool, str)
"""The field types OmegaConf checks as they are (anything else becomes a list or Any)."""


def _is_union(tp: Any) -> bool:
    """True for ``Union[...]``/``Optional[...]`` and for ``X | Y`` (``types.UnionType``)."""
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _cli_type(tp: Any) -> Any:
    """The dataclass field type as OmegaConf accepts it (Literal and the like become Any)."""
    origin = typing.get_origin(tp)
    if tp in _SCALARS or tp is type(None):
        return tp
    if _is_union(tp):
        options = [_cli_type(a) for a in typing.get_args(tp)]
        return options[0] | None if len(options) == 2 and type(None) in options else Any
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            items = tuple(_cli_type(a) for a in args)
            if all(a in _SCALARS for a in items):
                return types.GenericAlias(tuple, items)     # tuple[int, float, ...]
            return list[Any]
        inner = _cli_type(args[0]) if args else Any
        return types.GenericAlias(list, (inner,)) if inner in _SCALARS else list[Any]
    return Any


def _returning(value: Any) -> Callable[[], Any]:
    """A ``default_factory`` that returns ``value`` (a schema field's list or dict default)."""
    return lambda: value


def schema_of(cls: type, name: str, exclude: tuple[str, ...] = (),
              extra: tuple[tuple[str, Any, Any], ...] = ()) -> type:
    """A mutable dataclass with ``cls``'s fields, types and defaults, for the ConfigStore."""
    hints = typing.get_type_hints(cls)
    fields: list[tuple[str, Any, Any]] = []
    for f in dataclasses.fields(cls):
        if f.name in exclude or not f.init:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = dataclasses.MISSING
        tp = _cli_type(hints[f.name])
        if isinstance(default, (list, dict)):
            fields.append((f.name, tp, dataclasses.field(default_factory=_returning(default))))
        else:
            fields.append((f.name, tp, dataclasses.field(default=default)))
    for fname, tp, default in extra:
        fields.insert(0, (fname, tp, dataclasses.field(default=default)))
    return dataclasses.make_dataclass(name, fields)


RUN_NODES = ("mode", "plant", "task", "controller", "controller_config", "metrics", "serial",
             "ppo", "config_text", "train")
"""``RunSpec`` fields that are config nodes (or derived), not top-level keys."""


def run_schema() -> type:
    """Top-level keys: ``RunSpec``'s scalar fields (documented there and in
    ``conf/config.yaml``), ``resume``, the training phase ``train``, the experiments' nodes
    ``learning_curve`` (None: not a learning-curve job) and ``comparison``, and one node per
    config group."""
    from snnctl.experiments.curves import LearningCurveSpec
    from snnctl.spec import RunSpec, TrainingSpec

    base = schema_of(RunSpec, "RunScalars", exclude=RUN_NODES)
    train = schema_of(TrainingSpec, "TrainingSchema")
    curve = schema_of(LearningCurveSpec, "LearningCurveSchema")
    nodes = [("resume", str | None, dataclasses.field(default=None)),
             ("mode", ModeSchema, dataclasses.field(default_factory=ModeSchema)),
             ("train", train, dataclasses.field(default_factory=train)),
             ("learning_curve", curve | None, dataclasses.field(default=None)),
             ("comparison", ComparisonSchema | None, dataclasses.field(default=None))]
    nodes += [(name, Any, dataclasses.field(default=None))
              for name in ("plant", "task", "controller", "eval", "serial", "ppo")]
    return dataclasses.make_dataclass("RunSchema", nodes, bases=(base,))


def register_schemas() -> None:
    """Register the generated schemas in Hydra's ConfigStore."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="run_schema", node=run_schema())
    for group, (module, cls_name, exclude) in NODES.items():
        if group == "task":
            continue                            # (below: one schema per task kind)
        try:
            cls = _load(module, cls_name)
        except (ImportError, AttributeError):
            continue
        cs.store(group=group, name=f"{group}_schema",
                 node=schema_of(cls, f"{cls_name}Schema", exclude))
    for kind, where in TASKS.items():
        cls = _load(*where)
        exclude = NODES["task"][2] if kind == "plate" else ()
        cs.store(group="task", name="task_schema" if kind == "plate" else f"{kind}_schema",
                 node=schema_of(cls, f"{where[1]}Schema", exclude, extra=(("kind", str, kind),)))
    for ctrl, ctrl_where in CONTROLLERS.items():
        extra = (("name", str, ctrl),)
        if ctrl_where is None:
            node = dataclasses.make_dataclass(f"{ctrl}_schema",
                                              [("name", str, dataclasses.field(default=ctrl))])
        else:
            try:
                cls = _load(*ctrl_where)
            except (ImportError, AttributeError):
                continue
            node = schema_of(cls, f"{ctrl_where[1]}Schema", extra=extra)
        cs.store(group="controller", name=f"{ctrl}_schema", node=node)


def _str_keyed(value: object, what: str) -> dict[str, Any]:
    """``value`` (a container OmegaConf made of a config node) as a dict with string keys; a
    list, a scalar or a non-string key is a config error naming ``what``."""
    if not isinstance(value, dict):
        raise ValueError(f"{what} must be a mapping of fields, not {type(value).__name__} "
                         f"{value!r}")
    out: dict[str, Any] = {}
    for k, v in value.items():
        if not isinstance(k, str):
            raise ValueError(f"{what}: key {k!r} must be a string")
        out[k] = v
    return out


def _container(node: Any, group: str) -> dict[str, Any]:
    """The config node ``group`` as a plain dict (interpolations resolved); None gives {}."""
    from omegaconf import OmegaConf

    if node is None:
        return {}
    return _str_keyed(OmegaConf.to_container(node, resolve=True), group)


def _is_tuple_type(tp: Any) -> bool:
    """True for ``tuple[...]`` and ``tuple[...] | None`` (or ``Optional[Tuple[...]]``)
    annotations."""
    args = typing.get_args(tp) if _is_union(tp) else (tp,)
    return any(typing.get_origin(a) is tuple for a in args)


def _typed(group: str, cls: type, values: dict[str, Any]) -> Any:
    """``cls(**values)`` with lists turned into tuples; errors name the config path."""
    hints = typing.get_type_hints(cls)
    kwargs = {k: tuple(v) if isinstance(v, list) and _is_tuple_type(hints.get(k)) else v
              for k, v in values.items()}
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{group}: {exc}") from None
    except TypeError as exc:
        raise ValueError(f"{group}: {exc}") from None


def preset(group: str, name: str) -> Any:
    """The typed object of the config ``conf/<group>/<name>.yaml`` (its own values over the
    group's dataclass defaults; interpolations of other groups are left to their defaults):
    what ``<group>=<name>`` gives on the command line, for benchmarks and tests. For the
    ``controller`` group: the config dataclass of the controller it names (``name``)."""
    from omegaconf import OmegaConf

    if group not in NODES and group != "controller":
        raise ValueError(f"group={group!r} has no dataclass schema; allowed: "
                         f"{sorted([*NODES, 'controller'])}")
    path = CONF_DIR / group / f"{name}.yaml"
    if not path.is_file():
        raise ValueError(f"{group}={name!r} is unknown; allowed: "
                         f"{sorted(p.stem for p in path.parent.glob('*.yaml'))}")
    values = _str_keyed(OmegaConf.to_container(OmegaConf.load(path), resolve=False), str(path))
    values.pop("defaults", None)
    if group == "task":
        kind = values.pop("kind", "plate")
        cls = _load(*TASKS[kind])
        values = {k: v for k, v in values.items()
                  if not (isinstance(v, str) and v.startswith("${"))}
        return _typed(group, cls, values)
    values = {k: v for k, v in values.items()
              if not (isinstance(v, str) and v.startswith("${"))}
    if group == "controller":
        ctrl = values.pop("name", None)
        where = CONTROLLERS.get(ctrl) if isinstance(ctrl, str) else None
        if where is None:
            raise ValueError(f"{path}: controller {ctrl!r} has no config dataclass; those "
                             f"with one: {sorted(k for k, v in CONTROLLERS.items() if v)}")
        return _typed(f"controller ({ctrl})", _load(*where), values)
    module, cls_name, _ = NODES[group]
    return _typed(group, _load(module, cls_name), values)


def build_spec(cfg: Any, config_text: str = "") -> Any:
    """The typed :class:`~snnctl.runs.session.RunSpec` of a composed Hydra config."""
    from snnctl.metrics import MetricsParams
    from snnctl.physics.decision import DecisionParams
    from snnctl.physics.params import PlantParams
    from snnctl.spec import RunSpec, TrainingSpec

    plant = _typed("plant", PlantParams, _container(cfg.plant, "plant"))
    task_values = _container(cfg.task, "task")
    kind = task_values.pop("kind", "plate")
    if kind not in TASKS:
        raise ValueError(f"task.kind={kind!r} is unknown; allowed: {sorted(TASKS)}")
    task = _typed(f"task ({kind})", _load(*TASKS[kind]), task_values)
    eval_values = _container(cfg.eval, "eval")
    half_width = (task.d_target_m if isinstance(task, DecisionParams)
                  else MetricsParams().target_half_width_m)
    metrics = _typed("eval", MetricsParams, {**eval_values,
                                             "fs_hz": 1.0 / plant.control_period_s,
                                             "target_half_width_m": half_width})
    ctrl_values = _container(cfg.controller, "controller")
    name = ctrl_values.pop("name", None)
    if name not in CONTROLLERS:
        raise ValueError(f"controller={name!r} is unknown; allowed: {sorted(CONTROLLERS)}")
    where = CONTROLLERS[name]
    ctrl_cfg = _typed(f"controller ({name})", _load(*where), ctrl_values) if where else None
    serial = None
    if cfg.mode.name == "serial":
        module, cls_name, _ = NODES["serial"]
        serial = _typed("serial", _load(module, cls_name), _container(cfg.serial, "serial"))
    ppo = None
    if cfg.mode.name == "ppo" or name == "ppo":
        module, cls_name, _ = NODES["ppo"]
        ppo = _typed("ppo", _load(module, cls_name), _container(cfg.ppo, "ppo"))
    train = _typed("train", TrainingSpec, _container(cfg.train, "train"))
    try:
        return RunSpec(mode=cfg.mode.name, seed=cfg.seed, steps=cfg.steps,
                       episode_steps=cfg.episode_steps, episodes=cfg.episodes, plant=plant,
                       task=task, controller=name, controller_config=ctrl_cfg,
                       metrics=metrics, serial=serial, ppo=ppo, checkpoint=cfg.checkpoint,
                       ppo_cache_dir=cfg.ppo_cache_dir,
                       checkpoint_every=cfg.checkpoint_every, tb_every=cfg.tb_every,
                       tb_scalar_every=cfg.tb_scalar_every, log_every=cfg.log_every,
                       progress=cfg.progress, plots=cfg.plots, config_text=config_text,
                       train=train, snapshot_steps=tuple(cfg.snapshot_steps))
    except ValueError as exc:
        raise ValueError(f"run: {exc}") from None


def _task(cfg: Any) -> int:
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from snnctl.experiments.training import TrainingInterrupted
    from snnctl.runs import session as runner
    from snnctl.runs.checkpoint import checkpoint_path

    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    start_files = _hydra_start_files(hydra_cfg)
    fresh = _holds_only(run_dir, start_files) and _empty_or_missing(
        run_dir / f"{hydra_cfg.job.name}.log")
    try:
        if cfg.resume:
            metrics = runner.resume(cfg.resume)
            run_dir = checkpoint_path(cfg.resume).parent
        elif cfg.learning_curve is not None:
            return _learning_curve_job(cfg, hydra_cfg, run_dir)
        else:
            spec = build_spec(cfg, OmegaConf.to_yaml(cfg))
            metrics = runner.run(spec, run_dir)
    except (runner.RunInterrupted, TrainingInterrupted) as exc:
        print(f"snnctl: {exc}", file=sys.stderr)
        return exc.exit_code
    except ValueError as exc:  # bad config or checkpoint: the run could not start
        print(f"snnctl: error: {exc}", file=sys.stderr)
        if fresh and _holds_only(run_dir, start_files):
            _remove_failed_start(run_dir, Path(hydra_cfg.runtime.cwd))
        return 2
    except Exception as exc:  # noqa: BLE001 - e.g. a serial link fault; data is on disk
        if type(exc).__name__ not in ("SerialLinkError", "PlateFaultError"):
            raise
        print(f"snnctl: error: {exc} (the run's data so far is in {run_dir})", file=sys.stderr)
        return 1
    summary = {k: metrics.get(k) for k in SUMMARY_KEYS if k in metrics}
    print(f"snnctl: {metrics.get('mode')}:{metrics.get('controller')} seed "
          f"{metrics.get('seed')} done in {run_dir}: "
          + ", ".join(f"{k}={_fmt(v)}" for k, v in summary.items()))
    return 0


def _learning_curve_job(cfg: Any, hydra_cfg: Any, run_dir: Path) -> int:
    """One job of ``+experiment=learning_curves`` (:func:`snnctl.experiments.curves.
    run_learning_curve`); a bad config raises ``ValueError`` before anything runs."""
    from omegaconf import OmegaConf

    from snnctl.experiments.curves import LearningCurveSpec, run_learning_curve

    curve = _typed("learning_curve", LearningCurveSpec,
                   _container(cfg.learning_curve, "learning_curve"))
    spec = build_spec(cfg, OmegaConf.to_yaml(cfg))
    plant = str(hydra_cfg.runtime.choices.get("plant", "?"))
    code = run_learning_curve(spec, curve, run_dir, plant_name=plant)
    print(f"snnctl: learning curve {spec.controller} on {plant}, training seed {spec.seed}: "
          f"{'done' if code == 0 else 'see learning_curve.json'} in {run_dir}")
    return code


def _hydra_start_files(hydra_cfg: Any) -> tuple[str, ...]:
    """What Hydra writes into a job's folder before the job starts: its config folder
    (``.hydra``) and the job's log file."""
    names = [f"{hydra_cfg.job.name}.log"]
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
    import shutil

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


def main() -> bool:
    """``snnctl`` in this process. Exits with the first failed job's code; returns True when
    one single (not multirun) job ran and succeeded."""
    import hydra
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    register_schemas()
    exit_codes: list[int] = []
    single: list[bool] = []

    @hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
    def _app(cfg) -> int:
        single.append(HydraConfig.get().mode == RunMode.RUN)
        code = _task(cfg)
        exit_codes.append(code)
        return code

    _app()
    bad = [c for c in exit_codes if c]
    if bad:
        sys.exit(bad[0])
    return single == [True] and exit_codes == [0]


def console_main() -> None:
    """Console entry point ``snnctl``: :func:`main`, then, after a single successful run with
    every output written, flushed and closed, exit without the interpreter's teardown of
    torch, numba and the rest (0.3-0.5 s that do nothing for a finished run). A multirun, a
    failure, or a process with other threads still running exits the usual way."""
    if main() and threading.active_count() == 1:
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


if __name__ == "__main__":
    console_main()


try:  # Hydra callbacks are only needed (and importable) inside a Hydra run.
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover
    _HydraCallback = object  # type: ignore[misc,assignment]  # the fallback base: no Hydra


class CompareOnMultirunEnd(_HydraCallback):
    """Hydra callback: when a sweep ends, write the comparison report into ``<sweep>/<out>``.

    Used by ``+experiment=paper_comparison``; any sweep can add it with
    ``+hydra.callbacks.compare._target_=snnctl.cli.app.CompareOnMultirunEnd``.
    """

    def __init__(self, out: str = "report", group_by: list[str] | None = None):
        self.out = out
        self.group_by = list(group_by or [])

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        from snnctl.experiments.compare import compare

        sweep_dir = Path(config.hydra.sweep.dir)
        compare([sweep_dir], sweep_dir / self.out, group_by=self.group_by)
        print(f"snnctl: comparison report written to {sweep_dir / self.out}")
