"""The repository's docs stand alone: no citation of files outside it, every stage and path they name exists."""

from __future__ import annotations

import re
import subprocess
import tomllib
from pathlib import Path

import pytest

import flowpro_data

ROOT = Path(__file__).resolve().parents[1]
OUTSIDE_FILES = ("RESEARCH.md", "DESIGN.md")
"""Notes kept beside the repository while it was built; never part of it, so nothing may cite them."""


def _tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [ROOT / p for p in out.decode().split("\0") if p]


def test_no_file_outside_tests_cites_files_that_are_not_in_the_repository() -> None:
    files = [p for p in _tracked_files() if p.relative_to(ROOT).parts[0] != "tests" and p.is_file()]
    assert len(files) > 50
    citing = []
    for path in files:
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue  # images, binary results
        for lineno, line in enumerate(text.splitlines(), 1):
            if any(name in line for name in OUTSIDE_FILES):
                citing.append(f"{path.relative_to(ROOT)}:{lineno}: {line.strip()}")
    assert not citing, "cite the papers or the repository's docs instead:\n" + "\n".join(citing)


def test_the_package_docstring_names_every_command() -> None:
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    doc = flowpro_data.__doc__ or ""
    assert len(scripts) >= 6
    missing = [name for name in scripts if f"``{name}" not in doc]
    assert not missing, f"flowpro_data/__init__.py does not name {missing}"
    assert "--from-lerobot" in doc


def test_every_repository_path_the_docs_name_exists() -> None:
    docs = [ROOT / "README.md", ROOT / "docs" / "method.md", ROOT / "datasets" / "README.md",
            ROOT / "viewers" / "README.md"]
    named = set()
    for doc in docs:
        named |= set(re.findall(r"\b((?:flowpro_data|schemas|pipelines|bench|docs)/[\w./-]*\w)", doc.read_text()))
    assert len(named) > 10
    missing = sorted(p for p in named if not (ROOT / p).exists() and "*" not in p and "KKK" not in p)
    assert not missing, f"the docs name paths that do not exist: {missing}"
