"""The typed schemas of snnctl's configuration, generated from the library's own dataclasses, and
the typed :class:`~snnctl.spec.RunSpec` of a composed config.

Every config node's schema is a frozen dataclass of the library (``PlantParams``,
``DecisionParams``, ``MetricsParams``, the controllers' configs, ``SerialConfig``,
``PPOConfig``), registered in Hydra's ConfigStore under ``schema/<group>/<kind>`` (not a
config group users choose from): a wrong type or an unknown key fails at start-up, and there
is one list of fields (the dataclass). Which dataclass is a kind's own: the plant kinds
(``plant.kind``, :data:`snnctl.plants.PLANTS`), the task kinds (``task.kind``,
:data:`snnctl.tasks.TASKS`) and the controller kinds (``controller=``,
:data:`snnctl.controllers.CONTROLLERS`) say. Value checks (ranges, choices) are the dataclasses'
own and raise ``ValueError`` naming the field.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import types
import typing
from collections.abc import Callable
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from snnctl.baselines.ppo_config import PPOConfig
from snnctl.cli import CONF_DIR
from snnctl.controllers.base import CONTROLLERS
from snnctl.experiments.curves import LearningCurveSpec
from snnctl.hardware.config import SerialConfig
from snnctl.metrics import MetricsParams
from snnctl.plants.base import PLANTS
from snnctl.spec import RunSpec, TrainingSpec
from snnctl.tasks import TASKS, task_kind

SCHEMA_GROUP = "schema"
"""The ConfigStore group holding the schemas (``schema/<group>/<kind>``)."""
DEFAULT_KIND = {"plant": "plate", "task": "plate"}
"""The kind of a ``plant`` / ``task`` node without a ``kind`` key."""
NODES: dict[str, tuple[type, tuple[str, ...]]] = {
    "eval": (MetricsParams, ("fs_hz", "target_half_width_m")),
    "serial": (SerialConfig, ()),
    "ppo": (PPOConfig, ()),
}
"""The nodes of one dataclass each (not a kind's): group -> (dataclass, fields left out of the
CLI because the plant derives them)."""
SUMMARY_KEYS = ("time_in_target_frac", "time_to_target_s", "std_error_x_m", "std_error_y_m",
                "episodes", "solved_at_episode", "decision_us_p50")
"""The metrics a finished run prints (those its plant has)."""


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


@dataclasses.dataclass
class ReportSchema:
    """The comparison report a sweep writes when it ends (``report.*``)."""

    out: str | None = None
    """Its folder inside the sweep's folder (None: no report; ``report.out=report`` on any
    sweep writes one)."""
    group_by: list[str] = dataclasses.field(default_factory=list)
    """Keys the runs are grouped by, besides the controller (a metrics key or an override)."""


RUN_NODES = ("mode", "plant_kind", "plant", "task", "controller", "controller_config",
             "metrics", "serial", "ppo", "config_text", "train")
"""``RunSpec`` fields that are config nodes (or derived), not top-level keys."""


def run_schema() -> type:
    """Top-level keys: ``RunSpec``'s scalar fields (documented there and in
    ``conf/config.yaml``), ``resume``, the training phase ``train``, the experiments' nodes
    ``learning_curve`` (None: not a learning-curve job) and ``comparison``, and one node per
    config group."""
    base = schema_of(RunSpec, "RunScalars", exclude=RUN_NODES)
    train = schema_of(TrainingSpec, "TrainingSchema")
    curve = schema_of(LearningCurveSpec, "LearningCurveSchema")
    nodes = [("resume", str | None, dataclasses.field(default=None)),
             ("mode", ModeSchema, dataclasses.field(default_factory=ModeSchema)),
             ("train", train, dataclasses.field(default_factory=train)),
             ("learning_curve", curve | None, dataclasses.field(default=None)),
             ("comparison", ComparisonSchema | None, dataclasses.field(default=None)),
             ("report", ReportSchema, dataclasses.field(default_factory=ReportSchema))]
    nodes += [(name, Any, dataclasses.field(default=None))
              for name in ("plant", "task", "controller", "eval", "serial", "ppo")]
    return dataclasses.make_dataclass("RunSchema", nodes, bases=(base,))


def kind_schemas() -> dict[str, dict[str, tuple[type, tuple[tuple[str, Any, Any], ...]]]]:
    """group -> kind -> (dataclass, extra fields) of every schema: the nodes' and the kinds'
    (a plant's and a task's with its ``kind``, a controller's with its ``name``)."""
    out: dict[str, dict[str, tuple[type, tuple[tuple[str, Any, Any], ...]]]] = {
        group: {"default": (cls, ())} for group, (cls, _) in NODES.items()}
    out["plant"] = {n: (PLANTS.get(n).params_type, (("kind", str, n),)) for n in PLANTS}
    out["task"] = {n: (k.config_type, (("kind", str, n),)) for n, k in TASKS.items()}
    controllers: dict[str, tuple[type, tuple[tuple[str, Any, Any], ...]]] = {}
    for n in CONTROLLERS:
        config_type = CONTROLLERS.get(n).config_type
        controllers[n] = (config_type or _no_fields(n), (("name", str, n),))
    out["controller"] = controllers
    return out


def _no_fields(name: str) -> type:
    return dataclasses.make_dataclass(f"{name}_fields", [])


def register_schemas() -> None:
    """Register the generated schemas in Hydra's ConfigStore (``schema/<group>/<kind>``)."""
    cs = ConfigStore.instance()
    cs.store(name="run_schema", node=run_schema())
    for group, kinds in kind_schemas().items():
        exclude = NODES[group][1] if group in NODES else ()
        for name, (cls, extra) in kinds.items():
            cs.store(group=f"{SCHEMA_GROUP}/{group}", name=name,
                     node=schema_of(cls, f"{group}_{name}_schema", exclude, extra))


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


def container(node: Any, group: str) -> dict[str, Any]:
    """The config node ``group`` as a plain dict (interpolations resolved); None gives {}."""
    if node is None:
        return {}
    return _str_keyed(OmegaConf.to_container(node, resolve=True), group)


def _is_tuple_type(tp: Any) -> bool:
    """True for ``tuple[...]`` and ``tuple[...] | None`` (or ``Optional[Tuple[...]]``)
    annotations."""
    args = typing.get_args(tp) if _is_union(tp) else (tp,)
    return any(typing.get_origin(a) is tuple for a in args)


def typed(group: str, cls: type, values: dict[str, Any]) -> Any:
    """``cls(**values)`` with lists turned into tuples; errors name the config path (an
    unknown field: with the closest known one)."""
    fields = [f.name for f in dataclasses.fields(cls) if f.init]
    for key in values:
        if key not in fields:
            close = difflib.get_close_matches(key, fields, n=1)
            hint = f"did you mean {close[0]}?" if close else f"allowed: {fields}"
            raise ValueError(f"{group}: {key!r} is not a field of {cls.__name__}; {hint}")
    hints = typing.get_type_hints(cls)
    kwargs = {k: tuple(v) if isinstance(v, list) and _is_tuple_type(hints.get(k)) else v
              for k, v in values.items()}
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{group}: {exc}") from None
    except TypeError as exc:
        raise ValueError(f"{group}: {exc}") from None


def _kind_values(values: dict[str, Any], group: str) -> tuple[str, dict[str, Any]]:
    """(the node's ``kind``, its other fields)."""
    values = dict(values)
    return str(values.pop("kind", DEFAULT_KIND[group])), values


def _plant(values: dict[str, Any]) -> tuple[str, Any]:
    kind, fields = _kind_values(values, "plant")
    return kind, typed(f"plant ({kind})", PLANTS.get(kind).params_type, fields)


def _task(values: dict[str, Any]) -> Any:
    kind, fields = _kind_values(values, "task")
    return typed(f"task ({kind})", task_kind(kind).config_type, fields)


def _controller_config(values: dict[str, Any]) -> tuple[str, Any]:
    values = dict(values)
    name = values.pop("name", None)
    if not isinstance(name, str) or name not in CONTROLLERS:
        raise ValueError(f"controller={name!r} is unknown; allowed: {list(CONTROLLERS)}")
    cls = CONTROLLERS.get(name).config_type
    return name, (typed(f"controller ({name})", cls, values) if cls is not None else None)


def build_spec(cfg: Any, config_text: str = "") -> RunSpec:
    """The typed :class:`~snnctl.spec.RunSpec` of a composed Hydra config."""
    plant_kind, plant = _plant(container(cfg.plant, "plant"))
    task = _task(container(cfg.task, "task"))
    kind = PLANTS.get(plant_kind)
    try:
        metrics = kind.metrics_params(plant, task, container(cfg.eval, "eval"))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"eval: {exc}") from None
    name, ctrl_cfg = _controller_config(container(cfg.controller, "controller"))
    serial = None
    if cfg.mode.name == "serial":
        serial = typed("serial", SerialConfig, container(cfg.serial, "serial"))
    ppo = typed("ppo", PPOConfig, container(cfg.ppo, "ppo"))
    train = typed("train", TrainingSpec, container(cfg.train, "train"))
    try:
        return RunSpec(mode=cfg.mode.name, seed=cfg.seed, steps=cfg.steps,
                       episode_steps=cfg.episode_steps, episodes=cfg.episodes,
                       plant_kind=plant_kind, plant=plant, task=task, controller=name,
                       controller_config=ctrl_cfg, metrics=metrics, serial=serial, ppo=ppo,
                       checkpoint=cfg.checkpoint, ppo_cache_dir=cfg.ppo_cache_dir,
                       checkpoint_every=cfg.checkpoint_every, tb_every=cfg.tb_every,
                       tb_scalar_every=cfg.tb_scalar_every, log_every=cfg.log_every,
                       progress=cfg.progress, plots=cfg.plots, config_text=config_text,
                       train=train, snapshot_steps=tuple(cfg.snapshot_steps))
    except ValueError as exc:
        raise ValueError(f"run: {exc}") from None


def _controller_preset(values: dict[str, Any]) -> Any:
    name, config = _controller_config(values)
    if config is None:
        with_one = [n for n in CONTROLLERS if CONTROLLERS.get(n).config_type is not None]
        raise ValueError(f"controller {name!r} has no config dataclass; those with one: "
                         f"{with_one}")
    return config


def preset(group: str, name: str) -> Any:
    """The typed object of the config ``conf/<group>/<name>.yaml`` (its own values over the
    dataclass defaults of its kind; interpolations of other groups are left to their
    defaults): what ``<group>=<name>`` gives on the command line, for benchmarks and tests.
    For the ``controller`` group: the config dataclass of the controller it names."""
    builders: dict[str, Callable[[dict[str, Any]], Any]] = {
        "plant": lambda v: _plant(v)[1], "task": _task, "controller": _controller_preset}
    for g, (cls, _) in NODES.items():
        builders[g] = functools.partial(typed, g, cls)
    if group not in builders:
        raise ValueError(f"group={group!r} has no dataclass schema; allowed: "
                         f"{sorted(builders)}")
    path = CONF_DIR / group / f"{name}.yaml"
    if not path.is_file():
        raise ValueError(f"{group}={name!r} is unknown; allowed: "
                         f"{sorted(p.stem for p in path.parent.glob('*.yaml'))}")
    values = _str_keyed(OmegaConf.to_container(OmegaConf.load(path), resolve=False), str(path))
    values.pop("defaults", None)
    values = {k: v for k, v in values.items() if not (isinstance(v, str) and v.startswith("${"))}
    return builders[group](values)
