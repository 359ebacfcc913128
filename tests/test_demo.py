"""The demo replaces only its own output directory."""

from __future__ import annotations

from pathlib import Path

import pytest

from flowpro_data.demo import DEMO_MARKER, clear_demo_dir
from flowpro_data.errors import UsageError


def test_refuses_a_directory_the_demo_did_not_write(tmp_path: Path) -> None:
    (tmp_path / "keep.txt").write_text("mine")
    with pytest.raises(UsageError, match="was not written by the demo"):
        clear_demo_dir(tmp_path)
    assert (tmp_path / "keep.txt").read_text() == "mine"


def test_refuses_a_file(tmp_path: Path) -> None:
    f = tmp_path / "f.txt"
    f.write_text("x")
    with pytest.raises(UsageError, match="is a file"):
        clear_demo_dir(f)
    assert f.read_text() == "x"


def test_replaces_its_own_output_and_accepts_new_or_empty(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    clear_demo_dir(out)
    assert sorted(p.name for p in out.iterdir()) == [DEMO_MARKER]
    (out / "logs").mkdir()
    (out / "logs" / "a.mcap").write_bytes(b"x")
    clear_demo_dir(out)
    assert sorted(p.name for p in out.iterdir()) == [DEMO_MARKER]
