"""Simulator datasets for the replay audit (bench.pairs.replay): rollouts with operator interventions.

Usage (from the repository root, with the package installed):
    .venv/bin/python -m bench.pairs.replay_data OUT [--episodes 30] [--sft-steps 4000]

Writes OUT/scripted/dataset (the scripted base policy rolled out, seed 7) and OUT/learned/round-001/dataset
(an SFT policy trained on 40 demonstrations with the training loop's defaults, rolled out with seed 12), both
ingested with the cube pose, and builds pairs round 1 in each. About 4 minutes on 2 cores, most of it the
SFT training; every stage is skipped when its output exists.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from flowpro_data.dataset import pairs_path
from flowpro_data.errors import DatasetError
from flowpro_data.pairs.build import BuildConfig, build_pairs
from flowpro_data.recipe import load_recipe
from flowpro_data.train.checkpoint import load_checkpoint
from flowpro_data.train.loop import LoopConfig, SimLoop, ingest, record, round_dir
from flowpro_data.train.rollout import ChunkPolicy


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("--episodes", type=int, default=30, help="rollout episodes of each policy")
    ap.add_argument("--sft-steps", type=int, default=4000)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    recipe = dataclasses.replace(load_recipe("sim_bimanual"), cameras={})
    scripted = args.out / "scripted"
    if not (scripted / "dataset" / "meta" / "info.json").exists():
        record(scripted / "logs", recipe, mode="rollout", episodes=args.episodes, seed=7, time_limit_s=25.0)
        ingest(scripted / "logs", scripted / "dataset", recipe, 1)
    loop = SimLoop(LoopConfig(out=args.out / "learned", rounds=1, eval_episodes=0, expert_episodes=40,
                              sft_steps=args.sft_steps, workers=1))
    checkpoint = loop.round0()
    learned = round_dir(loop.cfg.out, 1)
    if not (learned / "dataset" / "meta" / "info.json").exists():
        policy, _ = load_checkpoint(checkpoint)
        record(learned / "logs", loop.recipe, mode="rollout", episodes=args.episodes, seed=12, time_limit_s=25.0,
               policy=lambda sim: ChunkPolicy.for_sim(policy, sim, recipe.fps, seed=1))
        ingest(learned / "logs", learned / "dataset", loop.recipe, 1)
    for dataset in (scripted / "dataset", learned / "dataset"):
        if not pairs_path(dataset, 1).exists():
            try:
                print(build_pairs(BuildConfig(dataset=dataset, round=1, recipe=recipe, workers=1)).text())
            except DatasetError as exc:  # e.g. no interventions in a few episodes
                print(f"no pairs for {dataset}: {exc}")
    print(f"replay data under {args.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
