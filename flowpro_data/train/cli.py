"""flowpro-train: SFT, then round-based RPRO (or a baseline) fine-tuning, in the simulator or offline."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from flowpro_data.console import setup_logging
from flowpro_data.errors import FlowproError

DESCRIPTION = """\
Fine-tune a flow-matching action policy on intervention-and-rollback data (RESEARCH.md, RPRO).

Simulator mode (default): round 0 records expert demonstrations with the built-in simulator and trains
SFT on them; every round K then rolls out the current policy with the scripted operator intervening
(new logs), ingests them, builds pairs (round K), trains with the batch-mix schedule and evaluates the
success rate in- and out-of-distribution. Every stage is skipped when its output exists in --out, so a
rerun resumes; training resumes mid-round from its saved state.

Offline mode (--dataset D --pairs-round K --init CKPT): one round of fine-tuning on the pairs
D/pairs/round-KKK.parquet of an existing dataset (a real robot's), starting from CKPT.

Methods: sft (behaviour cloning on every chosen chunk), dagger (behaviour cloning on the operator's
corrections and the demonstrations only), dpo (Flow-DPO), dpo_sft, pro (PRO without SFT), rpro
(lambda_PRO * L_PRO + lambda_SFT * L_SFT). beta is not published and decides a lot: sweep it
(bench/train/ablation.py does).

Offline mode runs unchanged data-parallel under `accelerate launch --multi_gpu --num_processes N -m
flowpro_data.train.cli ...` (on a CPU-only machine too: the processes join with gloo) or torchrun.
"""

EXAMPLES = """\
examples:
  flowpro-train --method rpro --rounds 3 --out runs/rpro-s0
  flowpro-train --method dpo --beta 50 --init runs/rpro-s0/round-000/checkpoint \\
      --sft-dataset runs/rpro-s0/round-000/dataset --out runs/dpo-s0
  flowpro-train --dataset datasets/pick_v1 --pairs-round 1 --init ckpt/sft --out runs/real-r1
"""


def build_parser() -> argparse.ArgumentParser:
    from flowpro_data.train.loop import LoopConfig
    from flowpro_data.train.objective import DEFAULT_BETA, METHODS, methods_help

    d = LoopConfig(out=Path("."))
    p = argparse.ArgumentParser(prog="flowpro-train", description=DESCRIPTION, epilog=EXAMPLES,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="run directory (created; a rerun resumes)")
    p.add_argument("--method", choices=METHODS, default=d.method,
                   help=f"training loss (default {d.method}): " + "; ".join(methods_help().splitlines()))
    p.add_argument("--recipe", default=str(d.recipe), help=f"recipe (default {d.recipe})")
    p.add_argument("--seed", type=int, default=d.seed)
    g = p.add_argument_group("simulator mode")
    g.add_argument("--rounds", type=int, default=d.rounds, metavar="K", help=f"fine-tuning rounds (default {d.rounds})")
    g.add_argument("--expert-episodes", type=int, default=d.expert_episodes,
                   help=f"demonstrations for round 0 (default {d.expert_episodes})")
    g.add_argument("--rollout-episodes", type=int, default=d.rollout_episodes,
                   help=f"policy rollouts per round (default {d.rollout_episodes})")
    g.add_argument("--eval-episodes", type=int, default=d.eval_episodes,
                   help=f"evaluation episodes per split after each round (default {d.eval_episodes})")
    g.add_argument("--sft-steps", type=int, default=d.sft_steps, help=f"round-0 steps (default {d.sft_steps})")
    g.add_argument("--reference", choices=("sft", "previous"), default=d.reference,
                   help="frozen reference of preference rounds (default: the SFT checkpoint)")
    g.add_argument("--camera", choices=("top", "left_wrist", "right_wrist"),
                   help="let the policy also look at this camera (small CNN; off by default: state only)")
    g.add_argument("--sft-dataset", type=Path, help="with --init: the demonstrations the checkpoint was trained on")
    o = p.add_argument_group("offline mode")
    o.add_argument("--dataset", type=Path, help="dataset whose pairs to train on")
    o.add_argument("--pairs-round", type=int, metavar="K", help="which pairs/round-KKK.parquet")
    o.add_argument("--reference-ckpt", type=Path, help="frozen reference (default: --init)")
    t = p.add_argument_group("training")
    t.add_argument("--init", type=Path, help="start from this checkpoint (simulator mode: skips round 0)")
    t.add_argument("--steps", type=int, default=d.round_steps, help=f"steps per round (default {d.round_steps})")
    t.add_argument("--batch-size", type=int, default=d.batch_size, help=f"global batch (default {d.batch_size})")
    t.add_argument("--lr", type=float, default=d.lr, help=f"fine-tuning lr, cosine to lr/4 (default {d.lr})")
    t.add_argument("--beta", type=float, default=d.beta,
                   help=f"implicit-reward scale (default {DEFAULT_BETA:g} for every preference method); the loss is a "
                   "mean over the chunk's H x A entries, so this beta is the paper's (a sum) divided by H x A")
    t.add_argument("--lambda-pro", type=float, default=d.lambda_pro)
    t.add_argument("--lambda-sft", type=float, default=d.lambda_sft)
    t.add_argument("--k-draws", type=int, default=d.k_draws, help=f"(t, eps) draws per tuple (default {d.k_draws})")
    t.add_argument("--stride", type=int, default=d.stride, help="pair every S-th state (default 1)")
    t.add_argument("--workers", type=int, default=d.workers, help="processes for ingest and pairs (default 2)")
    t.add_argument("--threads", type=int, default=d.torch_threads,
                   help=f"torch intra-op threads (default {d.torch_threads}: fastest for the small head)")
    g.add_argument("--time-limit", type=float, default=d.time_limit_s, metavar="S",
                   help=f"episode time limit in simulated seconds (default {d.time_limit_s:g})")
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(quiet=args.quiet)
    echo = (lambda _msg: None) if args.quiet else print
    try:
        if args.dataset is not None or args.pairs_round is not None:
            return _offline(args, echo)
        return _simulate(args, echo)
    except (FlowproError, ValueError) as exc:
        print(f"flowpro-train: error: {exc}", file=sys.stderr)
        return 2


def _simulate(args: argparse.Namespace, echo) -> int:  # type: ignore[no-untyped-def]
    from flowpro_data.train.loop import LoopConfig, SimLoop, success_table
    from flowpro_data.train.plots import plot_rewards

    cfg = LoopConfig(out=args.out, method=args.method, rounds=args.rounds, seed=args.seed, recipe=args.recipe,
                     expert_episodes=args.expert_episodes, rollout_episodes=args.rollout_episodes,
                     eval_episodes=args.eval_episodes, sft_steps=args.sft_steps, round_steps=args.steps,
                     batch_size=args.batch_size, lr=args.lr, beta=args.beta, lambda_pro=args.lambda_pro,
                     lambda_sft=args.lambda_sft, k_draws=args.k_draws, stride=args.stride,
                     reference=args.reference, init=args.init, sft_dataset=args.sft_dataset, workers=args.workers,
                     torch_threads=args.threads, time_limit_s=args.time_limit, camera=args.camera)
    records = SimLoop(cfg, echo=echo).run()
    png = plot_rewards(args.out / "metrics.jsonl", args.out / "rewards.png")
    echo("\n" + success_table(records))
    echo(f"\nrun directory: {args.out} (summary.json, metrics.jsonl{', rewards.png' if png else ''})")
    return 0


def _offline(args: argparse.Namespace, echo) -> int:  # type: ignore[no-untyped-def]
    from flowpro_data.errors import UsageError
    from flowpro_data.train.distributed import setup
    from flowpro_data.train.loop import offline_round
    from flowpro_data.train.objective import LossWeights
    from flowpro_data.train.plots import plot_rewards
    from flowpro_data.train.trainer import TrainConfig

    missing = [flag for flag, v in (("--dataset", args.dataset), ("--pairs-round", args.pairs_round),
                                    ("--init", args.init)) if v is None]
    if missing:
        raise UsageError(f"offline mode needs --dataset, --pairs-round and --init; missing {', '.join(missing)}")
    import torch

    torch.set_num_threads(args.threads)
    dist = setup()
    tcfg = TrainConfig(method=args.method, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                       lr_final=args.lr / 4, k_draws=args.k_draws, seed=args.seed,
                       weights=LossWeights(args.beta, args.lambda_pro, args.lambda_sft))
    ckpt, _sizes = offline_round(args.dataset, args.pairs_round, args.init, args.out, tcfg,
                                reference=args.reference_ckpt, sft=args.sft_dataset, dist=dist,
                                echo=echo if dist.is_main else (lambda _m: None))
    if dist.is_main:
        plot_rewards(args.out / "metrics.jsonl", args.out / "rewards.png")
        echo(f"checkpoint: {ckpt}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
