"""Benchmark: flowpro-ingest against lerobot's add_frame converter and the encode-only ceiling, one run.

All three write the same frames of the same simulated logs (3 cameras, 480x640 JPEG at 30 Hz) with the
same codec settings (lerobot's defaults: AV1 via SVT-AV1, CRF 30, preset 12, GOP 2). Reported: frames/s
of 3-camera data (one frame = one time step with all cameras), the ratios, peak RSS for a short and a
long log, the H.264 option, and --workers.

    .venv/bin/python -m bench.ingest.bench_ingest                 # full run (about 30 minutes on 2 cores)
    .venv/bin/python -m bench.ingest.bench_ingest --seconds 20 --long-minutes 2   # quick check
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

import psutil

from flowpro_data.dataset import read_info
from flowpro_data.recipe import VideoSettings, inferred_recipe
from flowpro_data.sim.session import SimConfig, record_session

from ..measure import run_measured
from .baselines import encode_only, prepare_encode_only

EPISODE_S = 5.0  # mean simulated length of a rollout episode (measured: 6 episodes, 29.9 s), for sizing logs


def make_log(path: Path, seconds: float, seed: int) -> dict:
    if not path.exists():
        cfg = SimConfig(seed=seed, episodes=max(1, round(seconds / EPISODE_S)), resolution=(480, 640))
        summary = record_session(path, cfg)
        return {"episodes": summary.episodes, "simulated_s": round(sum(summary.durations_s), 1)}
    return {}


def frames_of(dataset: Path) -> int:
    return read_info(dataset)["total_frames"]


def ingest(logs: list[Path], out: Path, *extra: str) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "flowpro_data.ingest.cli", *map(str, logs), "--out", str(out), "-q",
           "--report", str(out.parent / f"{out.name}.report.json"), *extra]
    m = run_measured(cmd, env=os.environ | {"FLOWPRO_NO_PROGRESS": "1"})
    frames = frames_of(out)
    return {"seconds": round(m.seconds, 2), "frames": frames, "fps": round(frames / m.seconds, 2),
            "peak_rss_mb": round(m.peak_rss_mb), "video_mb": round(_du(out / "videos"), 1)}


def _du(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60, help="simulated length of the comparison log")
    ap.add_argument("--long-minutes", type=float, default=10, help="length of the long log (peak RSS)")
    ap.add_argument("--work", type=Path, default=Path("bench/_work/ingest"))
    ap.add_argument("--out", type=Path, default=Path("bench/ingest/results.json"))
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    res: dict = {"command": " ".join(["python -m bench.ingest.bench_ingest", *sys.argv[1:]]),
                 "machine": f"{platform.processor() or platform.machine()}, {psutil.cpu_count()} cores, "
                            f"{psutil.virtual_memory().total / 2**30:.0f} GiB", "date": time.strftime("%Y-%m-%d")}
    short = work / "short.mcap"
    res["short_log"] = make_log(short, args.seconds, seed=11) | {"mb": round(short.stat().st_size / 1e6)}
    print("logs ready", res["short_log"], flush=True)

    res["flowpro_av1"] = ingest([short], work / "ds_av1")
    print("flowpro av1", res["flowpro_av1"], flush=True)

    jobs = prepare_encode_only([short], inferred_recipe())
    n = len(jobs[0][1])
    ceilings = {}
    for parallel in (True, False):
        t = time.perf_counter()
        encode_only(jobs, work / "ceiling", 30, VideoSettings(), parallel)
        ceilings["threads" if parallel else "sequential"] = round(n / (time.perf_counter() - t), 2)
    del jobs
    res["encode_only_fps"] = ceilings
    print("ceiling", ceilings, flush=True)

    shutil.rmtree(work / "ds_add_frame", ignore_errors=True)
    m = run_measured([sys.executable, "-m", "bench.ingest.baselines", "add_frame",
                      str(work / "ds_add_frame"), str(short)], env=os.environ | {"HF_HUB_OFFLINE": "1"})
    frames = frames_of(work / "ds_add_frame")
    res["add_frame"] = {"seconds": round(m.seconds, 2), "frames": frames, "fps": round(frames / m.seconds, 2),
                        "peak_rss_mb": round(m.peak_rss_mb)}
    print("add_frame", res["add_frame"], flush=True)

    res["flowpro_h264"] = ingest([short], work / "ds_h264", "--codec", "h264")
    print("flowpro h264", res["flowpro_h264"], flush=True)

    halves = [work / "half0.mcap", work / "half1.mcap"]
    for i, p in enumerate(halves):
        make_log(p, args.seconds / 2, seed=20 + i)
    res["workers_1"] = ingest(halves, work / "ds_w1", "--codec", "h264")
    res["workers_2"] = ingest(halves, work / "ds_w2", "--codec", "h264", "--workers", "2")
    print("workers", res["workers_1"], res["workers_2"], flush=True)

    long = work / "long.mcap"
    res["long_log"] = make_log(long, args.long_minutes * 60, seed=12) | {"mb": round(long.stat().st_size / 1e6)}
    res["flowpro_h264_long"] = ingest([long], work / "ds_long", "--codec", "h264")
    print("long", res["flowpro_h264_long"], flush=True)

    best = max(ceilings.values())
    res["ratios"] = {
        "flowpro_av1_vs_encode_only": round(res["flowpro_av1"]["fps"] / best, 3),
        "flowpro_av1_vs_add_frame": round(res["flowpro_av1"]["fps"] / res["add_frame"]["fps"], 2),
        "flowpro_h264_vs_add_frame": round(res["flowpro_h264"]["fps"] / res["add_frame"]["fps"], 2),
        "workers_2_vs_1": round(res["workers_2"]["fps"] / res["workers_1"]["fps"], 2),
        "peak_rss_long_vs_short_h264": round(
            res["flowpro_h264_long"]["peak_rss_mb"] / res["flowpro_h264"]["peak_rss_mb"], 2),
    }
    args.out.write_text(json.dumps(res, indent=1))
    print(json.dumps(res["ratios"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
