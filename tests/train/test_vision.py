"""The optional camera input: frames of tuples come from the right video frames, and a camera policy trains
end to end in the simulator loop (in miniature)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from flowpro_data.train.checkpoint import load_checkpoint
from flowpro_data.train.data import CameraInput, demonstration_tuples, read_policy_frames
from flowpro_data.train.loop import LoopConfig, SimLoop, new_policy
from flowpro_data.train.objective import LossWeights, TupleBatch, method_loss
from flowpro_data.train.policy import FlowPolicy, PolicyConfig
from flowpro_data.train.trainer import TrainConfig, TupleSet
from flowpro_data.train.vision import resize_rgb


def _camera_config(out: Path) -> LoopConfig:
    return LoopConfig(out=out, rounds=1, expert_episodes=2, rollout_episodes=1, eval_episodes=1, sft_steps=8,
                      train=TrainConfig(method="rpro", steps=3, batch_size=8), time_limit_s=5.0, camera="top",
                      camera_resolution=(48, 64), image_size=(24, 32), workers=1)


@pytest.fixture(scope="module")
def camera_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cam") / "run"
    SimLoop(_camera_config(out), echo=lambda _m: None).run()
    return out


def test_tuple_frames_are_the_datasets_video_frames(camera_run: Path) -> None:
    root = camera_run / "round-000" / "dataset"
    frames = read_policy_frames(root)
    tuples = demonstration_tuples(frames, 30, stride=7, vision=CameraInput("top", (24, 32)))
    assert tuples.images is not None and tuples.images.shape == (len(tuples), 3, 24, 32)
    ds = LeRobotDataset("flowpro/cam", root=root, video_backend="pyav")
    episodes = sorted(frames.episode_start)
    last_ep = episodes[-1]
    n_last = frames.episode_length[last_ep]
    i = len(tuples) - len(range(0, n_last, 7))  # the first tuple of the last episode
    item = ds[frames.episode_start[last_ep]]
    rgb = (item["observation.images.top"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    expected = resize_rgb(rgb, (24, 32)).astype(int)
    assert np.abs(tuples.images[i].numpy().astype(int) - expected).mean() < 2.0
    assert np.abs(tuples.images[i].numpy().astype(int) - tuples.images[0].numpy().astype(int)).mean() > 0.5


def _sft_loss(policy: FlowPolicy, sft: TupleSet) -> float:
    """The SFT loss of ``policy`` on every tuple, on fixed (t, eps) draws."""
    g = torch.Generator().manual_seed(7)
    N, H, A = sft.chosen.shape
    chosen = policy.normalize_actions(sft.chosen, sft.state)
    batch = TupleBatch(sft.state, chosen, chosen, sft.identical, torch.rand(N, 4, generator=g),
                       torch.randn(N, 4, H, A, generator=g), torch.zeros(N), torch.zeros(N), sft.images)
    with torch.no_grad():
        return float(method_loss(policy, batch, "sft", LossWeights()).loss)


def test_camera_policy_trains_and_runs_in_the_loop(camera_run: Path) -> None:
    config = json.loads((camera_run / "round-001" / "checkpoint" / "config.json").read_text())
    assert config["policy"]["camera"] == "top" and config["policy"]["image_size"] == [24, 32]
    assert [e["n"] for e in json.loads((camera_run / "round-001" / "eval.json").read_text())] == [1, 1, 1, 1]
    # Round 0 started from new_policy's seeded weights on these tuples; its checkpoint has other weights, the
    # image encoder's included, and a lower SFT loss on the same tuples and draws.
    cfg = _camera_config(camera_run)
    vision = CameraInput("top", cfg.image_size)
    sft = demonstration_tuples(read_policy_frames(camera_run / "round-000" / "dataset"), 30, vision=vision)
    start = new_policy(cfg, sft)
    sft_policy, _ = load_checkpoint(camera_run / "round-000" / "checkpoint")
    rpro_policy, _ = load_checkpoint(camera_run / "round-001" / "checkpoint")
    for trained, before in ((sft_policy, start), (rpro_policy, sft_policy)):
        assert trained.image_encoder is not None and before.image_encoder is not None
        changed = [not torch.equal(a, b) for a, b in zip(trained.image_encoder.parameters(),
                                                         before.image_encoder.parameters(), strict=True)]
        assert any(changed), "training left the image encoder untouched"
    assert _sft_loss(sft_policy, sft) < _sft_loss(start, sft)


def test_a_camera_policy_needs_frames() -> None:
    policy = FlowPolicy(PolicyConfig(state_dim=3, action_dim=2, horizon=4, hidden=16, n_execute=2, camera="top",
                                     image_size=(16, 16)))
    with pytest.raises(ValueError, match="looks at camera 'top': pass its frames"):
        policy.encode(torch.zeros(2, 3))
    cond = policy.encode(torch.zeros(2, 3), torch.zeros(2, 3, 16, 16, dtype=torch.uint8))
    assert cond.shape == (2, 16)
