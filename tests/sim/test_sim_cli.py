"""flowpro-sim-record end to end."""

from __future__ import annotations

from pathlib import Path

import pytest
from sim_log_reader import read_log

from flowpro_data.sim.cli import main, parse_resolution, session_seed

SMALL = ["--episodes", "1", "--mode", "expert", "--cameras", "top", "--resolution", "32x40"]


def test_records_sessions_and_prints_a_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "logs"
    assert main(["--out", str(out), "--sessions", "2", "--seed", "3", *SMALL]) == 0
    files = sorted(p.name for p in out.iterdir())
    assert files == ["session-000.mcap", "session-001.mcap"]
    first, second = ((out / name).read_bytes() for name in files)
    assert first != second  # each session has its own derived seed
    printed = capsys.readouterr().out
    assert f"wrote 2 session(s) to {out}: 2 episode(s), 2 success(es), 0 intervention(s)" in printed
    log = read_log(out / "session-001.mcap")
    assert log.metadata["flowpro"]["seed"] == str(session_seed(3, 1))
    assert log.topics["/camera/top/compressed"][0].msg.format == "jpeg"


def test_existing_files_need_force(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["--out", str(tmp_path), "--cameras", "none", "--episodes", "1", "--mode", "expert", "-q"]
    assert main(args) == 0
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.strip() == (f"flowpro-sim-record: error: {tmp_path} already holds session-000.mcap; "
                           "pass --force to overwrite")
    assert main([*args, "--force"]) == 0


@pytest.mark.parametrize(("args", "message"), [
    (["--resolution", "480x800"], "resolution 480x800 (height 16..480, width 16..640)"),
    (["--resolution", "big"], "--resolution: expected HEIGHTxWIDTH such as 240x320, found 'big'"),
    (["--cameras", "top,side"], "cameras top, side (valid, each at most once: top, left_wrist, right_wrist)"),
    (["--recipe", "nope"], "recipe 'nope' not found; shipped recipes: sim_bimanual"),
    (["--sessions", "0"], "--sessions must be at least 1, found 0"),
])
def test_bad_input_exits_2_without_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str],
                                             message: str) -> None:
    assert main(["--out", str(tmp_path / "x"), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--out", "--sessions", "--episodes", "--mode", "--ood", "--seed", "--encoding", "--cameras",
                 "--resolution", "--recipe"):
        assert flag in text


def test_helpers() -> None:
    assert parse_resolution("240x320") == (240, 320)
    assert len({session_seed(0, k) for k in range(50)} | {session_seed(1, k) for k in range(50)}) == 100
