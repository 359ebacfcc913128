"""The CLI generator: every command's parser comes from its config dataclass, explains every option, accepts
the README's commands, and turns config errors into exit status 2 while letting bugs through."""

from __future__ import annotations

import argparse
import re
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pytest

from flowpro_data.cli_config import Cli, ConfigParser, option, parse_size, run_cli
from flowpro_data.errors import DatasetError, UsageError

ROOT = Path(__file__).resolve().parents[1]


def parsers() -> dict[str, argparse.ArgumentParser]:
    from flowpro_data.fpo.cli import build_parser as fpo
    from flowpro_data.ingest.cli import build_parser as ingest
    from flowpro_data.pairs.cli import build_parser as pairs
    from flowpro_data.sim.cli import build_parser as sim
    from flowpro_data.train.cli import build_parser as train
    from flowpro_data.view.cli import build_parser as view

    return {"flowpro-sim-record": sim(), "flowpro-ingest": ingest(), "flowpro-build-pairs": pairs(),
            "flowpro-view": view(), "flowpro-train": train(), "flowpro-fpo": fpo()}


@pytest.mark.parametrize("prog", ["flowpro-sim-record", "flowpro-ingest", "flowpro-build-pairs", "flowpro-view",
                                  "flowpro-train", "flowpro-fpo"])
def test_every_option_is_explained(prog: str) -> None:
    parser = parsers()[prog]
    assert parser.prog == prog
    unexplained = [a.option_strings or a.metavar for a in parser._actions if not (a.help or "").strip()]
    assert unexplained == []
    parser.format_help()  # no stray % in a help text


def readme_commands() -> list[tuple[str, list[str]]]:
    """Every flowpro-* command line in README.md's and the CLIs' examples (continuations joined)."""
    text = (ROOT / "README.md").read_text()
    from flowpro_data.ingest.cli import EPILOG
    from flowpro_data.train.cli import EXAMPLES

    text += "\n" + EPILOG + "\n" + EXAMPLES
    text = text.replace("\\\n", " ")
    found = []
    for line in text.splitlines():
        m = re.match(r"\s*(?:\.venv/bin/)?(flowpro-[a-z-]+)\s+(.*)", line)
        if m and not line.lstrip().startswith("|"):
            args = shlex.split(m.group(2), comments=True)
            found.append((m.group(1), args))
    return found


def test_readme_commands_still_parse() -> None:
    commands = readme_commands()
    assert {p for p, _ in commands} >= {"flowpro-sim-record", "flowpro-ingest", "flowpro-train"}
    ps = parsers()
    for prog, args in commands:
        ps[prog].parse_args(args)  # SystemExit(2) on an unknown or malformed flag


@dataclass(frozen=True)
class Inner:
    lr: float = 0.1
    """Learning rate."""
    seed: int = 0
    """Inner seed."""
    mode: Literal["a", "b"] = "a"
    """The mode."""


@dataclass(frozen=True)
class Outer:
    out: Path = option(metavar="DIR")
    """Where."""
    seed: int = 0
    """Outer seed."""
    inner: Inner = option(default_factory=lambda: Inner(lr=0.5), prefix="")
    nested: Inner = option(default_factory=Inner)
    size: tuple[int, int] = option((2, 3), parse=parse_size)
    """A size."""
    names: tuple[str, ...] = option((), positional=True)
    """Names."""
    on: bool = True
    """Switch."""

    def __post_init__(self) -> None:
        if self.inner.lr <= 0:
            raise UsageError(f"lr must be > 0, got {self.inner.lr}")


def test_nested_flattened_shared_and_defaults() -> None:
    cp = ConfigParser(Outer, prog="t")
    cfg, _ = cp.parse(["x", "y", "--out", "o", "--seed", "4", "--lr", "0.25", "--nested-mode", "b",
                       "--size", "5x6", "--no-on"])
    assert cfg == Outer(out=Path("o"), seed=4, inner=Inner(lr=0.25, seed=4), nested=Inner(mode="b"), size=(5, 6),
                        names=("x", "y"), on=False)
    cfg, _ = cp.parse(["--out", "o"])
    assert cfg.inner == Inner(lr=0.5) and cfg.names == () and cfg.on  # the nested default instance is kept
    helps = cp.option_helps()
    assert helps["--lr"] == "Learning rate. (default 0.5)" and helps["--nested-lr"] == "Learning rate. (default 0.1)"
    assert "--nested-mode" in helps and "{a,b}" in cp.parser.format_help()


def test_base_values_lose_to_the_command_line() -> None:
    cp = ConfigParser(Outer, prog="t")
    cfg, _ = cp.parse(["--out", "o", "--lr", "2"], base={"inner": {"lr": 1.0, "mode": "b"}, "seed": 9})
    assert cfg.inner == Inner(lr=2.0, mode="b") and cfg.seed == 9


def test_config_errors_exit_2_and_bugs_are_not_hidden(capsys: pytest.CaptureFixture[str]) -> None:
    cp = ConfigParser(Outer, prog="t")
    assert run_cli("t", lambda: cp.parse(["--out", "o", "--lr", "-1"]) and 0) == 2
    assert capsys.readouterr().err.strip() == "t: error: lr must be > 0, got -1.0"
    assert run_cli("t", lambda: cp.parse(["--out", "o", "--size", "big"]) and 0) == 2
    assert capsys.readouterr().err.strip() == "t: error: --size: expected HEIGHTxWIDTH such as 240x320, found 'big'"

    def missing_file() -> int:
        raise DatasetError("d is missing")

    assert run_cli("t", missing_file) == 2

    def bug() -> int:
        raise ValueError("a bug")

    with pytest.raises(ValueError, match="a bug"):
        run_cli("t", bug)


def test_overrides_describe_a_library_config() -> None:
    cp = ConfigParser(Inner, prog="t", overrides={"seed": Cli(hidden=True), "lr": Cli(flags=("--rate",))})
    cfg, _ = cp.parse(["--rate", "3"])
    assert cfg == Inner(lr=3.0) and "--seed" not in cp.option_helps()


def test_train_config_errors_are_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from flowpro_data.train.cli import main

    assert main(["--out", str(tmp_path / "r"), "--steps", "0", "--method", "rpro"]) == 2
    assert capsys.readouterr().err.strip() == "flowpro-train: error: TrainConfig: steps must be >= 1, got 0"
    assert main(["--out", str(tmp_path / "r"), "--lr", "1e-3", "--lr-final", "1e-2"]) == 2
    assert "need 0 < lr_final <= lr" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_train_cli_nests_the_training_config(tmp_path: Path) -> None:
    from flowpro_data.train.cli import config_parser
    from flowpro_data.train.trainer import TrainConfig

    cfg, _ = config_parser().parse(["--out", str(tmp_path), "--method", "dpo", "--beta", "50", "--lr", "1e-4",
                                    "--steps", "7", "--seed", "2", "--threads", "3", "--time-limit", "6"])
    assert cfg.train.method == "dpo" and cfg.train.weights.beta == 50.0 and cfg.train.final_lr == 2.5e-5
    assert cfg.train.batch_size == 64 and cfg.torch_threads == 3 and cfg.time_limit_s == 6.0
    assert cfg.train_config(1) == TrainConfig(method="dpo", steps=7, batch_size=64, lr=1e-4, seed=2001,
                                              weights=cfg.train.weights)
    sft = cfg.train_config(0)
    assert (sft.method, sft.steps, sft.lr, sft.final_lr, sft.k_draws, sft.seed) == ("sft", 4000, 1e-3, 2.5e-4, 4,
                                                                                      2000)
