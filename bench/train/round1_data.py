"""Which part of a round's data moves the policy? Behaviour cloning from one SFT base on nested parts of
its round-1 data, each evaluated on the same placements (FlowPRO, arXiv 2606.05468, trains on all of it).

Every variant starts from the same base checkpoint and trains the same steps, batch and learning rate with
method ``sft`` (flow matching on the chosen chunk) and the paper's round-1 batch mix (80 % current data,
20 % demonstrations); only the ``current`` buffer differs (VARIANTS):

- ``demos``: no round data at all, the demonstrations alone (the control: what more SFT does by itself);
- ``corrections``: the operator's corrections (what DAgger trains on);
- ``corrections+near`` / ``corrections+far``: plus the synthetic chosen chunks whose failed state aligned
  closer / farther than the median weighted pose distance to the correction;
- ``corrections+synthetic``: plus every synthetic chosen chunk (what method ``sft`` trains on, and the SFT
  term of RPRO and DPO+SFT).

It reads the bases and round-1 data that ``bench.train.ablation`` leaves in its output directory
(``seed-S/base`` and ``seed-S/round1-base``), so run the ablation (or at least its steps 1 and 2) first.

    .venv/bin/python -m bench.train.round1_data --ablation bench/_work/ablation --seeds 100,101
    .venv/bin/python -m bench.train.round1_data --help

Results: <out>/round1_data.json and a markdown table on stdout; successes are out of --eval-episodes per
split at zero noise, with 95 % Wilson intervals.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from flowpro_data.dataset import pairs_path
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.train.checkpoint import load_checkpoint
from flowpro_data.train.data import demonstration_tuples, read_policy_frames, round_buffers
from flowpro_data.train.loop import sim_recipe
from flowpro_data.train.rollout import ChunkPolicy, evaluate
from flowpro_data.train.stats import wilson_interval
from flowpro_data.train.trainer import TrainConfig, TupleSet, train_round

RowFilter = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(kind (N,) str, align_distance (N,) float with NaN for corrections) -> keep (N,) bool, over the round's
current rows (corrections and synthetic tuples, in table order)."""


def _median_split(near: bool) -> RowFilter:
    def keep(kind: np.ndarray, align: np.ndarray) -> np.ndarray:
        synthetic = kind == "preference"
        median = float(np.nanmedian(align[synthetic])) if synthetic.any() else 0.0
        side = align <= median if near else align > median
        return (kind == "identical") | (synthetic & side)
    return keep


@dataclass(frozen=True)
class Variant:
    """One part of the round's data: which current rows stay (None: no current buffer at all)."""

    name: str
    keep: RowFilter | None
    help: str


VARIANTS: tuple[Variant, ...] = (
    Variant("demos", None, "the demonstrations alone (more SFT, no round data)"),
    Variant("corrections", lambda k, a: k == "identical", "the operator's corrections (DAgger's data)"),
    Variant("corrections+near", _median_split(True), "plus the synthetic chunks aligned closer than the median"),
    Variant("corrections+far", _median_split(False), "plus the synthetic chunks aligned farther than the median"),
    Variant("corrections+synthetic", lambda k, a: np.ones(len(k), bool), "plus every synthetic chosen chunk"),
)


def _subset(tuples: TupleSet, keep: np.ndarray) -> TupleSet:
    mask = torch.from_numpy(keep)
    return TupleSet(**{f.name: (None if getattr(tuples, f.name) is None else getattr(tuples, f.name)[mask])
                       for f in fields(tuples)})


def buffers(seed_dir: Path, variant: Variant, horizon: int, stride: int) -> dict[str, TupleSet]:
    """The round-1 buffers of ``variant`` from the ablation's shared data of one seed."""
    dataset = seed_dir / "round1-base" / "round-001" / "dataset"
    sft = demonstration_tuples(read_policy_frames(seed_dir / "base" / "round-000" / "dataset"), horizon, stride)
    if variant.keep is None:
        return {"sft": sft}
    current = round_buffers(dataset, 1)["current"]
    table = pq.read_table(pairs_path(dataset, 1), columns=["kind", "source", "align_distance"])
    table = table.filter(np.array(table["source"].to_pylist()) != "sft")  # round_buffers' current rows, in order
    kind = np.array(table["kind"].to_pylist())
    align = np.array([np.nan if x is None else x for x in table["align_distance"].to_pylist()], dtype=np.float64)
    if len(kind) != len(current) or not np.array_equal(current.identical.numpy(), kind == "identical"):
        raise RuntimeError(f"{pairs_path(dataset, 1)}: its current rows do not line up with round_buffers'")
    return {"current": _subset(current, variant.keep(kind, align)), "sft": sft}


def run_variant(seed_dir: Path, seed: int, variant: Variant, args: argparse.Namespace) -> dict[str, object]:
    recipe = sim_recipe("sim_bimanual")
    policy, _ = load_checkpoint(seed_dir / "base" / "round-000" / "checkpoint")
    bufs = buffers(seed_dir, variant, recipe.chunk_horizon, args.stride)
    t0 = time.process_time()
    cfg = TrainConfig(method="sft", steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=seed * 1000 + 1)
    train_round(policy, None, bufs, 1, cfg)
    train_cpu_s = time.process_time() - t0
    sim = BimanualSim(recipe)
    result: dict[str, object] = {"seed": seed, "variant": variant.name, "tuples": {b: len(v) for b, v in bufs.items()},
                                 "train_cpu_s": round(train_cpu_s, 1)}
    for ood in (False, True):
        chunker = ChunkPolicy.for_sim(policy, sim, recipe.fps, seed=seed, noise_scale=0.0)
        res = evaluate(sim, chunker, args.eval_episodes, ood=ood, seed=10_000 + seed, time_limit_s=25.0)
        result["ood" if ood else "id"] = res.successes
    return result


def base_successes(seed_dir: Path) -> dict[str, int]:
    """The base's own zero-noise evaluation (the ablation's round 0, same placements)."""
    evals = json.loads((seed_dir / "base" / "round-000" / "eval.json").read_text())
    return {e["split"]: int(e["successes"]) for e in evals if e["split"] in ("id", "ood")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ablation", type=Path, default=Path("bench/_work/ablation"),
                    help="the ablation's output directory (its seed-S/base and seed-S/round1-base)")
    ap.add_argument("--seeds", default="100,101", help="seeds whose bases and round-1 data to use")
    ap.add_argument("--variants", default=",".join(v.name for v in VARIANTS),
                    help="; ".join(f"{v.name}: {v.help}" for v in VARIANTS))
    ap.add_argument("--steps", type=int, default=600, help="training steps (the ablation's round steps)")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--stride", type=int, default=2, help="demonstration stride (the ablation's pairs stride)")
    ap.add_argument("--eval-episodes", type=int, default=100)
    ap.add_argument("--out", type=Path, default=None, help="where round1_data.json goes (default: --ablation)")
    args = ap.parse_args(argv)
    by_name = {v.name: v for v in VARIANTS}
    unknown = [n for n in args.variants.split(",") if n not in by_name]
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; valid: {', '.join(by_name)}")
    torch.set_num_threads(1)
    seeds = [int(s) for s in args.seeds.split(",")]
    rows: list[dict[str, object]] = []
    for seed in seeds:
        seed_dir = args.ablation / f"seed-{seed}"
        rows.append({"seed": seed, "variant": "base (no round 1)", **base_successes(seed_dir)})
        for name in args.variants.split(","):
            rows.append(run_variant(seed_dir, seed, by_name[name], args))
            print(json.dumps(rows[-1]), flush=True)
    out = (args.out or args.ablation) / "round1_data.json"
    out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=1))
    n = args.eval_episodes
    print(f"\n| seed | data | ID successes / {n} (95 % CI) | OOD successes / {n} (95 % CI) |\n|---|---|---|---|")
    for r in rows:
        cells = []
        for split in ("id", "ood"):
            k = int(r[split])  # type: ignore[call-overload]
            lo, hi = wilson_interval(k, n)
            cells.append(f"{k} [{100 * lo:.0f}, {100 * hi:.0f}] %")
        print(f"| {r['seed']} | {r['variant']} | {cells[0]} | {cells[1]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
