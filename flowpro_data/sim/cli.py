"""``flowpro-sim-record``: record simulated sessions as flowpro-log/1 MCAP files."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from flowpro_data import profile
from flowpro_data.console import get_logger, progress, setup_logging
from flowpro_data.errors import FlowproError, UsageError
from flowpro_data.recipe import DEFAULT_RECIPE
from flowpro_data.sim.render import CAMERAS, MAX_RESOLUTION
from flowpro_data.sim.session import SessionSummary, SimConfig, record_session

PROG = "flowpro-sim-record"
log = get_logger("sim")


def session_seed(seed: int, session: int) -> int:
    """The seed of session ``session`` of a run with ``seed``: distinct and stable per (seed, session)."""
    return int(np.random.SeedSequence([seed, session]).generate_state(1, dtype=np.uint32)[0])


def parse_resolution(text: str) -> tuple[int, int]:
    """'240x320' -> (240, 320): height x width in pixels."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--resolution: expected HEIGHTxWIDTH such as 240x320, found {text!r}") from None
    return h, w


def parse_cameras(text: str) -> tuple[str, ...]:
    """'top,left_wrist' -> ('top', 'left_wrist'); '' or 'none' -> no cameras."""
    if text.strip().lower() in ("", "none"):
        return ()
    return tuple(c.strip() for c in text.split(",") if c.strip())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Record sessions of the built-in bimanual SO-101 simulator (pick the cube, place it in "
                    "the bin) as flowpro-log/1 MCAP files: joint states at 200 Hz, actions at 50 Hz, JPEG "
                    "cameras at 30 Hz and intervention/rollback events. The same --seed gives byte-identical "
                    "files.",
        epilog="Example: flowpro-sim-record --out logs --sessions 2 --episodes 5 --mode rollout --seed 1")
    p.add_argument("--out", required=True, type=Path, help="output directory; writes session-000.mcap, ...")
    p.add_argument("--sessions", type=int, default=1, help="number of session files (default 1)")
    p.add_argument("--episodes", type=int, default=3, help="episodes per session (default 3)")
    p.add_argument("--mode", choices=("rollout", "expert"), default="rollout",
                   help="rollout: the scripted base policy acts and the scripted operator intervenes, rewinds "
                        "and corrects; expert: the operator demonstrates whole episodes (default rollout)")
    p.add_argument("--ood", action="store_true",
                   help="draw cube placements from the wider out-of-distribution range")
    p.add_argument("--seed", type=int, default=0, help="base seed; each session gets its own derived seed")
    p.add_argument("--encoding", choices=profile.ENCODINGS, default="cdr",
                   help="message encoding: cdr (ROS 2) or json (default cdr)")
    p.add_argument("--cameras", default=",".join(CAMERAS),
                   help=f"comma-separated subset of {','.join(CAMERAS)}, or 'none' (default: all three)")
    p.add_argument("--resolution", default="240x320",
                   help=f"image HEIGHTxWIDTH, at most {MAX_RESOLUTION[0]}x{MAX_RESOLUTION[1]} (default 240x320)")
    p.add_argument("--time-limit", type=float, default=25.0, help="episode time limit in seconds (default 25)")
    p.add_argument("--recipe", default=DEFAULT_RECIPE,
                   help=f"recipe name or TOML file with two SO-101-like arms (default {DEFAULT_RECIPE})")
    p.add_argument("--force", action="store_true", help="overwrite existing session files")
    p.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    return p


def run(args: argparse.Namespace) -> list[SessionSummary]:
    """Record the sessions an argument namespace asks for; returns their summaries."""
    if args.sessions < 1:
        raise UsageError(f"--sessions must be at least 1, found {args.sessions}")
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    base = SimConfig(seed=0, episodes=args.episodes, mode=args.mode, ood=args.ood,
                     cameras=parse_cameras(args.cameras), resolution=parse_resolution(args.resolution),
                     encoding=args.encoding, time_limit_s=args.time_limit, recipe=args.recipe)
    base.load_recipe()  # fail early on a bad recipe
    paths = [out / f"session-{k:03d}.mcap" for k in range(args.sessions)]
    existing = [p.name for p in paths if p.exists()]
    if existing and not args.force:
        raise UsageError(f"{out} already holds {', '.join(existing)}; pass --force to overwrite")
    out.mkdir(parents=True, exist_ok=True)
    summaries = []
    for k, path in progress(list(enumerate(paths)), desc="sessions", unit="session"):
        cfg = replace(base, seed=session_seed(args.seed, k))
        summary = record_session(path, cfg)
        log.info(summary.line())
        summaries.append(summary)
    return summaries


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point; returns the exit status (0 ok, 2 bad input)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(quiet=args.quiet)
    try:
        summaries = run(args)
    except FlowproError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        episodes = sum(s.episodes for s in summaries)
        successes = sum(s.successes for s in summaries)
        interventions = sum(s.interventions for s in summaries)
        simulated = sum(sum(s.durations_s) for s in summaries)
        print(f"wrote {len(summaries)} session(s) to {args.out}: {episodes} episode(s), {successes} success(es), "
              f"{interventions} intervention(s), {simulated:.1f} s simulated")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
