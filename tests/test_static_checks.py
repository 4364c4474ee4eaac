"""The static checks of CI (``.ci/run``) and of ``.pre-commit-config.yaml``: ``ruff check .``
and ``mypy`` with the project's configuration (``pyproject.toml``) report nothing on the
project, and a finding makes them exit non-zero (which fails CI: ``set -e``).

The finding is shown on a copy: a real module and the project's ``pyproject.toml`` in a
temporary project, checked once as it is (the control: clean) and once with an error put
in. The tools are those installed with the project (``python -m ruff``, ``python -m mypy``);
the tests skip when they are not installed.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MODULE = ROOT / "snnctl" / "physics" / "params.py"
"""The module copied (the plant's parameters; standard library only, so mypy checks the
copy in seconds without a cache)."""
FUTURE_IMPORT = "from __future__ import annotations\n"
TIMEOUT_S = 600
"""Generous: a mypy run over the project without its cache takes about a minute."""


def _run(tool: str, args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", tool, *args], cwd=cwd, capture_output=True,
                          text=True, timeout=TIMEOUT_S)


def _project_copy(dest: Path, *, unused_import: bool = False,
                  wrong_return: bool = False) -> Path:
    """A project in ``dest``: the project's ``pyproject.toml`` and the checked packages
    (``snnctl``, ``snnctl.baselines``), ``snnctl`` holding a copy of :data:`MODULE`, with an unused
    import and/or a function returning the wrong type put in when asked."""
    dest.mkdir()
    shutil.copy(ROOT / "pyproject.toml", dest / "pyproject.toml")
    for pkg in ("snnctl",):
        (dest / pkg).mkdir()
        (dest / pkg / "__init__.py").write_text('"""A copy for the static checks\' test."""\n')
    text = MODULE.read_text(encoding="utf-8")
    assert FUTURE_IMPORT in text, f"{MODULE} no longer has {FUTURE_IMPORT!r}: pick a line"
    if unused_import:
        text = text.replace(FUTURE_IMPORT, FUTURE_IMPORT + "\nimport os\n", 1)
    if wrong_return:
        text += "\n\ndef introduced(x: float) -> int:\n    return str(x)\n"
    (dest / "snnctl" / MODULE.name).write_text(text, encoding="utf-8")
    return dest


def test_ruff_reports_nothing_on_the_project():
    pytest.importorskip("ruff")
    proc = _run("ruff", ["check", "."], ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_mypy_reports_nothing_on_the_project():
    pytest.importorskip("mypy")
    proc = _run("mypy", [], ROOT)        # the packages and options of [tool.mypy]
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_ruff_fails_on_an_unused_import(tmp_path):
    pytest.importorskip("ruff")
    clean = _run("ruff", ["check", "--no-cache", "."], _project_copy(tmp_path / "clean"))
    assert clean.returncode == 0, clean.stdout + clean.stderr
    bad = _run("ruff", ["check", "--no-cache", "."],
               _project_copy(tmp_path / "bad", unused_import=True))
    assert bad.returncode != 0
    assert "F401" in bad.stdout and "`os` imported but unused" in bad.stdout, bad.stdout


def test_mypy_fails_on_a_wrong_return_type(tmp_path):
    pytest.importorskip("mypy")
    cache = ["--cache-dir", str(tmp_path / "mypy_cache")]
    clean = _run("mypy", cache, _project_copy(tmp_path / "clean"))
    assert clean.returncode == 0, clean.stdout + clean.stderr
    bad = _run("mypy", cache, _project_copy(tmp_path / "bad", wrong_return=True))
    assert bad.returncode != 0
    assert 'Incompatible return value type (got "str", expected "int")' in bad.stdout, \
        bad.stdout
    assert f"snnctl/{MODULE.name}" in bad.stdout, bad.stdout   # the copy was checked
