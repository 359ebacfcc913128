"""flowpro-ingest: raw MCAP logs (ROS 2 or JSON channels) -> a LeRobot v3.0 dataset with interventions."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from flowpro_data.console import setup_logging
from flowpro_data.errors import FlowproError
from flowpro_data.recipe import VIDEO_CODECS

DESCRIPTION = """\
Convert intervention-and-rollback logs (flowpro-log/1 MCAP: ROS 2 CDR or JSON channels) into a LeRobot
v3.0 dataset. Every contiguous control segment becomes one episode; frames carry intervention.phase
(0 autonomous, 1 rolled-back policy segment, 2 operator correction) and intervention.index, and
meta/interventions.parquet lists every intervention. The rewind and scene reset are not written.

Inputs may be .mcap files, ROS 1 .bag files, ROS 2 bags (a directory with metadata.yaml and .mcap or
.db3 files, or a lone .db3), or directories of them. Cameras may be JPEG/PNG, raw 8-bit images, or H.264 /
H.265 video (foxglove CompressedVideo: copied without re-encoding when --codec matches and it fits the grid).
Without --recipe, joint names come from the JointState messages on /joint_states and /action,
cameras from /camera/NAME/compressed, and the frame rate is 30 fps.

With --from-lerobot SRC_DATASET (no logs), a LeRobot v3.0 dataset that already marks operator frames
(lerobot's DAgger rollout: column intervention; HIL-SERL: complementary_info.is_intervention) becomes
such a dataset: at every takeover the policy's last --negative-seconds before it are tau_l (phase 1),
the operator's frames are tau_w (phase 2), and the episode is split there. Frames are rewritten, the
source's mp4 files are hard-linked (or copied), never decoded or re-encoded; the source is not modified.
A source episode whose operator drives from its first frame is left out and reported.

Exit status: 0 every log ingested (or already present); 1 some logs rejected or only partly
recovered (with --from-lerobot: some source episodes left out), the rest ingested; 2 bad usage or
nothing ingested.
"""

EPILOG = """\
examples:
  flowpro-ingest logs/ --out datasets/pick_v1 --recipe sim_bimanual
  flowpro-ingest new_logs/*.mcap --out datasets/pick_v1 --append --workers 2
  flowpro-ingest demo.mcap --out datasets/sft --task "pick up the cube" --codec h264
  flowpro-ingest --from-lerobot ~/.cache/huggingface/lerobot/me/rollout_pick --out datasets/pick_dagger
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flowpro-ingest", description=DESCRIPTION, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="*", metavar="LOG_OR_DIR",
                   help=".mcap, .bag or .db3 files, ROS 2 bags, or directories")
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
    p.add_argument("--from-lerobot", type=Path, metavar="SRC_DATASET",
                   help="import a LeRobot v3.0 dataset with DAgger or HIL-SERL intervention columns instead of logs")
    p.add_argument("--negative-seconds", type=float, metavar="S",
                   help="with --from-lerobot: seconds of policy execution before each takeover that become "
                   "tau_l (default: the recipe's dataset.takeover_negative_s with --recipe, else 1)")
    p.add_argument("-v", "--verbose", action="count", default=0)
    p.add_argument("-q", "--quiet", action="store_true", help="print only errors and rejected logs (on stderr)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_mode(parser, args)
    setup_logging(args.verbose, args.quiet)
    report_path = args.report or args.out.parent / f"{args.out.name}.ingest-report.json"
    if args.from_lerobot is not None:
        return _from_lerobot(args, report_path)
    from flowpro_data.ingest.run import IngestConfig, run_ingest  # heavy imports only once arguments parse
    try:
        cfg = IngestConfig(inputs=tuple(args.inputs), out=args.out, recipe=args.recipe, task=args.task,
                           workers=args.workers, append=args.append, overwrite=args.overwrite, force=args.force,
                           codec=args.codec, report=report_path, repo_id=args.repo_id)
        report = run_ingest(cfg)
    except FlowproError as exc:
        print(f"flowpro-ingest: error: {exc}", file=sys.stderr)
        return 2
    _print_outcome(report, report_path, args.quiet)
    return report.exit_code


def _print_outcome(report: Any, report_path: Path, quiet: bool) -> None:
    """The summary on stdout; with -q only what went wrong, on stderr: every rejected log (or left-out
    source episode) and every error, so a failing run is never silent (its exit status alone says little)."""
    if not quiet:
        print(report.summary())
        print(f"report: {report_path}")
        return
    if hasattr(report, "logs"):  # an IngestReport
        lines = [f"{r.log}: {r.status}: {e}" for r in report.logs for e in (r.errors or ["(no message)"])
                 if r.status == "rejected" or r.errors]
    else:  # an ImportReport (--from-lerobot)
        lines = [f"{report.source}: left out: {r}" for r in report.rejected]
    if report.exit_code != 0 and not report.dataset_written:
        lines.append(f"dataset {report.dataset} was not changed")
    for line in lines:
        print(f"flowpro-ingest: {line}", file=sys.stderr)
    if lines:
        print(f"flowpro-ingest: report: {report_path}", file=sys.stderr)


LOG_ONLY_OPTIONS = ("task", "append", "force", "codec")


def _check_mode(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Logs or --from-lerobot, not both; options of one mode are refused in the other (exit status 2)."""
    if args.from_lerobot is None:
        if not args.inputs:
            parser.error("the following arguments are required: LOG_OR_DIR (or --from-lerobot SRC_DATASET)")
        if args.negative_seconds is not None:
            parser.error("--negative-seconds applies to --from-lerobot only")
        return
    if args.inputs:
        parser.error(f"--from-lerobot takes no logs, got {' '.join(args.inputs)}")
    given = [f"--{o}" for o in LOG_ONLY_OPTIONS if getattr(args, o) not in (None, False)]
    if args.workers != 1:
        given.append("--workers")
    if given:
        parser.error(f"{', '.join(given)} cannot be used with --from-lerobot (they apply to logs)")


def _from_lerobot(args: argparse.Namespace, report_path: Path) -> int:
    from flowpro_data.ingest.from_lerobot import DEFAULT_NEGATIVE_SECONDS, FromLerobotConfig, run_from_lerobot
    from flowpro_data.recipe import load_recipe

    try:
        negative_s = args.negative_seconds
        if negative_s is None:
            negative_s = load_recipe(args.recipe).takeover_negative_s if args.recipe else DEFAULT_NEGATIVE_SECONDS
        cfg = FromLerobotConfig(source=args.from_lerobot, out=args.out, overwrite=args.overwrite,
                                negative_seconds=negative_s, repo_id=args.repo_id, report=report_path)
        report = run_from_lerobot(cfg)
    except FlowproError as exc:
        print(f"flowpro-ingest: error: {exc}", file=sys.stderr)
        return 2
    _print_outcome(report, report_path, args.quiet)
    return report.exit_code


if __name__ == "__main__":
    sys.exit(main())
