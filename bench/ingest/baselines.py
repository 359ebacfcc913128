"""The two references flowpro-ingest is measured against (bench only, not part of the package).

- ``convert_with_add_frame``: the converter a user writes today on lerobot's own path: read the MCAP,
  pick the frame-grid samples, decode each JPEG, ``add_frame`` / ``save_episode`` / ``finalize`` with
  lerobot's default settings (PNG staging, then AV1 encoding of each episode).
- ``encode_only``: the ceiling: OpenCV decodes the same JPEG frames (cv2.imdecode) and PyAV encodes them
  with the same codec settings, one camera after the other, nothing else (no MCAP reading, no parquet, no
  stats). (An earlier ceiling decoded with FFmpeg's mjpeg decoder, which is slower than OpenCV's
  libjpeg-turbo: ingest then looked faster than its own ceiling.)
Both produce the same frames as flowpro-ingest: the grid and sample choice come from flowpro's own
planner so the comparison is about writing, not about alignment rules.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from flowpro_data.ingest.part import IngestOptions, resample_segment
from flowpro_data.ingest.reader import Decoders, LogReader
from flowpro_data.ingest.segments import plan_episodes
from flowpro_data.ingest.source import LogSource
from flowpro_data.ingest.streams import IMAGE_SCHEMAS, collect_streams, image_bytes
from flowpro_data.recipe import Recipe, VideoSettings


def planned_frames(log: Path, recipe: Recipe) -> tuple[list, dict[str, list[bytes]], list[str]]:
    """The frame pieces of a log and every camera's JPEG payloads by ordinal (held in memory)."""
    source = LogSource(str(log), (log,))
    reader = LogReader(source)
    streams = collect_streams(reader, recipe)
    plan = plan_episodes(streams.events, streams.t_first_ns, streams.t_last_ns, default_name=log.stem,
                         default_task=recipe.task)
    opts = IngestOptions(recipe=recipe, video=VideoSettings())
    pieces = []
    for ep in plan.episodes:
        for si in range(len(ep.segments)):
            pieces += resample_segment(ep, si, streams, recipe, opts, [])
    decoders = Decoders(str(log))
    topic_to_cam = {c.topic: c.name for c in streams.cameras}
    jpegs: dict[str, list[bytes]] = {c.name: [] for c in streams.cameras}
    for info, msg in reader.messages():
        name = topic_to_cam.get(info.topic)
        if name is not None:
            jpegs[name].append(image_bytes(decoders.for_channel(info, IMAGE_SCHEMAS)(msg.data))[0])
    names = [n for s in streams.state for n in s.names]
    return pieces, jpegs, names


def convert_with_add_frame(logs: list[Path], out: Path, recipe: Recipe) -> int:
    """lerobot's add_frame path with its defaults; returns the number of frames written."""
    dataset = None
    frames = 0
    for log in logs:
        pieces, jpegs, names = planned_frames(log, recipe)
        if dataset is None:
            h, w = cv2.imdecode(np.frombuffer(next(iter(jpegs.values()))[0], np.uint8), cv2.IMREAD_COLOR).shape[:2]
            features = {
                "observation.state": {"dtype": "float32", "shape": (len(names),), "names": names},
                "action": {"dtype": "float32", "shape": (len(names),), "names": names},
                **{f"observation.images.{c}": {"dtype": "video", "shape": (h, w, 3),
                                               "names": ["height", "width", "channels"]} for c in jpegs},
            }
            dataset = LeRobotDataset.create("bench/add_frame", fps=recipe.fps, features=features, root=out,
                                            use_videos=True)
        for p in pieces:
            for k in range(len(p.t_ns)):
                frame = {"observation.state": p.state[k], "action": p.action[k], "task": p.session.task}
                for cam, ordinals in p.cam_src.items():
                    bgr = cv2.imdecode(np.frombuffer(jpegs[cam][ordinals[k]], np.uint8), cv2.IMREAD_COLOR)
                    frame[f"observation.images.{cam}"] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                dataset.add_frame(frame)
            dataset.save_episode()
            frames += len(p.t_ns)
    assert dataset is not None
    dataset.finalize()
    return frames


def _encode_camera(jpegs: list[bytes], ordinals: np.ndarray, path: Path, fps: int, video: VideoSettings,
                   size: tuple[int, int]) -> None:
    """One camera: OpenCV decodes each needed JPEG (cv2.imdecode, BGR), PyAV encodes it (the frame goes in
    as bgr24 and PyAV converts it to the stream's pix_fmt), nothing else."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream(video.codec, rate=fps, options=video.codec_options())
        stream.height, stream.width = size
        stream.pix_fmt = video.pix_fmt
        stream.time_base = Fraction(1, fps)
        last, frame = -1, None
        for pts, ordinal in enumerate(ordinals):
            if ordinal != last:
                bgr = cv2.imdecode(np.frombuffer(jpegs[ordinal], np.uint8), cv2.IMREAD_COLOR)
                frame = av.VideoFrame.from_ndarray(bgr, format="bgr24")
                last = ordinal
            assert frame is not None
            frame.pts = pts
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def prepare_encode_only(logs: list[Path], recipe: Recipe) -> list[tuple[list[bytes], np.ndarray, tuple[int, int]]]:
    """The JPEG payloads and the frame->ordinal map per camera per log (the ceiling's input, untimed)."""
    jobs = []
    for log in logs:
        pieces, jpegs, _ = planned_frames(log, recipe)
        for cam, payloads in jpegs.items():
            ordinals = np.concatenate([p.cam_src[cam] for p in pieces])
            h, w = cv2.imdecode(np.frombuffer(payloads[0], np.uint8), cv2.IMREAD_COLOR).shape[:2]
            jobs.append((payloads, ordinals, (h, w)))
    return jobs


def encode_only(jobs: list[tuple[list[bytes], np.ndarray, tuple[int, int]]], workdir: Path, fps: int,
                video: VideoSettings) -> int:
    """Decode + encode every camera stream, one camera after the other; returns the frames written."""
    workdir.mkdir(parents=True, exist_ok=True)
    for i, (payloads, ordinals, size) in enumerate(jobs):
        _encode_camera(payloads, ordinals, workdir / f"cam{i}.mp4", fps, video, size)
    return sum(len(j[1]) for j in jobs)


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.ingest.baselines add_frame OUT LOG...``: run the add_frame converter in a process."""
    import sys

    from flowpro_data.recipe import inferred_recipe

    args = sys.argv[1:] if argv is None else argv
    if len(args) < 3 or args[0] != "add_frame":
        print("usage: baselines.py add_frame OUT LOG...", file=sys.stderr)
        return 2
    recipe = inferred_recipe()
    recipe = Recipe(**{**recipe.__dict__, "task": "pick up the cube and place it in the bin"})
    frames = convert_with_add_frame([Path(p) for p in args[2:]], Path(args[1]), recipe)
    print(frames)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
