"""Reruns of training (issue 11 item 5): a finished round or offline run reruns as a no-op that says so, a
rerun of other data, init or settings is refused with the differences listed (or starts afresh with
--overwrite), and a resumed round's metrics hold every step once."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from train_fixtures import MiniPipeline
from train_helpers import TOY_CFG, flat_params, killed_at_step, resume_setup, toy_tuples

from flowpro_data.train.cli import main
from flowpro_data.train.policy import FlowPolicy
from flowpro_data.train.trainer import TrainConfig, train_round

OFFLINE = ["--pairs-round", "1", "--method", "rpro", "--steps", "6", "--batch-size", "8", "--seed", "3"]


def rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_resumed_round_writes_every_step_once(tmp_path: Path) -> None:
    cfg = TrainConfig(method="rpro", steps=30, batch_size=20, lr=1e-3, warmup_steps=5)
    buffers, ref, straight, resumed = resume_setup()
    train_round(straight, ref, buffers, 1, cfg, metrics_path=tmp_path / "a.jsonl", state_dir=tmp_path / "a",
                save_every=10)
    with killed_at_step(24):
        train_round(resumed, ref, buffers, 1, cfg, metrics_path=tmp_path / "b.jsonl", state_dir=tmp_path / "b",
                    save_every=10)
    assert [r["step"] for r in rows(tmp_path / "b.jsonl")] == list(range(24))  # saved at 20: 20..23 rerun
    train_round(FlowPolicy(TOY_CFG), ref, buffers, 1, cfg, metrics_path=tmp_path / "b.jsonl", state_dir=tmp_path / "b",
                save_every=10)
    assert [r["step"] for r in rows(tmp_path / "b.jsonl")] == list(range(30))
    assert rows(tmp_path / "b.jsonl") == rows(tmp_path / "a.jsonl")  # the very numbers of the uninterrupted run


def test_finished_round_reruns_as_a_no_op(tmp_path: Path) -> None:
    cfg = TrainConfig(method="sft", steps=12, batch_size=8, warmup_steps=2)
    buffers = {"sft": toy_tuples(64, 7, True)}
    torch.manual_seed(0)
    policy = FlowPolicy(TOY_CFG)
    train_round(policy, None, buffers, 0, cfg, metrics_path=tmp_path / "m.jsonl", state_dir=tmp_path / "s")
    after = flat_params(policy)
    metrics = (tmp_path / "m.jsonl").read_bytes()
    again = FlowPolicy(TOY_CFG)
    res = train_round(again, None, buffers, 0, cfg, metrics_path=tmp_path / "m.jsonl", state_dir=tmp_path / "s")
    assert (tmp_path / "m.jsonl").read_bytes() == metrics
    assert torch.equal(flat_params(again), after) and len(res.losses) == 12  # the saved weights, no extra steps


def offline(mini: MiniPipeline, out: Path, *extra: str) -> list[str]:
    return ["--dataset", str(mini.rollouts), "--init", str(mini.sft_ckpt), "--out", str(out), *OFFLINE, *extra]


def test_finished_offline_run_reruns_as_a_no_op(mini: MiniPipeline, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(offline(mini, out, "-q")) == 0
    files = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert main(offline(mini, out)) == 0
    assert f"{out} is finished already (same data, init, method and settings): nothing to do" in \
        capsys.readouterr().out
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == files
    assert len(rows(out / "metrics.jsonl")) == 6


def test_offline_rerun_of_other_data_init_or_settings_is_refused(mini: MiniPipeline, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(offline(mini, out, "-q")) == 0
    capsys.readouterr()
    weights = (out / "checkpoint" / "model.safetensors").read_bytes()
    assert main(offline(mini, out, "--lr", "1e-3", "-q")) == 2
    err = capsys.readouterr().err
    assert f"flowpro-train: error: {out} holds a run of other data, init or settings (train.lr: 0.0003 -> 0.001)" \
        in err and "--overwrite" in err
    other_init = tmp_path / "other_init"
    shutil.copytree(mini.sft_ckpt, other_init)
    argv = ["--dataset", str(mini.rollouts), "--init", str(other_init), "--out", str(out), *OFFLINE, "-q"]
    assert main(argv) == 2
    assert f"(init: \"{mini.sft_ckpt.resolve()}\" -> \"{other_init.resolve()}\")" in capsys.readouterr().err
    assert (out / "checkpoint" / "model.safetensors").read_bytes() == weights  # nothing was touched
    (out / "keep.txt").write_text("mine")
    assert main(offline(mini, out, "--lr", "1e-3", "--overwrite", "-q")) == 0
    assert json.loads((out / "run.json").read_text())["train"]["lr"] == 1e-3
    assert [r["step"] for r in rows(out / "metrics.jsonl")] == list(range(6))  # afresh, not appended
    assert (out / "checkpoint" / "model.safetensors").read_bytes() != weights
    assert (out / "keep.txt").read_text() == "mine"  # --overwrite removes only the run's own files
