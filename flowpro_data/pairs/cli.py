"""flowpro-build-pairs: preference and identical tuples for one fine-tuning round (pairs/round-KKK.parquet)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from flowpro_data.cli_config import ConfigParser, option, project, run_cli
from flowpro_data.console import setup_logging

DESCRIPTION = """\
Build the training tuples of round K from a dataset written by flowpro-ingest (contract 3).

For every state on a rolled-back policy segment tau_l (every --stride frames) the tuple is a preference:
chosen = a synthetic chunk that bridges from the state to the operator's correction tau_w (cubic Bezier
for position, Slerp for orientation, linear gripper, then tau_w onward), solved to joint positions by IK;
rejected = the H actions the policy executed. States on tau_w and every frame of an --sft dataset give
identical tuples (chosen = rejected). Alignment uses d = w_p |dp| + w_q d_geo(R, R') + w_g |dg| summed
over arms, with the weights from the recipe's [alignment] table.
"""


PROG = "flowpro-build-pairs"


@dataclass(frozen=True, kw_only=True)
class BuildPairsArgs:
    """Settings of flowpro-build-pairs (the command line is generated from them); they pass on to
    ``BuildConfig`` by name."""

    dataset: Path = option(positional=True, metavar="DATASET")
    """Dataset written by flowpro-ingest."""
    round: int = option(metavar="K")
    """Round number (>= 1)."""
    sft: Path | None = option(None, metavar="SFT_DATASET")
    """Demonstrations to add as identical tuples."""
    stride: int = option(1, metavar="S")
    """Use every S-th state."""
    recipe: str = "sim_bimanual"
    """Recipe with the robot's kinematics."""
    horizon: int | None = option(None, metavar="H")
    """Chunk length in frames (default: the recipe's)."""
    overwrite: bool = False
    """Rebuild a round that exists."""
    workers: int = option(2, metavar="N")
    """Parallel processes."""
    quiet: bool = option(False, flags=("-q", "--quiet"))
    """Print only errors."""


def config_parser() -> ConfigParser[BuildPairsArgs]:
    return ConfigParser(BuildPairsArgs, prog=PROG, description=DESCRIPTION)


def build_parser() -> argparse.ArgumentParser:
    return config_parser().parser


def main(argv: list[str] | None = None) -> int:
    def body() -> int:
        args, _ = config_parser().parse(argv)
        setup_logging(quiet=args.quiet)
        from flowpro_data.pairs.build import BuildConfig, build_pairs
        from flowpro_data.recipe import load_recipe

        summary = build_pairs(project(args, BuildConfig, recipe=load_recipe(args.recipe)))
        if not args.quiet:
            print(summary.text())
        return 0

    return run_cli(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
