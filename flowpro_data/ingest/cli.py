"""flowpro-ingest: raw MCAP logs (ROS 2 or JSON channels) -> a LeRobot v3.0 dataset with interventions."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from flowpro_data.console import setup_logging
from flowpro_data.errors import FlowproError
from flowpro_data.recipe import VIDEO_CODECS

DESCRIPTION = """\
Convert intervention-and-rollback logs (flowpro-log/1 MCAP: ROS 2 CDR or JSON channels) into a LeRobot
v3.0 dataset. Every contiguous control segment becomes one episode; frames carry intervention.phase
(0 autonomous, 1 rolled-back policy segment, 2 operator correction) and intervention.index, and
meta/interventions.parquet lists every intervention. The rewind and scene reset are not written.

Inputs may be .mcap files, directories of them, or ROS 2 bag directories (metadata.yaml + .mcap).
Without --recipe, joint names come from the JointState messages on /joint_states and /action,
cameras from /camera/NAME/compressed, and the frame rate is 30 fps.

Exit status: 0 every log ingested (or already present); 1 some logs rejected or only partly
recovered, the rest ingested; 2 bad usage or nothing ingested.
"""

EPILOG = """\
examples:
  flowpro-ingest logs/ --out datasets/pick_v1 --recipe sim_bimanual
  flowpro-ingest new_logs/*.mcap --out datasets/pick_v1 --append --workers 2
  flowpro-ingest demo.mcap --out datasets/sft --task "pick up the cube" --codec h264
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flowpro-ingest", description=DESCRIPTION, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="+", metavar="LOG_OR_DIR", help=".mcap files, directories, or ROS 2 bags")
    p.add_argument("--out", required=True, type=Path, metavar="DATASET", help="dataset directory to write")
    p.add_argument("--recipe", metavar="R", help="recipe name (e.g. sim_bimanual) or path to a .toml file")
    p.add_argument("--task", help="task string for logs without episode_start events")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="ingest N logs in parallel processes")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--append", action="store_true", help="add the logs to an existing dataset")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.add_argument("--force", action="store_true", help="ingest logs even if their content is already in the dataset")
    p.add_argument("--codec", choices=VIDEO_CODECS, help="video codec (default: the recipe's, lerobot's AV1 default); "
                   "h264 is much faster to encode")
    p.add_argument("--report", type=Path, metavar="FILE", help="write the JSON ingest report here "
                   "(default: DATASET.ingest-report.json beside the dataset)")
    p.add_argument("--repo-id", help="LeRobot repo_id stored in the metadata (default flowpro/<dataset name>)")
    p.add_argument("-v", "--verbose", action="count", default=0)
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose, args.quiet)
    from flowpro_data.ingest.run import IngestConfig, run_ingest  # heavy imports only once arguments parse
    report_path = args.report or args.out.parent / f"{args.out.name}.ingest-report.json"
    try:
        cfg = IngestConfig(inputs=tuple(args.inputs), out=args.out, recipe=args.recipe, task=args.task,
                           workers=args.workers, append=args.append, overwrite=args.overwrite, force=args.force,
                           codec=args.codec, report=report_path, repo_id=args.repo_id)
        report = run_ingest(cfg)
    except FlowproError as exc:
        print(f"flowpro-ingest: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(report.summary())
        print(f"report: {report_path}")
    return report.exit_code


if __name__ == "__main__":
    sys.exit(main())
