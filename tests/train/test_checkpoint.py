"""Checkpoints round-trip exactly through safetensors + JSON, and a bad path says what is missing."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from flowpro_data.errors import CheckpointError, DatasetError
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


# ---------------------------------------------------------------------------------------- damaged checkpoints
SMALL = PolicyConfig(state_dim=6, action_dim=4, horizon=8, hidden=16, depth=2, n_execute=4)


def small_checkpoint(path: Path) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(FlowPolicy(SMALL), path, extra={"round": 1})


def test_truncated_weights_are_named(tmp_path: Path) -> None:
    ckpt = small_checkpoint(tmp_path / "c")
    weights = ckpt / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=rf"{weights}: truncated: its header declares {len(data)} bytes, the "
                                              rf"file holds {len(data) // 2}"):
        load_checkpoint(ckpt)
    weights.write_bytes(data[:5])
    with pytest.raises(CheckpointError, match="not a safetensors file or truncated"):
        load_checkpoint(ckpt)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda text: text[: len(text) // 2], "config.json: not readable JSON"),
    (lambda text: "[1, 2]", 'expected a JSON object with a "policy" object'),
    (lambda text: text.replace('"hidden": 16', '"hidden": 16, "width": 3'), r"invalid policy settings \(.*'width'"),
    (lambda text: text.replace('"hidden": 16', '"hidden": 0'), "invalid policy settings .*hidden must be >= 1"),
    (lambda text: text.replace('"hidden": 16', '"hidden": 30000'),
     r"model.safetensors does not match config.json \(encoder.0.weight: the file holds \[16, 6\], config.json asks "
     r"for \[30000, 6\]; "),
])
def test_edited_config_is_explained(tmp_path: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    ckpt = small_checkpoint(tmp_path / "c")
    config = ckpt / "config.json"
    config.write_text(edit(config.read_text()))
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(ckpt)


def test_an_edited_size_allocates_nothing(tmp_path: Path) -> None:
    """hidden=12000 would be a 1.7 GB model: the check against the file's header comes first (peak RSS of a
    fresh process that tries to load it: its own VmHWM, since getrusage's ru_maxrss of a child also keeps the
    high-water mark of the parent it was spawned from, which is pytest itself)."""
    ckpt = small_checkpoint(tmp_path / "c")
    config = ckpt / "config.json"
    config.write_text(config.read_text().replace('"hidden": 16', '"hidden": 12000'))
    script = ("import sys\nfrom pathlib import Path\nfrom flowpro_data.errors import CheckpointError\n"
              "from flowpro_data.train.checkpoint import load_checkpoint\n"
              "try:\n    load_checkpoint(Path(sys.argv[1]))\nexcept CheckpointError:\n    pass\n"
              "print(next(line.split()[1] for line in open('/proc/self/status') if line.startswith('VmHWM:')))")
    res = subprocess.run([sys.executable, "-c", script, str(ckpt)], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stderr[-2000:]
    assert int(res.stdout.split()[-1]) * 1024 < 1.0e9  # the model alone would take 1.7e9 bytes


def test_truncated_training_state_is_named(tmp_path: Path) -> None:
    from flowpro_data.train.checkpoint import load_train_state, save_train_state

    policy = FlowPolicy(SMALL)
    opt = torch.optim.AdamW(policy.parameters())
    save_train_state(tmp_path / "s", policy, opt, {"step": 3, "sampler": {}, "config": {}})
    state = tmp_path / "s" / "train_state.safetensors"
    state.write_bytes(state.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match=rf"{state}: truncated.*remove {tmp_path / 's'} to train the round "
                                              "from its start"):
        load_train_state(tmp_path / "s", policy, opt)
    save_train_state(tmp_path / "s", policy, opt, {"step": 3, "sampler": {}, "config": {}})
    (tmp_path / "s" / "train_state.json").write_text("{")
    with pytest.raises(CheckpointError, match=r"train_state\.json: not readable JSON"):
        load_train_state(tmp_path / "s", policy, opt)
