"""The configuration reference of the documentation, generated from the typed schemas: every
key of every node (its kind's dataclass), with its type, its default and its docstring (units
are in the names: ``tilt_rad``, ``dt_s``)."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import typing
from typing import Any

from snnctl.cli.schemas import NODES, RUN_NODES, kind_schemas
from snnctl.experiments.curves import LearningCurveSpec
from snnctl.spec import RunSpec, TrainingSpec

INTRO = {
    "plant": "The plant and its physics (`plant=NAME`; `plant.kind` names the plant kind).",
    "task": "What the networks see, do and are rewarded for (`task=NAME`).",
    "controller": "The controller (`controller=NAME`) and its fields (`controller.FIELD=V`).",
    "eval": "The evaluation's parameters (`eval.FIELD=V`; the sample rate and the target's "
            "half width come from the plant and the task).",
    "serial": "The serial link of `mode=serial` (`serial.FIELD=V`).",
    "ppo": "PPO's hyperparameters (`ppo=NAME`, `ppo.FIELD=V`).",
}
"""What each node holds (the heading's paragraph)."""


def field_docs(cls: type) -> dict[str, str]:
    """The docstring of each field of dataclass ``cls`` (the string literal after it in the
    class body; fields of base classes too)."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        body = ast.parse(source).body[0]
        if not isinstance(body, ast.ClassDef):
            continue
        items = body.body
        for node, after in zip(items, items[1:] + [None]):
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and \
                    isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and \
                    isinstance(after.value.value, str):
                out[node.target.id] = " ".join(after.value.value.split())
    return out


def _type_name(tp: Any) -> str:
    text = tp.__name__ if isinstance(tp, type) else str(tp)
    return text.replace("typing.", "").replace("NoneType", "None")


def _default(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        return "(required)"
    if dataclasses.is_dataclass(value):
        return "(its defaults)"
    return f"`{value!r}`"


def fields_table(cls: type, prefix: str, exclude: tuple[str, ...] = ()) -> list[str]:
    """A Markdown table of the init fields of ``cls`` (keys ``prefix``FIELD)."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    rows = ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
    for f in dataclasses.fields(cls):
        if not f.init or f.name in exclude:
            continue
        meaning = docs.get(f.name, "").replace("|", "\\|")
        rows.append(f"| `{prefix}{f.name}` | `{_type_name(hints[f.name])}` | {_default(f)} | "
                    f"{meaning} |")
    return rows


def config_reference() -> str:
    """The Markdown of the configuration reference (every node, every kind, every key)."""
    lines = ["## Top-level keys", "",
             "`KEY=VALUE` on the command line (`snnctl --cfg job` shows the composed config).",
             ""]
    lines += fields_table(RunSpec, "", exclude=RUN_NODES) + [""]
    lines += ["### `train`: a training phase before the scored steps", ""]
    lines += fields_table(TrainingSpec, "train.") + [""]
    lines += ["### `learning_curve`: the learning-curve experiment's plan", ""]
    lines += fields_table(LearningCurveSpec, "learning_curve.") + [""]
    for group, kinds in kind_schemas().items():
        lines += [f"## `{group}`", "", INTRO.get(group, ""), ""]
        exclude = NODES[group][1] if group in NODES else ()
        for name, (cls, _) in sorted(kinds.items()):
            if len(kinds) > 1:
                lines += [f"### {group} kind `{name}` (`{cls.__name__}`)", ""]
            if not dataclasses.fields(cls):
                lines += ["No fields.", ""]
                continue
            lines += fields_table(cls, f"{group}.", exclude) + [""]
    return "\n".join(lines)
