"""Checkpoints round-trip exactly through safetensors + JSON, and a bad path says what is missing."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from flowpro_data.errors import DatasetError
from flowpro_data.train.checkpoint import load_checkpoint, save_checkpoint
from flowpro_data.train.policy import FlowPolicy, PolicyConfig


def test_round_trip_is_exact(tmp_path: Path) -> None:
    torch.manual_seed(0)
    cfg = PolicyConfig(state_dim=12, action_dim=12, horizon=30, hidden=32, depth=2)
    policy = FlowPolicy(cfg, action_mean=torch.arange(12.0), action_std=torch.full((12,), 0.5))
    save_checkpoint(policy, tmp_path / "ckpt", extra={"method": "sft", "step": 10})
    loaded, meta = load_checkpoint(tmp_path / "ckpt")
    assert meta == {"method": "sft", "step": 10} and loaded.cfg == cfg
    for (k, a), (k2, b) in zip(policy.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(a, b)
    s, noise = torch.randn(2, 12), torch.randn(2, 30, 12)
    assert torch.equal(policy.sample(s, noise=noise), loaded.sample(s, noise=noise))
    assert not any(p.suffix == ".pkl" or p.suffix == ".pt" for p in (tmp_path / "ckpt").iterdir())


def test_overwrite_replaces_whole(tmp_path: Path) -> None:
    cfg = PolicyConfig(state_dim=2, action_dim=2, horizon=4, hidden=8, depth=1, n_execute=2)
    save_checkpoint(FlowPolicy(cfg), tmp_path / "c")
    save_checkpoint(FlowPolicy(cfg), tmp_path / "c", extra={"round": 2})
    assert load_checkpoint(tmp_path / "c")[1] == {"round": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]


def test_not_a_checkpoint(tmp_path: Path) -> None:
    expected = r"is not a flowpro checkpoint: it needs model\.safetensors and config\.json"
    with pytest.raises(DatasetError, match=expected):
        load_checkpoint(tmp_path)
