"""flowpro-ingest: raw MCAP logs (ROS 2 or JSON channels) -> a LeRobot v3.0 dataset with interventions."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flowpro_data.cli_config import ConfigParser, option, project, run_cli
from flowpro_data.console import setup_logging
from flowpro_data.ingest.executors import DEFAULT_EXECUTOR, EXECUTORS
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
  flowpro-ingest /shared/logs --out datasets/pick_v1 --executor ray --ray-address auto   # after `ray start --head`
  flowpro-ingest --from-lerobot ~/.cache/huggingface/lerobot/me/rollout_pick --out datasets/pick_dagger
"""


PROG = "flowpro-ingest"


@dataclass(frozen=True, kw_only=True)
class IngestArgs:
    """Settings of flowpro-ingest; the command line is generated from these fields (their docstrings are the
    help). The fields that ``IngestConfig`` / ``FromLerobotConfig`` share by name pass on to them."""

    inputs: tuple[str, ...] = option((), positional=True, metavar="LOG_OR_DIR")
    """.mcap, .bag or .db3 files, ROS 2 bags, or directories."""
    out: Path = option(metavar="DATASET")
    """Dataset directory to write."""
    recipe: str | None = option(None, metavar="R")
    """Recipe name (e.g. sim_bimanual) or path to a .toml file."""
    task: str | None = None
    """Task string for logs without episode_start events."""
    workers: int = option(1, metavar="N")
    """Ingest N logs in parallel processes (--executor process)."""
    executor: str = option(DEFAULT_EXECUTOR, choices=tuple(EXECUTORS), help="Where the logs' parts are built: "
                           + "; ".join(f"{e.name}: {e.help}" for e in EXECUTORS.values()) + ".")
    """Where the logs' parts are built (the help lists the executors of ``EXECUTORS``)."""
    ray_address: str | None = option(None, metavar="ADDR")
    """With --executor ray: the cluster to run on, 'auto' (the one `ray start` started on this machine) or
    HOST:PORT of its head node (default: $RAY_ADDRESS, else a new local Ray instance)."""
    append: bool = False
    """Add the logs to an existing dataset."""
    overwrite: bool = False
    """Replace an existing flowpro dataset (never a directory of other files, never one holding the inputs)."""
    force: bool = False
    """Ingest logs even if their content is already in the dataset."""
    codec: str | None = option(None, choices=VIDEO_CODECS)
    """Video codec (default: the recipe's, lerobot's AV1 default); h264 is much faster to encode."""
    report: Path | None = option(None, metavar="FILE")
    """Write the JSON ingest report here (default: DATASET.ingest-report.json beside the dataset)."""
    repo_id: str | None = None
    """LeRobot repo_id stored in the metadata (default flowpro/<dataset name>)."""
    from_lerobot: Path | None = option(None, metavar="SRC_DATASET")
    """Import a LeRobot v3.0 dataset with DAgger or HIL-SERL intervention columns instead of logs."""
    negative_seconds: float | None = option(None, metavar="S")
    """With --from-lerobot: seconds of policy execution before each takeover that become tau_l (default: the
    recipe's dataset.takeover_negative_s with --recipe, else 1)."""
    verbose: int = option(0, flags=("-v", "--verbose"), count=True)
    """More log output (-v: debug)."""
    quiet: bool = option(False, flags=("-q", "--quiet"))
    """Print only errors and rejected logs (on stderr)."""

    @property
    def report_path(self) -> Path:
        return self.report or self.out.parent / f"{self.out.name}.ingest-report.json"


def config_parser() -> ConfigParser[IngestArgs]:
    return ConfigParser(IngestArgs, prog=PROG, description=DESCRIPTION, epilog=EPILOG)


def build_parser() -> argparse.ArgumentParser:
    return config_parser().parser


def main(argv: list[str] | None = None) -> int:
    cp = config_parser()
    given = cp.given(cp.parser.parse_args(argv))
    _check_mode(cp.parser, given)
    return run_cli(PROG, lambda: _run(cp.build(given)))


def _run(args: IngestArgs) -> int:
    setup_logging(args.verbose, args.quiet)
    if args.from_lerobot is not None:
        return _from_lerobot(args)
    from flowpro_data.ingest.run import IngestConfig, run_ingest  # heavy imports only once arguments parse

    report = run_ingest(project(args, IngestConfig, report=args.report_path))
    _print_outcome(report, args.report_path, args.quiet)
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


LOG_ONLY_OPTIONS = ("task", "append", "force", "codec", "workers", "executor", "ray_address")


def _check_mode(parser: argparse.ArgumentParser, given: dict[str, Any]) -> None:
    """Logs or --from-lerobot, not both; options of one mode are refused in the other (argparse's exit
    status 2 with the usage line)."""
    if given.get("append") and given.get("overwrite"):
        parser.error("argument --overwrite: not allowed with argument --append")
    if given.get("from_lerobot") is None:
        if not given.get("inputs"):
            parser.error("the following arguments are required: LOG_OR_DIR (or --from-lerobot SRC_DATASET)")
        if given.get("negative_seconds") is not None:
            parser.error("--negative-seconds applies to --from-lerobot only")
        return
    if given.get("inputs"):
        parser.error(f"--from-lerobot takes no logs, got {' '.join(given['inputs'])}")
    used = [f"--{o}" for o in LOG_ONLY_OPTIONS if given.get(o) not in (None, False)]
    if used:
        parser.error(f"{', '.join(used)} cannot be used with --from-lerobot (they apply to logs)")


def _from_lerobot(args: IngestArgs) -> int:
    from flowpro_data.ingest.from_lerobot import DEFAULT_NEGATIVE_SECONDS, FromLerobotConfig, run_from_lerobot
    from flowpro_data.recipe import load_recipe

    assert args.from_lerobot is not None
    negative_s = args.negative_seconds
    if negative_s is None:
        negative_s = load_recipe(args.recipe).takeover_negative_s if args.recipe else DEFAULT_NEGATIVE_SECONDS
    report = run_from_lerobot(project(args, FromLerobotConfig, source=args.from_lerobot,
                                      negative_seconds=negative_s, report=args.report_path))
    _print_outcome(report, args.report_path, args.quiet)
    return report.exit_code


if __name__ == "__main__":
    sys.exit(main())
