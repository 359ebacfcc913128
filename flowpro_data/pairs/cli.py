"""flowpro-build-pairs: preference and identical tuples for one fine-tuning round (pairs/round-KKK.parquet)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from flowpro_data.console import setup_logging
from flowpro_data.errors import FlowproError

DESCRIPTION = """\
Build the training tuples of round K from a dataset written by flowpro-ingest (contract 3).

For every state on a rolled-back policy segment tau_l (every --stride frames) the tuple is a preference:
chosen = a synthetic chunk that bridges from the state to the operator's correction tau_w (cubic Bezier
for position, Slerp for orientation, linear gripper, then tau_w onward), solved to joint positions by IK;
rejected = the H actions the policy executed. States on tau_w and every frame of an --sft dataset give
identical tuples (chosen = rejected). Alignment uses d = w_p |dp| + w_q d_geo(R, R') + w_g |dg| summed
over arms, with the weights from the recipe's [alignment] table.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flowpro-build-pairs", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset written by flowpro-ingest")
    p.add_argument("--round", type=int, required=True, metavar="K", help="round number (>= 1)")
    p.add_argument("--sft", type=Path, metavar="SFT_DATASET", help="demonstrations to add as identical tuples")
    p.add_argument("--stride", type=int, default=1, metavar="S", help="use every S-th state (default 1)")
    p.add_argument("--recipe", default="sim_bimanual", help="recipe with the robot's kinematics (default sim_bimanual)")
    p.add_argument("--horizon", type=int, metavar="H", help="chunk length in frames (default: the recipe's)")
    p.add_argument("--overwrite", action="store_true", help="rebuild a round that exists")
    p.add_argument("--workers", type=int, default=2, metavar="N", help="parallel processes (default 2)")
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(quiet=args.quiet)
    from flowpro_data.pairs.build import BuildConfig, build_pairs
    from flowpro_data.recipe import load_recipe

    try:
        cfg = BuildConfig(dataset=args.dataset, round=args.round, recipe=load_recipe(args.recipe), sft=args.sft,
                          stride=args.stride, horizon=args.horizon, overwrite=args.overwrite,
                          workers=args.workers)
        summary = build_pairs(cfg)
    except FlowproError as exc:
        print(f"flowpro-build-pairs: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(summary.text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
