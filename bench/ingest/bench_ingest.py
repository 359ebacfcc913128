"""Benchmark: flowpro-ingest against the encode-only ceiling and lerobot's add_frame converter, one run.

All write the same frames with the same codec settings (lerobot's defaults: AV1 via SVT-AV1, CRF 30,
preset 12, GOP 2, yuv420p). Two kinds of content, each 3 cameras of 480x640 JPEG at 30 Hz:
- ``sim``: a simulated rollout log (flowpro_data.sim): cameras moving over a full-frame wood texture;
- ``textured``: a static textured scene with one moving object and per-frame sensor noise
  (bench/ingest/textured.py), 30 s by default.
The ceiling (baselines.encode_only) decodes each JPEG with OpenCV and encodes it with PyAV, one camera
after the other, nothing else, timed in this process. Ceiling and ingest alternate ``--repeat`` times on
each content, so both see the same machine load; the ratio reported is the median of the per-pair
ratios. Reported: camera frames/s (3 per time step), CPU seconds, the ratios, the load average, peak RSS
of ingest on a 15-s and a 30-s textured log; unless --ratio-only, also add_frame, the H.264 option,
--workers and a long simulated log.

    .venv/bin/python -m bench.ingest.bench_ingest                 # full run (about 40 minutes on 2 cores)
    .venv/bin/python -m bench.ingest.bench_ingest --ratio-only    # ceiling ratios and peak RSS only
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import sys
import time
from pathlib import Path

from flowpro_data.dataset import read_info
from flowpro_data.recipe import VideoSettings, inferred_recipe
from flowpro_data.sim.session import SimConfig, record_session

from ..measure import results_header, run_measured
from .baselines import encode_only, prepare_encode_only
from .textured import write_textured_log

EPISODE_S = 5.0  # mean simulated length of a rollout episode (measured: 6 episodes, 29.9 s), for sizing logs


def make_log(path: Path, seconds: float, seed: int) -> dict:
    if not path.exists():
        cfg = SimConfig(seed=seed, episodes=max(1, round(seconds / EPISODE_S)), resolution=(480, 640))
        summary = record_session(path, cfg)
        return {"episodes": summary.episodes, "simulated_s": round(sum(summary.durations_s), 1)}
    return {}


def frames_of(dataset: Path) -> int:
    return read_info(dataset)["total_frames"]


def _cpu_s(who: int) -> float:
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def ingest(logs: list[Path], out: Path, *extra: str) -> dict:
    """One flowpro-ingest command in a child process: wall time (start-up included), CPU, peak RSS."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "flowpro_data.ingest.cli", *map(str, logs), "--out", str(out), "-q",
           "--report", str(out.parent / f"{out.name}.report.json"), *extra]
    cpu0 = _cpu_s(resource.RUSAGE_CHILDREN)
    m = run_measured(cmd, env=os.environ | {"FLOWPRO_NO_PROGRESS": "1"})
    cpu = _cpu_s(resource.RUSAGE_CHILDREN) - cpu0
    frames = frames_of(out)
    return {"seconds": round(m.seconds, 2), "cpu_s": round(cpu, 2), "frames": frames,
            "fps": round(frames / m.seconds, 2), "peak_rss_mb": round(m.peak_rss_mb),
            "video_mb": round(_du(out / "videos"), 1)}


def ceiling_vs_ingest(log: Path, work: Path, repeat: int) -> dict:
    """Alternate the encode-only ceiling and flowpro-ingest (AV1) on one log; frames/s count camera frames."""
    jobs = prepare_encode_only([log], inferred_recipe())
    n_cams = len(jobs)
    rows = []
    for _ in range(repeat):
        load = os.getloadavg()[0]
        cpu0, t = _cpu_s(resource.RUSAGE_SELF), time.perf_counter()
        n = encode_only(jobs, work / "ceiling", 30, VideoSettings())
        seconds, cpu = time.perf_counter() - t, _cpu_s(resource.RUSAGE_SELF) - cpu0
        ing = ingest([log], work / f"ds_{log.stem}")
        ing_fps = ing["frames"] * n_cams / ing["seconds"]
        rows.append({"load_1min": round(load, 2), "ceiling_fps": round(n / seconds, 1), "ceiling_cpu_s": round(cpu, 2),
                     "ingest_fps": round(ing_fps, 1), "ingest_cpu_s": ing["cpu_s"],
                     "ingest_peak_rss_mb": ing["peak_rss_mb"], "ratio": round(ing_fps / (n / seconds), 3)})
        print(log.name, rows[-1], flush=True)
    median = statistics.median(r["ratio"] for r in rows)
    return {"camera_frames": int(n), "runs": rows, "median_ratio": round(median, 3),
            "load_1min": [r["load_1min"] for r in rows]}


def _du(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60, help="simulated length of the comparison log")
    ap.add_argument("--long-minutes", type=float, default=10, help="length of the long log (peak RSS)")
    ap.add_argument("--textured-seconds", type=float, default=30, help="length of the textured-scene log")
    ap.add_argument("--repeat", type=int, default=3, help="ceiling/ingest pairs per content (median reported)")
    ap.add_argument("--ratio-only", action="store_true", help="only the ceiling ratios and the peak RSS")
    ap.add_argument("--work", type=Path, default=Path("bench/_work/ingest"))
    ap.add_argument("--out", type=Path, default=Path("bench/ingest/results.json"))
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    res: dict = dict(results_header("bench.ingest.bench_ingest"))
    short = work / "short.mcap"
    res["short_log"] = make_log(short, args.seconds, seed=11) | {"mb": round(short.stat().st_size / 1e6)}
    textured = {}
    for seconds in sorted({15.0, args.textured_seconds}):
        textured[seconds] = work / f"textured_{seconds:g}s.mcap"
        if not textured[seconds].exists():
            write_textured_log(textured[seconds], seconds, seed=3)
    res["textured_log"] = {"seconds": args.textured_seconds,
                           "mb": round(textured[args.textured_seconds].stat().st_size / 1e6)}
    print("logs ready", res["short_log"], res["textured_log"], flush=True)

    res["ceiling"] = {"sim": ceiling_vs_ingest(short, work, args.repeat),
                      "textured": ceiling_vs_ingest(textured[args.textured_seconds], work, args.repeat)}
    res["textured_peak_rss_mb"] = {f"{s:g}s": ingest([p], work / "ds_rss")["peak_rss_mb"] for s, p in textured.items()}
    print("peak RSS", res["textured_peak_rss_mb"], flush=True)
    res["ratios"] = {f"flowpro_av1_vs_encode_only_{k}": v["median_ratio"] for k, v in res["ceiling"].items()}
    rss = list(res["textured_peak_rss_mb"].values())
    res["ratios"]["peak_rss_textured_long_vs_short"] = round(rss[-1] / rss[0], 2)
    if args.ratio_only:
        args.out.write_text(json.dumps(res, indent=1))
        print(json.dumps(res["ratios"], indent=1))
        return 0

    res["flowpro_av1"] = ingest([short], work / "ds_av1")
    print("flowpro av1", res["flowpro_av1"], flush=True)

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

    res["ratios"] |= {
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
