"""bench/ scripts import the installed package: no sys.path edits, every script importable as bench.<stage>.<name>."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p for p in (ROOT / "bench").rglob("*.py") if "_work" not in p.parts)


def test_there_are_bench_scripts() -> None:
    assert len(SCRIPTS) >= 8


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_bench_script_leaves_sys_path_alone(path: Path) -> None:
    tree = ast.parse(path.read_text())
    edits = [node.lineno for node in ast.walk(tree)
             if isinstance(node, ast.Attribute) and node.attr == "path"
             and isinstance(node.value, ast.Name) and node.value.id == "sys"]
    assert not edits, f"{path.relative_to(ROOT)} touches sys.path at line(s) {edits}: run it as a module instead"


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_bench_script_is_a_module_of_the_bench_package(path: Path) -> None:
    # ``python -m bench.<stage>.<name>`` (the commands in bench/RESULTS.md) needs a package at every level.
    for parent in path.relative_to(ROOT).parents:
        if parent != Path("."):
            assert (ROOT / parent / "__init__.py").exists(), f"{parent}/ is not a package"
