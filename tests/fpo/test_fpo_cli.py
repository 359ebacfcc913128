"""flowpro-fpo end to end: a tiny run writes metrics, checkpoints and the plot; bad usage is explained."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flowpro_data.fpo.cli import build_parser, main
from flowpro_data.fpo.gridworld import GOAL_REWARD
from flowpro_data.train.checkpoint import load_checkpoint

TINY = ["--total-steps", "512", "--num-envs", "2", "--rollout-steps", "128", "--n-samples", "4", "--epochs", "1",
        "--minibatches", "2", "--eval-episodes", "4", "-q"]


def records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_tiny_gridworld_run_writes_metrics_checkpoints_and_plot(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["--env", "gridworld", "--out", str(out), "--eval-every", "1", "--save-every", "1", *TINY]) == 0
    recs = records(out)
    train = [r for r in recs if r["kind"] == "train"]
    evals = [r for r in recs if r["kind"] == "eval"]
    assert [r["env_steps"] for r in train] == [256, 512]
    assert [r["env_steps"] for r in evals] == [0, 256, 512]  # before training, then after each iteration
    assert all(r["ratio_dev_first"] == 0.0 and r["algo"] == "fpo" for r in train)
    for r in evals:
        # A GridWorld episode succeeds exactly when it reaches a goal row, its only reward (+20): the rate is a
        # count of the 4 episodes, and the mean return is GOAL_REWARD times it.
        assert r["eval_episodes"] == 4
        assert r["eval_success_rate"] * 4 == round(r["eval_success_rate"] * 4)
        assert r["eval_return"] == pytest.approx(GOAL_REWARD * r["eval_success_rate"], abs=1e-9)
    assert any(r["eval_success_rate"] > 0 for r in evals)  # so the return check above is not 0 == 0
    assert (out / "checkpoints" / "step-000000256" / "policy" / "model.safetensors").exists()
    policy, meta = load_checkpoint(out / "final" / "policy")  # a flowpro checkpoint, like flowpro-train's
    assert (policy.cfg.horizon, policy.cfg.action_dim, policy.cfg.state_dim) == (1, 2, 2)
    assert meta["source"] == "flowpro-fpo" and meta["env_steps"] == 512
    assert (out / "final" / "critic.safetensors").exists()
    assert json.loads((out / "final" / "state.json").read_text())["iteration"] == 2
    assert (out / "returns.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["fpo"]["n_samples"] == 4 and cfg["harness"]["gamma"] == 0.99  # GridWorld reference default

    # An existing run is not overwritten by accident; --init continues from its policy.
    assert main(["--env", "gridworld", "--out", str(out), *TINY]) == 2
    again = tmp_path / "again"
    assert main(["--env", "gridworld", "--out", str(again), "--init", str(out / "final"), "--eval-every", "0",
                 *TINY]) == 0
    assert [r["kind"] for r in records(again)] == ["train", "train", "eval"]


def test_existing_run_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "metrics.jsonl").write_text("")
    assert main(["--env", "gridworld", "--out", str(tmp_path), *TINY]) == 2
    assert capsys.readouterr().err.strip() == (f"flowpro-fpo: error: {tmp_path} already holds a run (metrics.jsonl); "
                                               "pass --overwrite to replace it")


def test_ppo_on_pendulum(tmp_path: Path) -> None:
    out = tmp_path / "ppo"
    assert main(["--env", "gym:Pendulum-v1", "--algo", "ppo", "--out", str(out), "--eval-every", "0", *TINY]) == 0
    recs = records(out)
    assert [r["kind"] for r in recs] == ["train", "train", "eval"]
    assert recs[0]["episodes"] == 0 and recs[1]["episodes"] == 2  # 200-step episodes: 2 envs x 256 steps
    assert -2000 < recs[1]["return_mean"] < 0
    assert json.loads((out / "final" / "policy" / "config.json").read_text())["kind"] == "gaussian"
    assert json.loads((out / "config.json").read_text())["harness"]["reward_scale"] == 0.1  # the gym preset


@pytest.mark.parametrize(("argv", "message"), [
    (["--env", "atari"], "flowpro-fpo: error: --env must be one of gridworld, sim, gym:ID (e.g. gym:Pendulum-v1); "
                         "got 'atari'"),
    (["--env", "gym:Pendulum-v9"], "flowpro-fpo: error: --env gym:Pendulum-v9: gymnasium has no environment "
                                   "'Pendulum-v9'; registered: Pendulum-v1"),
    (["--env", "gridworld", "--algo", "ppo", "--init", "x"], "flowpro-fpo: error: --init loads a flow-matching "
                                                              "checkpoint; it works with --algo fpo only"),
    (["--env", "gridworld", "--ratio", "per_sample", "--n-samples", "0"], "flowpro-fpo: error: FpoArgs: n_samples "
                                                                           "must be >= 1, got 0"),
    (["--env", "gridworld", "--init", "nowhere"], "flowpro-fpo: error: --init nowhere: expected a flowpro checkpoint "
                                                  "(model.safetensors + config.json), or a flowpro-fpo checkpoint "
                                                  "holding one under policy/"),
])
def test_bad_usage_is_explained(argv: list[str], message: str, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*argv, "--out", str(tmp_path / "o"), "-q"]) == 2
    assert capsys.readouterr().err.strip() == message
    assert not (tmp_path / "o" / "metrics.jsonl").exists()


def test_help_comes_from_the_field_docstrings() -> None:
    text = " ".join(build_parser().format_help().split())
    assert "--n-samples" in text and "GridWorld reference 50" in text and "--ratio {mean,per_sample}" in text
