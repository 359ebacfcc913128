"""flowpro-view: show a dataset's preference pair or episode in Rerun, or write it to an .rrd file."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from flowpro_data.errors import FlowproError
from flowpro_data.recipe import DEFAULT_RECIPE

DESCRIPTION = """\
Show one preference pair (contract 3) and one episode of a flowpro dataset in Rerun.

Per arm, the 3-D view shows the end-effector paths of the rolled-back policy segment tau_l (orange) and of
the operator's correction tau_w (blue), the pair's chosen (green) and rejected (red) chunks through forward
kinematics, the state M (white), its nearest state M' on tau_w (yellow, with the link M -> M') and the
transition point J (cyan). The episode's EE path is coloured by intervention.phase (grey 0, orange 1,
blue 2); its camera frames, joint positions, phase and the align distance over tau_l lie on the "frame"
(frame_index) and "time" (timestamp, s) timelines.

Default: the first preference pair of the latest round, with the episode of its state (episode 0 when
the dataset has no pairs tables yet). Without --save a Rerun viewer is spawned. viewers/README.md lists
the entity paths and the layout.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flowpro-view", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset written by flowpro-ingest")
    p.add_argument("--episode", type=int, metavar="E", help="show episode E (default: the pair's state's episode)")
    p.add_argument("--pair", type=int, metavar="N",
                   help="show row N of the pairs table (default: its first preference pair)")
    p.add_argument("--round", type=int, metavar="K", help="the pairs table's round (default: the latest)")
    p.add_argument("--recipe", default=DEFAULT_RECIPE,
                   help=f"recipe with the robot's kinematics (default {DEFAULT_RECIPE})")
    p.add_argument("--save", type=Path, metavar="FILE.rrd", help="write an .rrd file instead of opening a viewer")
    p.add_argument("--no-video", action="store_true", help="do not decode or log camera frames")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run flowpro-view; returns the exit status (2 for bad input, printed as ``flowpro-view: error: ...``)."""
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    from flowpro_data.view.build import ViewConfig, build_view, write_view

    try:
        cfg = ViewConfig(dataset=args.dataset, episode=args.episode, pair=args.pair, round=args.round,
                         recipe=args.recipe, save=args.save, video=not args.no_video)
        result = build_view(cfg)
        write_view(result, cfg.save)
    except FlowproError as exc:
        print(f"flowpro-view: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        where = "sent to the viewer" if cfg.save is None else \
            f"wrote {cfg.save} ({cfg.save.stat().st_size / 2**20:.2f} MiB)"
        print(f"flowpro-view: {where} in {time.perf_counter() - t0:.1f} s")
        for line in result.summary:
            print(f"  {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
