"""Streaming video encoding with PyAV (no PNG round trip), plus lerobot-compatible image statistics.

lerobot's add_frame path writes every frame as PNG, reads it back and then encodes; here decoded
camera frames go straight from the JPEG decoder into the encoder, one thread per camera, through a
bounded queue so memory does not grow with the log length.
"""

from __future__ import annotations

import contextlib
import io
import os
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from flowpro_data.errors import OutputError
from flowpro_data.ingest.streams import decode_image_bgr
from flowpro_data.recipe import DEFAULT_MAX_IMAGE_PIXELS, VideoSettings

_STOP = object()
os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner to stderr at the default level


@contextlib.contextmanager
def writing(path: Path) -> Iterator[None]:
    """Turn an OSError while writing ``path`` (disk full, permissions) into an OutputError naming path and
    cause: it is about the output, not the log, and stops the whole ingest."""
    try:
        yield
    except OSError as exc:
        raise OutputError(f"cannot write {exc.filename or path}: {os_cause(exc)}") from exc


def os_cause(exc: OSError) -> str:
    """What the system said (``No space left on device``), else the exception's text."""
    return exc.strerror or (os.strerror(exc.errno) if exc.errno else str(exc))


def save_npy(path: Path, array: np.ndarray) -> None:
    """np.save through a Python write, so a full disk reports its errno (numpy's own writer says only
    "N requested and M written")."""
    buf = io.BytesIO()
    np.save(buf, array)
    with writing(path):
        path.write_bytes(buf.getbuffer())


class VideoWriter:
    """An mp4 file being written frame by frame at a fixed fps (pts = frame number)."""

    def __init__(self, path: Path, fps: int, height: int, width: int, settings: VideoSettings,
                 threads: int | None = None) -> None:
        self.path = path
        with writing(path):
            self._container = av.open(str(path), "w")
        self._stream = self._container.add_stream(settings.codec, rate=fps, options=settings.codec_options(threads))
        self._stream.width = width
        self._stream.height = height
        self._stream.pix_fmt = settings.pix_fmt
        self._stream.time_base = Fraction(1, fps)
        self.frames = 0
        self._closed = False

    def write_bgr(self, img_bgr: np.ndarray) -> None:
        frame = av.VideoFrame.from_ndarray(img_bgr, format="bgr24")
        frame.pts = self.frames
        with writing(self.path):
            for packet in self._stream.encode(frame):
                self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        self._closed = True
        with writing(self.path):
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()

    def abandon(self) -> None:
        """Close the file after an error, ignoring further errors (the part is discarded)."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(Exception):  # the first error is the one reported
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
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
    encoder_threads: int | None = None
    """Threads of this camera's AV1 encoder (SVT-AV1 ``lp``; None: one per CPU). Cameras are encoded side by
    side, so each gets its share of the CPUs: SVT-AV1's output does not depend on it, and 3 encoders of one
    thread each on 2 cores spend about 8 % less CPU than 3 encoders that each start a thread per core."""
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
        """Queue frame ``ordinal``; raises the encoder's error as soon as it has one (never blocks on a dead
        encoder)."""
        self._offer((ordinal, data))

    def _offer(self, item: object) -> None:
        while True:
            if self.job.error is not None:
                raise self.job.error
            if not self.is_alive():
                raise RuntimeError(f"the encoder of camera {self.job.name} stopped without an error")
            try:
                self.queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def finish(self) -> None:
        """Stop the encoder once it has written every queued frame; raises its error, if any."""
        with contextlib.suppress(BaseException):  # the encoder failed: its error is raised below
            self._offer(_STOP)
        self.join()
        if self.job.error is not None:
            raise self.job.error

    def run(self) -> None:
        job = self.job
        writer: VideoWriter | None = None
        try:
            writer = VideoWriter(job.path, job.fps, job.height, job.width, job.settings, job.encoder_threads)
            k, n = 0, len(job.frame_src)
            last_img: np.ndarray | None = None
            replaced = 0
            resized: dict[tuple[int, int], int] = {}
            while True:
                item = self.queue.get()
                if item is _STOP:
                    break
                ordinal, data = item  # type: ignore[misc]
                img = decode_image_bgr(data, job.max_pixels)
                if img is None:
                    replaced += 1
                    img = last_img if last_img is not None else np.zeros((job.height, job.width, 3), np.uint8)
                elif img.shape[:2] != (job.height, job.width):
                    size = (int(img.shape[0]), int(img.shape[1]))
                    resized[size] = resized.get(size, 0) + 1
                    img = cv2.resize(img, (job.width, job.height), interpolation=cv2.INTER_AREA)
                last_img = img
                while k < n and job.frame_src[k] == ordinal:
                    writer.write_bgr(img)
                    if k in self._sample_at:
                        rgb_chw = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).transpose(2, 0, 1)
                        self._samples.append(downsample_for_stats(rgb_chw))
                    k += 1
                    if k in self._piece_end:  # an episode is complete: save its samples, then free them
                        name = f"{job.path.stem}.stats-{self._piece_end[k]:05d}.npy"
                        stats_path = job.path.parent / name
                        save_npy(stats_path, np.stack(self._samples))
                        job.stats_files.append(name)
                        self._samples = []
            writer.close()
            job.frames_written = writer.frames
            if replaced:
                job.warnings.append(f"camera {job.name}: {replaced} frame(s) failed to decode and were replaced "
                                    "by the previous frame")
            if resized:
                sizes = ", ".join(f"{c} of {h}x{w}" for (h, w), c in sorted(resized.items()))
                job.warnings.append(f"camera {job.name}: {sum(resized.values())} frame(s) of another size "
                                    f"({sizes}) were resized to the video's {job.height}x{job.width}")
        except BaseException as exc:  # raised in the producer thread by put() or finish()
            if writer is not None:
                writer.abandon()
                writer = None  # PyAV objects must die here: freed later by the cycle collector, they crash
            job.error = _without_tracebacks(exc)


def _without_tracebacks(exc: BaseException) -> BaseException:
    """``exc`` and its causes without their tracebacks, which would keep the encoder's frames (and the PyAV
    container in them) alive in a reference cycle; PyAV segfaults when the cycle collector frees it."""
    seen: set[int] = set()
    link: BaseException | None = exc
    while link is not None and id(link) not in seen:
        seen.add(id(link))
        link.__traceback__ = None
        link = link.__cause__ or link.__context__
    return exc
