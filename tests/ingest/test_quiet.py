"""-q keeps the console quiet on success but never hides what went wrong (issue 12, item 6)."""

from __future__ import annotations

from pathlib import Path

import pytest
from factories import LogSpec, write_log

from flowpro_data.ingest.cli import main as ingest_main


@pytest.fixture(scope="module")
def good_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "good.mcap"
    write_log(path, LogSpec(cameras=()), seed=0)
    return path


def test_quiet_success_prints_nothing(good_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert ingest_main([str(good_log), "--out", str(tmp_path / "ds"), "-q", "--codec", "h264"]) == 0
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""


def test_quiet_still_prints_every_rejected_log(good_log: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a log")
    assert ingest_main([str(good_log), str(bad), "--out", str(tmp_path / "ds"), "-q"]) == 1
    out = capsys.readouterr()
    assert out.out == ""
    assert f"{bad}: rejected:" in out.err and "not an MCAP file" in out.err
    assert str(good_log) + ":" not in out.err  # the log that went well stays quiet


def test_quiet_run_that_ingests_nothing_says_why(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "empty.mcap"
    bad.write_bytes(b"")
    assert ingest_main([str(bad), "--out", str(tmp_path / "ds"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "the file is empty (0 bytes)" in err and "was not changed" in err


def test_quiet_still_prints_usage_errors(good_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "ds").mkdir()
    assert ingest_main([str(good_log), "--out", str(tmp_path / "ds"), "-q"]) == 2
    assert "exists; pass --append" in capsys.readouterr().err
