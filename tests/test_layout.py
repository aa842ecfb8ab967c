"""The package layers hold: each package imports only the packages below it (ARCHITECTURE.md)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROJECT = ("aclkit", "policy", "pipeline", "eval", "orchestrate")
# What each package may import of the project. aclkit is the core; policy reads only the scene folders that
# pipeline writes, never pipeline itself; pipeline uses policy's fast renderer and TSDF fusion to plan scans;
# eval runs policy's environment; orchestrate drives them all.
ALLOWED = {
    "aclkit": {"aclkit"},
    "policy": {"aclkit", "policy"},
    "pipeline": {"aclkit", "policy", "pipeline"},
    "eval": {"aclkit", "policy", "eval"},
    "orchestrate": set(PROJECT),
}
# Modules allowed past LONG_MODULE lines, each one concept that cutting would scatter.
LONG_MODULE = 660
ONE_CONCEPT: dict[str, str] = {
}


def project_imports(path: Path) -> set[str]:
    """Top-level project packages that ``path`` imports anywhere (module level or inside functions)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found & set(PROJECT)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_a_package_imports_only_the_layers_below_it(package):
    offenders = {}
    for path in sorted((REPO / package).rglob("*.py")):
        above = project_imports(path) - ALLOWED[package]
        if above:
            offenders[str(path.relative_to(REPO))] = sorted(above)
    assert offenders == {}


def test_the_layer_check_sees_an_import_above(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("def f():\n    from orchestrate.build import build_dataset\n    import policy.agent.env\n")
    assert project_imports(path) == {"orchestrate", "policy"}


def test_modules_stay_small():
    long = {}
    for package in (*PROJECT, "blender_addon"):
        for path in (REPO / package).rglob("*.py"):
            rel = str(path.relative_to(REPO))
            n = len(path.read_text().splitlines())
            if n > LONG_MODULE and rel not in ONE_CONCEPT:
                long[rel] = n
    assert long == {}, f"modules over {LONG_MODULE} lines: cut them by concept, or say in ONE_CONCEPT why not"
