"""Benchmark: flowpro-ingest --from-lerobot on an hour of 3-camera DAgger data, against lerobot's own writer.

The source (bench/import/synthetic.py, built once and kept in bench/_work/import) is a LeRobot v3.0
dataset of 60 one-minute episodes, 3 takeovers each, 3 cameras at 480x640 in real AV1 mp4 files. The
import only reads metadata and frame tables and hard-links the mp4 files, so video size and content
do not enter its cost; the baseline's cost is all video.

- import: the CLI in a child process, wall time and peak RSS (start-up, i.e. importing lerobot and
  torch, included), run ``--repeats`` times; the report's own time excludes start-up.
- check: frames decoded through LeRobotDataset at split points of the import equal the source's.
- baseline: what a user would otherwise write: read each frame through LeRobotDataset (3 AV1
  decodes), add_frame with the labels, save_episode (PNG staging, AV1 encode with lerobot's
  defaults), finalize; timed on the first ``--baseline-frames`` frames and extrapolated per frame.

    .venv/bin/python -m bench.import.bench_import                     # about 5 minutes on 2 cores
    .venv/bin/python -m bench.import.bench_import --minutes 5 --baseline-frames 60   # quick check
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..measure import results_header, run_measured
from . import synthetic


def source_dataset(work: Path, minutes: float) -> tuple[Path, dict[str, Any]]:
    """The cached synthetic source (rebuilt when its length differs)."""
    root = work / f"src_{minutes:g}min"
    summary_path = work / f"src_{minutes:g}min.json"
    if root.exists() and summary_path.exists():
        return root, json.loads(summary_path.read_text())
    shutil.rmtree(root, ignore_errors=True)
    t0 = time.perf_counter()
    summary = synthetic.build(root, minutes)
    summary["build_seconds"] = round(time.perf_counter() - t0, 1)
    summary_path.write_text(json.dumps(summary))
    return root, summary


def timed_import(src: Path, out: Path) -> dict[str, Any]:
    shutil.rmtree(out, ignore_errors=True)
    report = out.parent / f"{out.name}.report.json"
    cmd = [sys.executable, "-m", "flowpro_data.ingest.cli", "--from-lerobot", str(src), "--out", str(out), "-q",
           "--report", str(report)]
    m = run_measured(cmd, env=os.environ | {"FLOWPRO_NO_PROGRESS": "1", "HF_HUB_OFFLINE": "1"})
    rep = json.loads(report.read_text())
    return {"wall_s": round(m.seconds, 2), "in_process_s": rep["seconds"], "peak_rss_mb": round(m.peak_rss_mb),
            "exit_code": m.returncode, "episodes": rep["episodes"], "frames": rep["frames"],
            "interventions": rep["interventions"]}


def check_frames(src: Path, out: Path, n_checks: int = 6) -> dict[str, Any]:
    """Decode the first frame of some late new episodes from both datasets; they must be equal."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    new = LeRobotDataset("bench/import", root=out, video_backend="pyav")
    old = LeRobotDataset("bench/source", root=src, video_backend="pyav")
    starts = [int(ep["dataset_from_index"]) for ep in new.meta.episodes][-n_checks:]
    worst = 0.0
    for i in starts:
        a, b = new[i], old[i]
        for key in new.meta.video_keys:
            worst = max(worst, float((a[key] - b[key]).abs().max()))
    return {"checked_frames": starts, "max_abs_pixel_difference": worst}


def baseline(src: Path, out: Path, frames: int) -> dict[str, Any]:
    """lerobot's writer on the first ``frames`` frames (decode + add_frame + encode), seconds per frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    shutil.rmtree(out, ignore_errors=True)
    source = LeRobotDataset("bench/source", root=src, video_backend="pyav")
    features = {k: v for k, v in source.meta.features.items()
                if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")}
    features |= {k: {"dtype": "int64", "shape": (1,), "names": None} for k in ("intervention.phase",
                                                                             "intervention.index")}
    t0 = time.perf_counter()
    target = LeRobotDataset.create("bench/add_frame", source.meta.fps, features, root=out, use_videos=True,
                                   video_backend="pyav")
    operator = source.hf_dataset.with_format("numpy")[:frames]["intervention"].astype(bool)
    for i in range(frames):
        item = source[i]
        frame = {k: item[k].numpy() for k in ("observation.state", "action")}
        frame |= {k: (item[k].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                  for k in source.meta.video_keys}
        frame["intervention"] = np.array([operator[i]])
        frame["intervention.phase"] = np.array([2 if operator[i] else 0])  # labels cost nothing beside video
        frame["intervention.index"] = np.array([0 if operator[i] else -1])
        frame["task"] = item["task"]
        target.add_frame(frame)
    target.save_episode()
    target.finalize()
    seconds = time.perf_counter() - t0
    return {"frames": frames, "seconds": round(seconds, 2), "seconds_per_frame": round(seconds / frames, 4),
            "frames_per_s": round(frames / seconds, 2)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60, help="length of the synthetic source")
    ap.add_argument("--repeats", type=int, default=3, help="import runs")
    ap.add_argument("--baseline-frames", type=int, default=150, help="frames the baseline writes")
    ap.add_argument("--work", type=Path, default=Path("bench/_work/import"))
    ap.add_argument("--out", type=Path, default=Path("bench/import/results.json"))
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    res: dict[str, Any] = dict(results_header("bench.import.bench_import"))
    src, res["source"] = source_dataset(args.work, args.minutes)
    print("source", res["source"], flush=True)
    out = args.work / "imported"
    res["import_runs"] = [timed_import(src, out) for _ in range(args.repeats)]
    print("import", res["import_runs"], flush=True)
    res["check"] = check_frames(src, out)
    print("check", res["check"], flush=True)
    res["baseline"] = baseline(src, args.work / "add_frame", args.baseline_frames)
    print("baseline", res["baseline"], flush=True)
    wall = statistics.median(r["wall_s"] for r in res["import_runs"])
    inside = statistics.median(r["in_process_s"] for r in res["import_runs"])
    extrapolated = res["baseline"]["seconds_per_frame"] * res["source"]["frames"]
    res["summary"] = {
        "import_wall_s_median": wall, "import_in_process_s_median": inside,
        "import_frames_per_s": round(res["source"]["frames"] / wall),
        "baseline_extrapolated_s": round(extrapolated), "ratio_wall": round(extrapolated / wall),
        "ratio_in_process": round(extrapolated / inside)}
    args.out.write_text(json.dumps(res, indent=1))
    print(json.dumps(res["summary"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
