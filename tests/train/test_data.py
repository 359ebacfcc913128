"""Pairs tables + dataset frames -> the current / earlier / sft buffers the trainer mixes."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import torch
from train_fixtures import MiniPipeline

from flowpro_data.dataset import pairs_path
from flowpro_data.errors import DatasetError
from flowpro_data.train.cli import main as train_main
from flowpro_data.train.data import read_policy_frames, round_buffers


def test_buffers_hold_every_row_with_its_state_from_the_dataset(mini: MiniPipeline) -> None:
    table = pq.read_table(pairs_path(mini.rollouts, 1))
    source = np.asarray(table["source"].to_pylist())
    buffers = round_buffers(mini.rollouts, 1)
    assert len(buffers["current"]) == int(np.isin(source, ["rollback", "correction"]).sum())
    assert len(buffers["sft"]) == int((source == "sft").sum())
    assert "earlier" not in buffers  # round 1 has no earlier round
    frames = read_policy_frames(mini.rollouts)
    assert frames.state.shape[1] == 12 + 5  # joints + the cube pose (observation.environment_state)
    cur = table.filter(np.isin(source, ["rollback", "correction"]))
    row = frames.episode_start[cur["episode_index"][7].as_py()] + cur["frame_index"][7].as_py()
    assert torch.equal(buffers["current"].state[7], torch.from_numpy(frames.state[row]))
    chosen = np.asarray(cur["chosen"][7].as_py(), dtype=np.float32)
    assert torch.equal(buffers["current"].chosen[7], torch.from_numpy(chosen))
    kinds = np.asarray(cur["kind"].to_pylist())
    assert torch.equal(buffers["current"].identical, torch.from_numpy(kinds == "identical"))
    sft_frames = read_policy_frames(mini.sft)
    sft_rows = table.filter(source == "sft")
    first = sft_frames.episode_start[sft_rows["episode_index"][0].as_py()] + sft_rows["frame_index"][0].as_py()
    assert torch.equal(buffers["sft"].state[0], torch.from_numpy(sft_frames.state[first]))


def test_dagger_buffers_keep_only_the_operators_tuples(mini: MiniPipeline) -> None:
    full = round_buffers(mini.rollouts, 1)
    dagger = round_buffers(mini.rollouts, 1, corrections_only=True)
    assert bool(dagger["current"].identical.all())
    assert len(dagger["current"]) == int(full["current"].identical.sum()) < len(full["current"])
    assert len(dagger["sft"]) == len(full["sft"])


def test_earlier_rounds_join_the_earlier_buffer(mini: MiniPipeline) -> None:
    buffers = round_buffers(mini.rollouts, 1, earlier=[(mini.rollouts, 1)])
    assert len(buffers["earlier"]) == len(buffers["current"])


def test_a_missing_round_names_the_rounds_that_exist(mini: MiniPipeline) -> None:
    with pytest.raises(DatasetError, match=r"has no pairs table for round 4 \(.*round-004.parquet does not exist\); "
                                           r"rounds that exist: 1$"):
        round_buffers(mini.rollouts, 4)


def _copy_with_pairs(mini: MiniPipeline, dest: Path, table: pa.Table | bytes) -> Path:
    """A copy of the rollout dataset whose round-1 pairs table is ``table`` (or these bytes)."""
    shutil.copytree(mini.rollouts, dest)
    if isinstance(table, bytes):
        pairs_path(dest, 1).write_bytes(table)
    else:
        pq.write_table(table, pairs_path(dest, 1))
    return dest


def test_a_round_without_tuples_says_so(mini: MiniPipeline, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    table = pq.read_table(pairs_path(mini.rollouts, 1))
    ds = _copy_with_pairs(mini, tmp_path / "ds", table.slice(0, 0))
    with pytest.raises(DatasetError, match=rf"^{pairs_path(ds, 1)} has no rows: round 1 built no tuples, so there "
                                           "is nothing to train on$"):
        round_buffers(ds, 1)
    assert train_main(["--dataset", str(ds), "--init", str(mini.sft_ckpt), "--out", str(tmp_path / "run"),
                       "--pairs-round", "1", "--steps", "2", "-q"]) == 2
    err = capsys.readouterr().err
    assert f"{pairs_path(ds, 1)} has no rows" in err and "Traceback" not in err


def test_dagger_on_a_round_without_corrections_says_so(mini: MiniPipeline, tmp_path: Path) -> None:
    table = pq.read_table(pairs_path(mini.rollouts, 1))
    rollback = table.filter(pc.equal(table["source"], "rollback"))
    ds = _copy_with_pairs(mini, tmp_path / "ds", rollback)
    assert len(round_buffers(ds, 1)["current"]) == rollback.num_rows
    with pytest.raises(DatasetError, match=rf"none of the {rollback.num_rows} rows of .*round-001.parquet is an "
                                           "operator correction or an SFT tuple"):
        round_buffers(ds, 1, corrections_only=True)


def test_a_corrupted_pairs_table_is_named(mini: MiniPipeline, tmp_path: Path) -> None:
    data = pairs_path(mini.rollouts, 1).read_bytes()
    ds = _copy_with_pairs(mini, tmp_path / "ds", data[: len(data) // 3])
    with pytest.raises(DatasetError, match=rf"^{pairs_path(ds, 1)} is not a readable parquet file \("):
        round_buffers(ds, 1)


def test_action_statistics_leave_out_the_padded_steps() -> None:
    """Two chunks whose real steps move and whose padding holds: the statistics are those of the real steps."""
    import torch

    from flowpro_data.train.data import normalization_stats
    from flowpro_data.train.trainer import TupleSet

    chosen = torch.tensor([[[1.0], [3.0], [3.0], [3.0]], [[5.0], [7.0], [7.0], [7.0]]])  # (N=2, H=4, A=1)
    tuples = TupleSet(state=torch.zeros(2, 1), chosen=chosen, rejected=chosen,
                      identical=torch.ones(2, dtype=torch.bool), chosen_valid=torch.tensor([2, 2], dtype=torch.int32))
    stats = normalization_stats(tuples, relative_actions=False)
    real = torch.tensor([1.0, 3.0, 5.0, 7.0], dtype=torch.float64)
    assert torch.equal(stats["action_mean"], real.mean().reshape(1))
    assert torch.equal(stats["action_std"], real.std().reshape(1))
    unmasked = normalization_stats(TupleSet(state=tuples.state, chosen=chosen, rejected=chosen,
                                            identical=tuples.identical), relative_actions=False)
    assert float(unmasked["action_mean"]) == 4.5 and float(stats["action_mean"]) == 4.0
