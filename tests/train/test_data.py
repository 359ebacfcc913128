"""Pairs tables + dataset frames -> the current / earlier / sft buffers the trainer mixes."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from train_fixtures import MiniPipeline

from flowpro_data.errors import DatasetError
from flowpro_data.pairs.build import pairs_path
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
    with pytest.raises(DatasetError, match=r"round-004.parquet does not exist; .* has pairs: round-001.parquet"):
        round_buffers(mini.rollouts, 4)
