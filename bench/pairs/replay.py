"""The chunk-quality replay audit of a simulator dataset's pairs table (flowpro_data.sim.replay).

Usage (from the repository root, with the package installed):
    .venv/bin/python -m bench.pairs.replay DATASET --round K [--frames H] [--max-states 60] [--seed 0]
        [--time-limit-s 15] [--ignore-valid] [--expert-timing proportional|nominal] [--json out.json]

For each preference tuple (or a random sample of ``--max-states``), the simulator is reset to its state
M, the chosen or the rejected chunk plays open-loop for ``--frames`` frames (default the whole chunk; as
ChunkPolicy plays a chunk; both for as long, never past the shorter valid length unless
``--ignore-valid``), then the scripted expert finishes the task. The expert's waypoints take the share of
their nominal time that is left of their travel (``--expert-timing proportional``, the default), so a chunk
that made progress within a stage finishes sooner; ``nominal`` is the agents' own fixed stage durations,
which give a chunk no credit until it completes a stage (most tuples then tie). The sample is drawn over the dataset's
frames, so two tables of the same dataset (before and after a change) are replayed on the same states
wherever both have a tuple. It prints how often chosen beats, ties (within 0.1 s) or loses to rejected,
and the median completion times, over the genuine states (the task not yet solved or decided at M).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from flowpro_data.dataset import pairs_path
from flowpro_data.sim import motion
from flowpro_data.sim.replay import TIE_S, StateReplay, replay_pairs

EXPERT_TIMINGS: dict[str, motion.Timing] = {"proportional": motion.PROPORTIONAL, "nominal": motion.NOMINAL}


def summarize(replays: list[StateReplay]) -> dict[str, object]:
    """Verdict fractions and median times over the genuine states; solved-at-M states counted apart."""
    genuine = [r for r in replays if not r.solved_at_m]
    verdicts = [r.verdict() for r in genuine]
    n = len(genuine)

    def median(xs: list[float | None]) -> float | None:
        ok = [x for x in xs if x is not None]
        return float(np.median(ok)) if ok else None

    return {
        "states": len(replays), "solved_at_m": len(replays) - n, "genuine": n,
        **{v: (verdicts.count(v) / n if n else None) for v in ("better", "tie", "worse")},
        "expert_success": sum(r.expert_s is not None for r in genuine) / n if n else None,
        "chosen_success": sum(r.chosen_s is not None for r in genuine) / n if n else None,
        "rejected_success": sum(r.rejected_s is not None for r in genuine) / n if n else None,
        "median_expert_s": median([r.expert_s for r in genuine]),
        "median_chosen_s": median([r.chosen_s for r in genuine]),
        "median_rejected_s": median([r.rejected_s for r in genuine]),
        "tie_s": TIE_S,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path, help="an ingested simulator dataset with pairs/round-KKK.parquet")
    ap.add_argument("--round", type=int, required=True)
    ap.add_argument("--frames", type=int, default=None, help="chunk frames played before the expert (default: the "
                                                              "whole chunk, H; the policy re-plans after n_execute)")
    ap.add_argument("--max-states", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit-s", type=float, default=15.0)
    ap.add_argument("--ignore-valid", action="store_true", help="play the padding past a chunk's valid length too")
    ap.add_argument("--expert-timing", choices=sorted(EXPERT_TIMINGS), default="proportional",
                    help="how the expert that takes over is timed (motion.Timing)")
    ap.add_argument("--json", type=Path, default=None, help="write the summary and every state's times here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    path = pairs_path(args.dataset, args.round)
    frames = args.frames or int(pq.read_schema(path).metadata[b"flowpro.horizon"])
    replays = list(replay_pairs(args.dataset, path, n_frames=frames,
                                max_states=args.max_states, seed=args.seed, time_limit_s=args.time_limit_s,
                                use_valid=not args.ignore_valid, expert_timing=EXPERT_TIMINGS[args.expert_timing]))
    summary = summarize(replays)
    summary["seconds"] = time.perf_counter() - t0
    print(json.dumps(summary, indent=1))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "summary": summary,
                                         "states": [asdict(r) for r in replays]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
