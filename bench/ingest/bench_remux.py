"""Benchmark: compressed video in the log (foxglove CompressedVideo, H.264) remuxed into the dataset versus
decoded and encoded again, on the same log in one run (issue 12, item 5).

The log is a simulated expert session (3 cameras, 480x640 at 30 Hz) whose JPEG frames are turned into one
H.264 stream per camera (libx264 veryfast, no B-frames, a keyframe every second and at the first frame of
each episode, as a recorder that means its logs for learning would write them). Then the same ingest runs
three times: ``--codec h264`` (remux: the packets are copied), ``--codec h264`` with ``[video] remux =
false`` (decode + encode with the same codec: the baseline), and the default AV1 (decode + encode to
lerobot's codec). Reported: wall time, camera frames/s, the ratios, video size, and the mean absolute pixel
difference of the dataset's frames to the log's own decoded frames. Two times: the whole command (it
includes about 20 s of importing lerobot and torch and the dataset's statistics, the same in every run) and
the log's own part (reading, resampling, video), as the ingest report gives it.

    .venv/bin/python -m bench.ingest.bench_remux                # about 5 minutes on 2 cores
    .venv/bin/python -m bench.ingest.bench_remux --seconds 20   # quick check
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
from mcap.reader import make_reader
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from flowpro_data import profile
from flowpro_data.ingest.compressed_video import PacketDecoder
from flowpro_data.log_rewrite import RewrittenMessage, rewrite_images
from flowpro_data.sim.session import SimConfig, record_session

from ..measure import results_header, run_measured

VIDEO_TYPE = "foxglove_msgs/msg/CompressedVideo"
VIDEO_MSGDEF = ("builtin_interfaces/Time timestamp\nstring frame_id\nuint8[] data\nstring format\n" + "=" * 80
                + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
EPISODE_S = 5.0


def episode_starts_ns(log: Path) -> list[int]:
    with open(log, "rb") as f:
        return [m.log_time for _s, c, m in make_reader(f).iter_messages(topics=[profile.TOPIC_EVENTS])
                if json.loads(m.data).get("type") == "episode_start"]


def to_video_log(src: Path, dst: Path, fps: int = 30) -> dict:
    """Copy ``src`` with every CompressedImage channel as an H.264 CompressedVideo channel (see module doc)."""
    starts = episode_starts_ns(src)
    encode_msg = serialize_dynamic(VIDEO_TYPE, VIDEO_MSGDEF)[VIDEO_TYPE]
    encoders: dict[str, av.codec.context.CodecContext] = {}
    pending: dict[str, list[int]] = {}
    counts: dict[str, int] = {}

    def to_video(topic: str, msg: Any) -> RewrittenMessage:
        topic = topic.replace("/compressed", "/video")
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if topic not in encoders:
            ctx = av.CodecContext.create("libx264", "w")
            ctx.width, ctx.height, ctx.pix_fmt = img.shape[1], img.shape[0], "yuv420p"
            ctx.time_base = Fraction(1, fps)
            ctx.options = {"bf": "0", "tune": "zerolatency", "preset": "veryfast", "crf": "23",
                           "forced-idr": "1", "x264-params": f"keyint={fps}:min-keyint=1:scenecut=0"}
            encoders[topic], pending[topic], counts[topic] = ctx, list(starts), 0
        stamp = profile.stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        frame = av.VideoFrame.from_ndarray(img, format="bgr24")
        frame.pts = counts[topic]
        if pending[topic] and stamp >= pending[topic][0] - 500_000_000 // fps:
            frame.pict_type = av.video.frame.PictureType.I  # the episode's first frame: a keyframe
            pending[topic].pop(0)
        counts[topic] += 1
        (packet,) = encoders[topic].encode(frame)
        data = encode_msg({"timestamp": {"sec": msg.header.stamp.sec, "nanosec": msg.header.stamp.nanosec},
                           "frame_id": msg.header.frame_id, "data": bytes(packet), "format": "h264"})
        return RewrittenMessage(topic, VIDEO_TYPE, "ros2msg", VIDEO_MSGDEF.encode(), data)

    rewrite_images(src, dst, to_video, log_time_order=True)
    return {"camera_frames": sum(counts.values()), "cameras": len(counts)}


def ingest(log: Path, out: Path, *extra: str) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    report = out.parent / f"{out.name}.report.json"
    cmd = [sys.executable, "-m", "flowpro_data.ingest.cli", str(log), "--out", str(out), "-q", "--report",
           str(report), *extra]
    m = run_measured(cmd, env=os.environ | {"FLOWPRO_NO_PROGRESS": "1"})
    info = json.loads((out / "meta" / "info.json").read_text())
    cams = [k for k, v in info["features"].items() if v["dtype"] == "video"]
    log = json.loads(report.read_text())["logs"][0]
    warnings = log["warnings"]
    return {"seconds": round(m.seconds, 2), "log_seconds": log["seconds"], "frames": info["total_frames"],
            "cameras": len(cams), "camera_fps": round(info["total_frames"] * len(cams) / m.seconds, 1),
            "log_camera_fps": round(info["total_frames"] * len(cams) / log["seconds"], 1),
            "peak_rss_mb": round(m.peak_rss_mb), "video_mb": round(_du(out / "videos"), 1),
            "reencode_warnings": [w for w in warnings if "re-encoded" in w]}


def fidelity(log: Path, dataset: Path, topic: str, key: str) -> float:
    """Mean absolute difference (0-255) of the dataset's first episode frames to the log's decoded frames,
    matched in order (one message per frame: the remux condition, which holds for this log)."""
    with open(log, "rb") as f:
        reader = make_reader(f)
        factory, decoder, packet_decoder, frames = DecoderFactory(), None, PacketDecoder("h264"), []
        for schema, _c, m in reader.iter_messages(topics=[topic], log_time_order=True):
            decoder = decoder or factory.decoder_for("cdr", schema)
            frames += [img for _, img in packet_decoder.decode(len(frames), bytes(decoder(m.data).data))]
            if len(frames) >= 200:
                break
    mp4 = sorted((dataset / "videos" / key).rglob("*.mp4"))[0]
    with av.open(str(mp4)) as c:
        got = [fr.to_ndarray(format="bgr24") for _, fr in zip(range(100), c.decode(video=0), strict=False)]
    first = _first_frame_offset(frames, got[0])
    return round(float(np.mean([np.abs(a.astype(int) - b.astype(int)).mean()
                                for a, b in zip(frames[first:first + len(got)], got, strict=False)])), 3)


def _first_frame_offset(frames: list[np.ndarray], img: np.ndarray) -> int:
    return int(np.argmin([np.abs(f.astype(int) - img.astype(int)).mean() for f in frames[:100]]))


def _du(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=40, help="simulated length of the log")
    ap.add_argument("--work", type=Path, default=Path("bench/_work/remux"))
    ap.add_argument("--out", type=Path, default=Path("bench/ingest/results_remux.json"))
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    res: dict = dict(results_header("bench.ingest.bench_remux"))
    jpeg_log, video_log = work / "expert.mcap", work / "expert_video.mcap"
    if not jpeg_log.exists():
        record_session(jpeg_log, SimConfig(seed=5, mode="expert", episodes=max(1, round(args.seconds / EPISODE_S)),
                                           resolution=(480, 640)))
    res["log"] = to_video_log(jpeg_log, video_log) | {"mb": round(video_log.stat().st_size / 1e6, 1)}
    print("log", res["log"], flush=True)
    recipe = work / "no_remux.toml"
    recipe.write_text('name = "no_remux"\n[video]\ncodec = "h264"\nremux = false\n')
    res["remux_h264"] = ingest(video_log, work / "ds_remux", "--codec", "h264")
    print("remux", res["remux_h264"], flush=True)
    res["decode_encode_h264"] = ingest(video_log, work / "ds_reencode", "--recipe", str(recipe))
    print("decode+encode h264", res["decode_encode_h264"], flush=True)
    res["decode_encode_av1"] = ingest(video_log, work / "ds_av1")
    print("decode+encode av1", res["decode_encode_av1"], flush=True)
    topic, key = "/camera/top/video", "observation.images.top"
    res["mean_abs_diff_to_log_frames"] = {name: fidelity(video_log, work / ds, topic, key)
                                          for name, ds in (("remux_h264", "ds_remux"),
                                                           ("decode_encode_h264", "ds_reencode"),
                                                           ("decode_encode_av1", "ds_av1"))}
    res["ratios"] = {f"remux_vs_{base}_{what}": round(res[base][what] / res["remux_h264"][what], 2)
                     for base in ("decode_encode_h264", "decode_encode_av1") for what in ("seconds", "log_seconds")}
    args.out.write_text(json.dumps(res, indent=1))
    print(json.dumps(res["ratios"] | {"fidelity": res["mean_abs_diff_to_log_frames"]}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
