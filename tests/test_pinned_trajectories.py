"""Behaviour pinned across restructurings: six scenarios, run through the composed config as
the command line runs them, give the trajectories they gave before the code moved (SHA-256 of
their columns, pinned from the code as it was; a column renamed since is read under its new
name, and only the columns both versions have are pinned)."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from snnctl.cli.schemas import CONF_DIR, build_spec, register_schemas
from snnctl.runs import session

PINS = json.loads((Path(__file__).parent / "data" / "pinned_trajectories.json").read_text())


def digest(path: Path, columns: list[str]) -> tuple[str, int]:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    h = hashlib.sha256()
    for c in columns:
        h.update(np.array([float(r[c]) for r in rows], dtype=np.float64).tobytes())
    return h.hexdigest(), len(rows)


@pytest.mark.parametrize("name", sorted(PINS))
def test_the_pinned_scenarios_give_the_same_trajectories_bit_for_bit(name, tmp_path):
    pin = PINS[name]
    register_schemas()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[*pin["args"], "plots=false", "progress=none"])
    run_dir = tmp_path / "run"
    session.run(build_spec(cfg), run_dir)
    assert digest(run_dir / "trajectory.csv", pin["columns"]) == (pin["sha256"], pin["rows"])
