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
from lerobot.datasets.compute_stats import auto_downsample_height_width, get_feature_stats, sample_indices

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


def image_stats(samples_rgb_chw: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of sampled frames in [0, 1], shaped (3, 1, 1) exactly as lerobot stores them."""
    stats = get_feature_stats(samples_rgb_chw, axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in stats.items()}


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
    stats: list[dict[str, np.ndarray]] = field(default_factory=list)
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
        # lerobot samples ~100 frames per episode for image stats; we take the same frames as they pass
        self._sample_at = {a + k for a, b in job.piece_bounds for k in sample_indices(b - a)}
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
                        self._samples.append(auto_downsample_height_width(rgb_chw).copy())
                    k += 1
                    if k in self._piece_end:  # an episode is complete: its stats, then free the samples
                        job.stats.append(image_stats(np.stack(self._samples)))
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
