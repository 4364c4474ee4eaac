"""The package's structure holds: no import cycle between modules (function-local imports
counted), the layers of the import-linter contract (a broken one is reported), few
function-local imports and each with its reason, and no reference to files outside the
repository."""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest
import tomllib

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "snnctl"
MAX_LOCAL_IMPORTS = 30
"""Function-local imports allowed in the package (each defers a heavy dependency)."""


def import_cycles(package: str, path: Path) -> list[list[str]]:
    """The strongly connected components of more than one module of ``package`` (found on
    ``path``): every import cycle, function-local imports included (imports under
    ``TYPE_CHECKING`` are not executed and are left out)."""
    sys.path.insert(0, str(path))
    try:
        graph = grimp.build_graph(package, exclude_type_checking_imports=True, cache_dir=None)
    finally:
        sys.path.remove(str(path))
    edges = {m: {d for d in graph.find_modules_directly_imported_by(m) if d in graph.modules}
             for m in graph.modules}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:           # Tarjan's algorithm
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for module in sorted(edges):
        if module not in index:
            visit(module)
    return found


def test_no_import_cycle_between_the_packages_modules():
    assert import_cycles("snnctl", ROOT) == []


def test_a_cycle_through_a_function_local_import_is_found(tmp_path):
    pkg = tmp_path / "cyclic"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from cyclic import b\n")
    (pkg / "b.py").write_text("def f():\n    from cyclic import a  # hidden\n    return a\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                              "    from cyclic import a\n")
    assert import_cycles("cyclic", tmp_path) == [["cyclic.a", "cyclic.b"]]


def _local_imports(path: Path) -> list[tuple[int, str]]:
    lines = path.read_text(encoding="utf-8").splitlines()
    out = []
    for fn in ast.walk(ast.parse("\n".join(lines))):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    out.append((node.lineno, lines[node.lineno - 1]))
    return out


def test_function_local_imports_are_few_and_each_says_why():
    found = [(p.relative_to(ROOT), n, line) for p in sorted(PACKAGE.rglob("*.py"))
             for n, line in _local_imports(p)]
    assert len(found) <= MAX_LOCAL_IMPORTS, found
    without_reason = [f"{p}:{n}" for p, n, line in found if "#" not in line]
    assert without_reason == []


def test_the_layers_contract_holds_and_a_broken_one_is_reported(tmp_path):
    lint = shutil.which("lint-imports")
    if lint is None:
        pytest.skip("import-linter is not installed")
    ok = subprocess.run([lint], cwd=ROOT, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stdout[-3000:]
    copy = tmp_path / "project"
    shutil.copytree(PACKAGE, copy / "snnctl", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", copy / "pyproject.toml")
    metrics = copy / "snnctl" / "metrics.py"     # a core module importing the run folders
    metrics.write_text(metrics.read_text() + "\nfrom snnctl.runs import session  # noqa\n")
    broken = subprocess.run([lint], cwd=copy, capture_output=True, text=True,
                            env={"PYTHONPATH": str(copy), "PATH": str(Path(lint).parent)})
    assert broken.returncode != 0
    assert "snnctl.metrics -> snnctl.runs.session" in broken.stdout


OUTSIDE = re.compile(r"\.\./shared|shared/spec|shared/design|shared/tools")


def test_no_docstring_or_comment_names_a_file_outside_the_repository():
    named = [f"{p.relative_to(ROOT)}:{n}" for p in sorted(PACKAGE.rglob("*"))
             if p.suffix in (".py", ".yaml") for n, line in
             enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if OUTSIDE.search(line)]
    assert named == []


def contract_rooms() -> list[str]:
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    layered = next(c for c in contracts["contracts"] if c["type"] == "layers")
    return [room.strip() for layer in layered["layers"] for room in layer.split("|")]


def test_the_documented_rooms_are_the_contracts_and_every_package_room_is_in_it():
    page = (ROOT / "docs" / "reference" / "architecture.md").read_text(encoding="utf-8")
    documented = ["snnctl." + r for r in re.findall(r"^### `(\w+)`$", page, re.MULTILINE)]
    rooms = contract_rooms()
    assert sorted(documented) == sorted(rooms)
    on_disk = {f"snnctl.{p.stem if p.is_file() else p.name}" for p in PACKAGE.iterdir()
               if (p.is_dir() and (p / "__init__.py").exists()) or
               (p.suffix == ".py" and p.name != "__init__.py")}
    assert on_disk - {"snnctl.conf"} == set(rooms)
