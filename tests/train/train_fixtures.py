"""A real miniature pipeline for the training tests (conftest.py's ``mini``, built once per session):
simulated expert demonstrations and scripted-policy rollouts (no cameras), ingested, with round-1 pairs, plus a tiny
SFT checkpoint trained on the demonstrations."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from flowpro_data.pairs.build import BuildConfig, build_pairs
from flowpro_data.train.checkpoint import save_checkpoint
from flowpro_data.train.data import demonstration_tuples, normalization_stats, read_policy_frames
from flowpro_data.train.loop import ingest, sim_recipe
from flowpro_data.train.policy import FlowPolicy, PolicyConfig
from flowpro_data.train.trainer import TrainConfig, train_round

ROLLOUT_SEED = 4
"""A seed whose two scripted rollouts hold interventions (tests/sim uses it too)."""


@dataclass(frozen=True)
class MiniPipeline:
    sft: Path
    rollouts: Path
    sft_ckpt: Path


def build_mini_pipeline(root: Path) -> MiniPipeline:
    from flowpro_data.sim import SimConfig, record_session

    recipe = sim_recipe("sim_bimanual")
    record_session(root / "expert" / "s.mcap", SimConfig(seed=1, episodes=2, mode="expert", cameras=(), recipe=recipe))
    summary = record_session(root / "rollouts" / "s.mcap", SimConfig(seed=ROLLOUT_SEED, episodes=2, cameras=(),
                                                                     recipe=recipe))
    assert summary.interventions > 0
    ingest(root / "expert", root / "sft", recipe, workers=1)
    ingest(root / "rollouts", root / "ds", recipe, workers=1)
    build_pairs(BuildConfig(dataset=root / "ds", round=1, recipe=recipe, sft=root / "sft", stride=3, workers=1))
    sft = demonstration_tuples(read_policy_frames(root / "sft"), recipe.chunk_horizon)
    policy = FlowPolicy(PolicyConfig(state_dim=sft.state.shape[1], action_dim=12, horizon=recipe.chunk_horizon,
                                     hidden=32, depth=2, relative_actions=True),
                        **normalization_stats(sft, relative_actions=True))
    train_round(policy, None, {"sft": sft}, 0, TrainConfig(method="sft", steps=20, batch_size=16, warmup_steps=2))
    save_checkpoint(policy, root / "sft_ckpt", {"round": 0})
    return MiniPipeline(sft=root / "sft", rollouts=root / "ds", sft_ckpt=root / "sft_ckpt")
