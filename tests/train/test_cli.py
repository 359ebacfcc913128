"""flowpro-train end to end: offline mode on a real mini dataset, under accelerate (2 gloo processes) too,
simulator mode in miniature, and bad input."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from train_fixtures import MiniPipeline

from flowpro_data.train.checkpoint import load_checkpoint, save_checkpoint
from flowpro_data.train.cli import main
from flowpro_data.train.policy import FlowPolicy

OFFLINE = ["--pairs-round", "1", "--method", "rpro", "--steps", "6", "--batch-size", "8", "--seed", "3", "-q"]


def offline_args(mini: MiniPipeline, out: Path) -> list[str]:
    return ["--dataset", str(mini.rollouts), "--init", str(mini.sft_ckpt), "--out", str(out), *OFFLINE]


def weights(out: Path) -> dict[str, torch.Tensor]:
    return load_file(str(out / "checkpoint" / "model.safetensors"))


def test_offline_round_writes_checkpoint_metrics_and_reward_plot(mini: MiniPipeline, tmp_path: Path) -> None:
    assert main(offline_args(mini, tmp_path / "run")) == 0
    before = load_file(str(mini.sft_ckpt / "model.safetensors"))
    after = weights(tmp_path / "run")
    assert any(not torch.equal(before[k], after[k]) for k in before)
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 6 and any("r_w" in r and "r_l" in r for r in rows)  # batches with preference tuples
    assert (tmp_path / "run" / "rewards.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads((tmp_path / "run" / "checkpoint" / "config.json").read_text())["training"]
    assert meta["method"] == "rpro" and meta["init"] == str(mini.sft_ckpt)


def test_two_gloo_processes_match_one_with_the_same_global_batch(mini: MiniPipeline, tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "FLOWPRO_NO_PROGRESS": "1"}
    module = ["-m", "flowpro_data.train.cli"]
    single = subprocess.run([sys.executable, *module, *offline_args(mini, tmp_path / "one")],
                            env=env, capture_output=True, text=True, timeout=300)
    assert single.returncode == 0, single.stderr[-2000:]
    launch = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
              "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
              "--main_process_port", "29517", *module, *offline_args(mini, tmp_path / "two")]
    double = subprocess.run(launch, env=env, capture_output=True, text=True, timeout=300)
    assert double.returncode == 0, double.stderr[-3000:]
    processes = [json.loads((tmp_path / run / "checkpoint" / "config.json").read_text())["training"]["processes"]
                 for run in ("one", "two")]
    assert processes == [1, 2]
    one, two = weights(tmp_path / "one"), weights(tmp_path / "two")
    assert one.keys() == two.keys()
    for k in one:
        torch.testing.assert_close(two[k], one[k], rtol=1e-4, atol=1e-6)
    before = load_file(str(mini.sft_ckpt / "model.safetensors"))
    assert any(not torch.equal(before[k], two[k]) for k in before)  # it did train


def test_offline_mode_needs_dataset_round_and_init(mini: MiniPipeline, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--dataset", str(mini.rollouts), "--out", str(tmp_path / "x"), "--pairs-round", "1", "-q"]) == 2
    assert "offline mode needs --dataset, --pairs-round and --init; missing --init" in capsys.readouterr().err
    assert main(["--dataset", str(mini.rollouts), "--init", str(mini.sft_ckpt), "--out", str(tmp_path / "y"),
                 "--pairs-round", "2", "-q"]) == 2
    assert "round-002.parquet does not exist" in capsys.readouterr().err
    assert main(["--dataset", str(mini.rollouts), "--init", str(tmp_path), "--out", str(tmp_path / "z"),
                 "--pairs-round", "1", "-q"]) == 2
    assert "is not a flowpro checkpoint" in capsys.readouterr().err


def test_simulator_mode_runs_round_0_and_a_round_then_resumes(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    argv = ["--method", "rpro", "--rounds", "1", "--expert-episodes", "2", "--rollout-episodes", "2",
            "--eval-episodes", "1", "--sft-steps", "10", "--steps", "4", "--batch-size", "8", "--time-limit", "6",
            "--workers", "1", "--out", str(out)]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert "round 0: SFT on" in first and "round 1: rolling out the round-0 policy for 2 episodes" in first
    summary = json.loads((out / "summary.json").read_text())
    assert [r["round"] for r in summary] == [0, 1] and summary[1]["method"] == "rpro"
    for k in (0, 1):
        evals = json.loads((out / f"round-00{k}" / "eval.json").read_text())
        assert [e["split"] for e in evals] == ["id", "ood", "id-noise1", "ood-noise1"]
        assert all(e["n"] == 1 for e in evals)
        assert [e["noise_scale"] for e in evals] == [0.0, 0.0, 1.0, 1.0]
        assert (out / f"round-00{k}" / "checkpoint" / "model.safetensors").exists()
    assert (out / "round-001" / "dataset" / "meta" / "info.json").exists()
    lines = (out / "metrics.jsonl").read_text().count("\n")
    assert lines == 10 + 4
    assert main(argv) == 0  # everything exists: nothing is recomputed
    again = capsys.readouterr().out
    assert "rolling out" not in again and "SFT on" not in again
    assert (out / "metrics.jsonl").read_text().count("\n") == lines
    def table(text: str) -> list[str]:
        return [ln for ln in text.splitlines() if ln.split()[:2] in (["0", "sft"], ["1", "rpro"])]

    assert len(table(first)) == 2 and table(again) == table(first)  # the same evaluation table


def test_horizon_mismatch_and_a_damaged_init_are_explained(mini: MiniPipeline, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    policy, _ = load_checkpoint(mini.sft_ckpt)
    short = save_checkpoint(FlowPolicy(replace(policy.cfg, horizon=20)), tmp_path / "h20")
    argv = ["--dataset", str(mini.rollouts), "--out", str(tmp_path / "run"), *OFFLINE]
    assert main([*argv, "--init", str(short)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"flowpro-train: error: {short} predicts chunks of 20 steps x 12 actions but "
                          f"{mini.rollouts / 'pairs' / 'round-001.parquet'} holds chunks of 30 x 12: rebuild the "
                          "pairs with flowpro-build-pairs --horizon 20")
    cut = tmp_path / "cut"
    shutil.copytree(mini.sft_ckpt, cut)
    data = (cut / "model.safetensors").read_bytes()
    (cut / "model.safetensors").write_bytes(data[:-1000])
    assert main([*argv, "--init", str(cut)]) == 2
    err = capsys.readouterr().err
    assert f"{cut / 'model.safetensors'}: truncated" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()
