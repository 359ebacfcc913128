"""Streaming video encoding with PyAV (no PNG round trip), plus lerobot-compatible image statistics.

lerobot's add_frame path writes every frame as PNG, reads it back and then encodes; here decoded
camera frames go straight from the JPEG decoder into the encoder, one thread per camera, through a
bounded queue so memory does not grow with the log length.
"""

from __future__ import annotations

import os
import queue
import threading
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from flowpro_data.ingest.streams import decode_image_bgr
from flowpro_data.recipe import VideoSettings

_STOP = object()
os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner to stderr at the default level


class VideoWriter:
    """An mp4 file being written frame by frame at a fixed fps (pts = frame number)."""

    def __init__(self, path: Path, fps: int, height: int, width: int, settings: VideoSettings) -> None:
        self.path = path
        self._container = av.open(str(path), "w")
        self._stream = self._container.add_stream(settings.codec, rate=fps, options=settings.codec_options())
        self._stream.width = width
        self._stream.height = height
        self._stream.pix_fmt = settings.pix_fmt
        self._stream.time_base = Fraction(1, fps)
        self.frames = 0

    def write_bgr(self, img_bgr: np.ndarray) -> None:
        frame = av.VideoFrame.from_ndarray(img_bgr, format="bgr24")
        frame.pts = self.frames
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()


def stats_sample_indices(n_frames: int) -> np.ndarray:
    """Which frames of an episode feed its image stats: evenly spaced, about n^0.75 of them (>= 100, as
    many as lerobot samples), so stats cost little even for long episodes."""
    num = min(n_frames, max(100, min(int(n_frames**0.75), 10_000)))
    return np.unique(np.round(np.linspace(0, n_frames - 1, num)).astype(np.int64))


def downsample_for_stats(img_chw: np.ndarray, target_side: int = 150) -> np.ndarray:
    """Stride-subsample a (C, H, W) frame so its longer side is about target_side (stats need no detail)."""
    step = max(1, max(img_chw.shape[1:]) // target_side) if max(img_chw.shape[1:]) >= 2 * target_side else 1
    return np.ascontiguousarray(img_chw[:, ::step, ::step])


@dataclass
class CameraJob:
    """What one camera's encoder must produce.

    ``frame_src[k]`` is the camera-message ordinal shown at video frame k (non-decreasing);
    ``piece_bounds`` are the [start, stop) video-frame ranges of the episodes, for the image stats.
    """

    name: str
    path: Path
    fps: int
    height: int
    width: int
    settings: VideoSettings
    frame_src: np.ndarray
    piece_bounds: list[tuple[int, int]]
    warnings: list[str] = field(default_factory=list)
    stats_files: list[str] = field(default_factory=list)
    frames_written: int = 0
    error: BaseException | None = None


class CameraEncoder(threading.Thread):
    """Decodes the needed JPEG frames of one camera and encodes them, in a background thread."""

    def __init__(self, job: CameraJob, queue_size: int = 16) -> None:
        super().__init__(name=f"encode-{job.name}", daemon=True)
        self.job = job
        self.queue: queue.Queue[object] = queue.Queue(maxsize=queue_size)
        self.needed = np.zeros(int(job.frame_src.max()) + 1 if len(job.frame_src) else 0, dtype=bool)
        self.needed[job.frame_src] = True
        # ~100 frames per episode feed its image stats; they are taken as they pass and saved per episode
        self._sample_at = {a + int(k) for a, b in job.piece_bounds for k in stats_sample_indices(b - a)}
        self._piece_end = {b: p for p, (_, b) in enumerate(job.piece_bounds)}
        self._samples: list[np.ndarray] = []

    def wants(self, ordinal: int) -> bool:
        return ordinal < len(self.needed) and bool(self.needed[ordinal])

    def put(self, ordinal: int, data: bytes) -> None:
        if self.job.error is not None:
            raise self.job.error
        self.queue.put((ordinal, data))

    def finish(self) -> None:
        self.queue.put(_STOP)
        self.join()
        if self.job.error is not None:
            raise self.job.error

    def run(self) -> None:
        job = self.job
        try:
            writer = VideoWriter(job.path, job.fps, job.height, job.width, job.settings)
            k, n = 0, len(job.frame_src)
            last_img: np.ndarray | None = None
            replaced = 0
            while True:
                item = self.queue.get()
                if item is _STOP:
                    break
                ordinal, data = item  # type: ignore[misc]
                img = decode_image_bgr(data)
                if img is None or img.shape[:2] != (job.height, job.width):
                    replaced += 1
                    img = last_img if last_img is not None else np.zeros((job.height, job.width, 3), np.uint8)
                last_img = img
                while k < n and job.frame_src[k] == ordinal:
                    writer.write_bgr(img)
                    if k in self._sample_at:
                        rgb_chw = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).transpose(2, 0, 1)
                        self._samples.append(downsample_for_stats(rgb_chw))
                    k += 1
                    if k in self._piece_end:  # an episode is complete: save its samples, then free them
                        name = f"{job.path.stem}.stats-{self._piece_end[k]:05d}.npy"
                        np.save(job.path.parent / name, np.stack(self._samples))
                        job.stats_files.append(name)
                        self._samples = []
            writer.close()
            job.frames_written = writer.frames
            if replaced:
                job.warnings.append(f"camera {job.name}: {replaced} frame(s) failed to decode and were replaced "
                                    "by the previous frame")
        except BaseException as exc:  # re-raised in the producer thread
            job.error = exc
            while self.queue.get() is not _STOP:  # keep draining so the producer never blocks
                pass
