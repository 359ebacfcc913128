"""Benchmark: flowpro-ingest --executor ray on one machine against the process executor, one run.

The same simulated logs (3 cameras, 480x640 JPEG at 30 Hz) are ingested with --codec h264: one log after
the other (the baseline), --workers 2, and --executor ray with a local Ray instance (started and stopped
by the command, so its start-up is in the time), each setting --repeats times in alternating order.
Reported: wall time with start-up, frames/s of 3-camera data (best of the repeats), the ratio to the
baseline, peak RSS of the process tree (Ray's own processes included), and whether the datasets are
identical (every file's bytes; JSON files by content, meta/flowpro.json without its ingest times). CPU
time counts the command's own process tree; Ray's workers are started by Ray's daemons, outside it, so a
Ray run's `cpu_s` leaves out the parts' work. One machine cannot show what a cluster gains; this measures
what Ray costs where it gains nothing.

    .venv/bin/python -m bench.ingest.bench_ray                  # 3 logs of about 8 s, each setting twice
    .venv/bin/python -m bench.ingest.bench_ray --logs 2 --seconds 5 --repeats 1   # quick check
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from flowpro_data.dataset import content_digests

from ..measure import results_header
from .bench_ingest import ingest, make_log

RUNS: dict[str, tuple[str, ...]] = {
    "process, 1 worker": (),
    "process, --workers 2": ("--workers", "2"),
    "ray, local instance": ("--executor", "ray"),
}
"""The executor settings compared; the first is the baseline."""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=3, help="number of simulated logs")
    ap.add_argument("--seconds", type=float, default=8, help="simulated length of each log")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each setting (best one reported)")
    ap.add_argument("--work", type=Path, default=Path("bench/_work/ray"))
    ap.add_argument("--out", type=Path, default=Path("bench/ingest/results_ray.json"))
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    os.environ.pop("RAY_ADDRESS", None)
    logs = [work / f"log{i}.mcap" for i in range(args.logs)]
    for i, path in enumerate(logs):
        make_log(path, args.seconds, seed=100 + i)
    runs: dict[str, list[dict]] = {name: [] for name in RUNS}
    names = list(RUNS)
    for rep in range(args.repeats):  # the order alternates, so a change in the machine's load hits all alike
        for name in names if rep % 2 == 0 else names[::-1]:
            k = names.index(name)
            runs[name].append(ingest(logs, work / f"ds{k}", "--codec", "h264", *RUNS[name]))
            print(name, runs[name][-1], flush=True)
    best = {name: max(r, key=lambda m: m["fps"]) for name, r in runs.items()}
    base = best[names[0]]
    reference = content_digests(work / "ds0")
    summary = {
        **results_header("bench.ingest.bench_ray"),
        "logs": args.logs, "seconds_per_log": args.seconds, "runs": runs, "best": best,
        "ratio_to_baseline": {name: round(r["fps"] / base["fps"], 2) for name, r in best.items()},
        "identical_to_baseline": {name: content_digests(work / f"ds{k}") == reference for k, name in enumerate(names)},
    }
    args.out.write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
