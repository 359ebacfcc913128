"""A synthetic DAgger rollout dataset of any length (bench only): LeRobot v3.0, 3 cameras, built cheaply.

What is real and what is not (the import only reads metadata and frame tables, and links the videos):
- frames: 12 joints (the sim recipe's names), smooth joint motion, lerobot's DAgger column
  ``intervention`` with 3 takeovers of 3-5 s per 60-s episode; written as lerobot lays them out, with
  episode metadata and stats through lerobot's own LeRobotDatasetMetadata.save_episode;
- videos: real AV1 mp4 files (lerobot's default settings: libsvtav1, CRF 30, preset 12, GOP 2) at 480x640,
  one per 20 episodes per camera as lerobot's 200 MB file rotation would give; each is one 5-s clip of a
  moving texture, encoded once per camera and joined to itself with lerobot's concatenate_video_files
  (stream copy), so an hour of video costs seconds to make. Every frame decodes; only the content repeats.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.compute_stats import compute_episode_stats, get_feature_stats
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.feature_utils import get_hf_features_from_features
from lerobot.datasets.io_utils import write_info
from lerobot.datasets.video_utils import concatenate_video_files

from flowpro_data.recipe import load_recipe

FPS = 30
EPISODE_S = 60
EPISODES_PER_VIDEO_FILE = 20
CLIP_FRAMES = 150
HEIGHT, WIDTH = 480, 640
CAMERAS = ("top", "left_wrist", "right_wrist")
TASK = "pick up the cube and place it in the bin"


def build(root: Path, minutes: float, seed: int = 0) -> dict[str, Any]:
    """Write the dataset under ``root`` (must not exist); returns its sizes."""
    names = list(load_recipe("sim_bimanual").joint_names or ())
    features: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (12,), "names": names},
        "action": {"dtype": "float32", "shape": (12,), "names": names},
        **{f"observation.images.{c}": {"dtype": "video", "shape": (HEIGHT, WIDTH, 3),
                                       "names": ["height", "width", "channels"]} for c in CAMERAS},
        "intervention": {"dtype": "bool", "shape": (1,), "names": None},
    }
    meta = LeRobotDatasetMetadata.create("bench/rollout_synthetic", FPS, features, robot_type="so101_bimanual",
                                         root=root, use_videos=True)
    meta.save_episode_tasks([TASK])
    rng = np.random.default_rng(seed)
    n_episodes = max(1, round(minutes * 60 / EPISODE_S))
    length = EPISODE_S * FPS
    clips = {c: _encode_clip(root / f"clip-{c}.mp4", seed=i) for i, c in enumerate(CAMERAS)}
    image_stats = {c: _image_stats(root / f"clip-{c}.mp4") for c in CAMERAS}
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("state", "action", "intervention")}
    for e in range(n_episodes):
        t_s = (e * length + np.arange(length)) / FPS
        q = 0.15 * np.sin(2 * np.pi * t_s[:, None] / 4.0 + np.arange(12) * 0.7)
        q += np.array([0.0, -1.0, 0.6, 1.5, 0.0, 0.5] * 2)
        operator = np.zeros(length, dtype=bool)
        for k in range(3):
            a = int(rng.integers(k * length // 3 + 2 * FPS, (k + 1) * length // 3 - 6 * FPS))
            operator[a:a + int(rng.integers(3 * FPS, 5 * FPS))] = True
        columns["state"].append(q.astype(np.float32))
        columns["action"].append(np.vstack([q[2:], q[-1:], q[-1:]]).astype(np.float32))
        columns["intervention"].append(operator)
        frame = np.arange(length)
        ep_data = {"observation.state": columns["state"][-1], "action": columns["action"][-1],
                   "intervention": operator, "timestamp": (frame / FPS).astype(np.float32), "frame_index": frame,
                   "episode_index": np.full(length, e), "index": e * length + frame, "task_index": np.zeros(length)}
        stats = compute_episode_stats(ep_data, {k: meta.features[k] for k in ep_data}) | {
            f"observation.images.{c}": image_stats[c] for c in CAMERAS}
        file_index, in_file = divmod(e, EPISODES_PER_VIDEO_FILE)
        metadata: dict[str, Any] = {"data/chunk_index": 0, "data/file_index": 0,
                                    "dataset_from_index": e * length, "dataset_to_index": (e + 1) * length}
        for c in CAMERAS:
            key = f"observation.images.{c}"
            metadata |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": file_index,
                         f"videos/{key}/from_timestamp": in_file * EPISODE_S,
                         f"videos/{key}/to_timestamp": (in_file + 1) * EPISODE_S}
        meta.save_episode(e, length, [TASK], stats, metadata)
    meta.finalize()
    _write_frames(root, meta, columns, length)
    n_files = -(-n_episodes // EPISODES_PER_VIDEO_FILE)
    for c in CAMERAS:
        key = f"observation.images.{c}"
        for f in range(n_files):
            episodes_in_file = min(EPISODES_PER_VIDEO_FILE, n_episodes - f * EPISODES_PER_VIDEO_FILE)
            dst = root / meta.video_path.format(video_key=key, chunk_index=0, file_index=f)
            dst.parent.mkdir(parents=True, exist_ok=True)
            _repeat_clip(clips[c], dst, episodes_in_file * length)
        clips[c].unlink()
        meta.update_video_info(key)
    write_info(meta.info, root)
    video_bytes = sum(p.stat().st_size for p in (root / "videos").rglob("*.mp4"))
    return {"episodes": n_episodes, "frames": n_episodes * length, "cameras": len(CAMERAS),
            "resolution": f"{HEIGHT}x{WIDTH}", "video_files": n_files * len(CAMERAS),
            "video_gb": round(video_bytes / 1e9, 2), "takeovers": 3 * n_episodes}


def _write_frames(root: Path, meta: LeRobotDatasetMetadata, columns: dict[str, list[np.ndarray]], length: int
                  ) -> None:
    state, action = np.concatenate(columns["state"]), np.concatenate(columns["action"])
    n = len(state)
    frame = np.tile(np.arange(length), n // length)
    values = {"observation.state": state, "action": action, "intervention": np.concatenate(columns["intervention"]),
              "timestamp": (frame / FPS).astype(np.float32), "frame_index": frame,
              "episode_index": np.repeat(np.arange(n // length), length), "index": np.arange(n),
              "task_index": np.zeros(n, dtype=np.int64)}
    schema = get_hf_features_from_features(meta.features).arrow_schema
    arrays = []
    for field in schema:
        v = values[field.name]
        arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1]).cast(field.type)
                      if v.ndim == 2 else pa.array(v).cast(field.type))
    path = root / meta.data_path.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_arrays(arrays, schema=schema), path, compression="snappy")


def clip_frames(seed: int) -> list[np.ndarray]:
    """CLIP_FRAMES RGB frames of a smooth random texture sliding across the view."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (HEIGHT // 16 + 2, WIDTH // 16 + 2, 3)).astype(np.float32)
    texture = cv2.resize(base, (WIDTH * 2, HEIGHT * 2), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)
    return [np.ascontiguousarray(texture[(3 * i) % HEIGHT:(3 * i) % HEIGHT + HEIGHT,
                                         (5 * i) % WIDTH:(5 * i) % WIDTH + WIDTH]) for i in range(CLIP_FRAMES)]


def _encode_clip(path: Path, seed: int) -> Path:
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libsvtav1", rate=FPS, options={"g": "2", "crf": "30", "preset": "12"})
        stream.height, stream.width, stream.pix_fmt = HEIGHT, WIDTH, "yuv420p"
        stream.time_base = Fraction(1, FPS)
        for i, rgb in enumerate(clip_frames(seed)):
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuv420p")
            frame.pts = i
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _repeat_clip(clip: Path, dst: Path, frames: int) -> None:
    """An mp4 of ``frames`` frames: the clip over and over, joined by lerobot's own stream-copy concatenation."""
    if frames % CLIP_FRAMES:
        raise ValueError(f"{frames} frames is not a whole number of {CLIP_FRAMES}-frame clips")
    concatenate_video_files([clip] * (frames // CLIP_FRAMES), dst)


def _image_stats(clip: Path) -> dict[str, np.ndarray]:
    """lerobot-style per-channel stats of the clip's frames, in [0, 1], shaped (3, 1, 1)."""
    with av.open(str(clip)) as src:
        frames = np.stack([f.to_ndarray(format="rgb24") for f in src.decode(video=0)][::10])
    stats = get_feature_stats(frames.transpose(0, 3, 1, 2), axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in stats.items()}
