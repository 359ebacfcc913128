"""A compressed-video camera becomes the dataset's video: remuxed where it can be, else decoded and encoded.

Foxglove-based stacks log video packets instead of JPEGs (Annex B NAL units, a keyframe carries its
parameter sets, no B-frames: see the foxglove CompressedVideo schema). Decoding and re-encoding them
costs the most time of an ingest and loses quality a second time, so where the dataset's codec is the
log's codec and the packets map one to one onto the frame grid, the packets are *remuxed*: copied into
the dataset's mp4 with presentation times put on the grid (frame k at k / fps), never re-encoded.
That needs, for every episode piece, consecutive messages (the camera runs at the dataset's fps with no
message dropped or repeated on the grid) and a keyframe as the first frame (so each episode decodes on
its own). Otherwise the packets are decoded in order and the frames encoded as for any camera, and the
report says why. The remuxed stream keeps the log's GOP, so random access in training may be slower than
with lerobot's default GOP of 2; set ``[video] remux = false`` in the recipe to re-encode always.
"""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np

from flowpro_data.ingest.compressed_video import VIDEO_FORMATS, PacketDecoder
from flowpro_data.ingest.video import (
    CameraEncoder,
    CameraJob,
    downsample_for_stats,
    save_npy,
    stats_sample_indices,
    writing,
)
from flowpro_data.recipe import VideoSettings


def remux_refusal(job: CameraJob, fmt: str, keyframes: np.ndarray, video: VideoSettings) -> str | None:
    """Why the camera's packets cannot be remuxed into the dataset's video (None when they can)."""
    if not video.remux:
        return "the recipe sets [video] remux = false"
    if VIDEO_FORMATS[fmt][1] != video.codec:
        return f"the log's video is {fmt} and the dataset's codec is {video.codec}"
    if len(job.frame_src) > 1 and not np.all(np.diff(job.frame_src) > 0):
        return "two dataset frames show the same message (episode pieces overlap in time)"
    key = set(int(k) for k in keyframes)
    for p, (a, b) in enumerate(job.piece_bounds):
        src = job.frame_src[a:b]
        if len(src) and int(src[0]) not in key:
            return (f"episode piece {p} starts on message {int(src[0])}, which is not a keyframe "
                    "(the log's GOP is longer than its episodes' alignment)")
        if len(src) > 1 and not np.all(np.diff(src) == 1):
            return (f"episode piece {p} does not take every message once (the camera's rate differs from the "
                    f"dataset's {job.fps} fps, or frames are missing)")
    return None


class RemuxCamera:
    """Copies the needed packets of one camera into its mp4 (the CameraEncoder interface: start, wants,
    put, finish, job). Packets are spooled to an Annex B file first, then muxed with pts = frame number,
    and the frames the image statistics sample are decoded from the result."""

    def __init__(self, job: CameraJob, fmt: str) -> None:
        self.job = job
        self.fmt = fmt
        self._spool = job.path.with_suffix(f".{fmt}")
        self._needed = set(int(o) for o in job.frame_src)
        with writing(self._spool):
            self._file = open(self._spool, "wb")  # noqa: SIM115 (closed in finish())

    def start(self) -> None:
        """Nothing runs in the background: copying packets costs next to nothing."""

    def wants(self, ordinal: int) -> bool:
        return ordinal in self._needed

    def put(self, ordinal: int, data: bytes | np.ndarray) -> None:
        with writing(self._spool):
            self._file.write(bytes(data))

    def finish(self) -> None:
        with writing(self._spool):
            self._file.close()
        job = self.job
        rate = Fraction(job.fps)
        with writing(job.path), av.open(str(self._spool), format=VIDEO_FORMATS[self.fmt][0]) as src, \
                av.open(str(job.path), "w") as dst:
            in_stream = src.streams.video[0]
            out_stream = dst.add_stream_from_template(in_stream)
            out_stream.time_base = 1 / rate
            k = 0
            for packet in src.demux(in_stream):
                if packet.size == 0:
                    continue
                packet.pts = packet.dts = k
                packet.duration = 1
                packet.time_base = 1 / rate
                packet.stream = out_stream
                dst.mux(packet)
                k += 1
        self._spool.unlink(missing_ok=True)
        job.frames_written = k
        self._save_stats()

    def _save_stats(self) -> None:
        """The image-statistics samples of each episode piece, decoded from the remuxed file."""
        job = self.job
        sample_at = {a + int(i) for a, b in job.piece_bounds for i in stats_sample_indices(b - a)}
        piece_end = {b: p for p, (_, b) in enumerate(job.piece_bounds)}
        samples: list[np.ndarray] = []
        with av.open(str(job.path)) as container:
            for k, frame in enumerate(container.decode(video=0)):
                if k in sample_at:
                    samples.append(downsample_for_stats(frame.to_ndarray(format="rgb24").transpose(2, 0, 1)))
                if k + 1 in piece_end:
                    name = f"{job.path.stem}.stats-{piece_end[k + 1]:05d}.npy"
                    save_npy(job.path.parent / name, np.stack(samples))
                    job.stats_files.append(name)
                    samples = []


class DecodeCamera:
    """Decodes every packet of one camera in order and hands the needed frames to a CameraEncoder."""

    def __init__(self, job: CameraJob, fmt: str, first_keyframe: int) -> None:
        self.job = job
        self._encoder = CameraEncoder(job)
        self._decoder = PacketDecoder(fmt)
        self._first = first_keyframe
        self._last = int(job.frame_src.max()) if len(job.frame_src) else -1
        self._due = np.unique(job.frame_src)  # the ordinals the encoder waits for, in order
        self._next = 0

    def start(self) -> None:
        self._encoder.start()

    def wants(self, ordinal: int) -> bool:
        return self._first <= ordinal <= self._last  # every packet: the frames depend on each other

    def put(self, ordinal: int, data: bytes | np.ndarray) -> None:
        """Decode one packet; an empty one (a message without data, or one that did not decode) is left out:
        FFmpeg takes an empty packet for the end of the stream and would decode nothing after it. Its frame,
        if needed, goes on as a failed one (see _forward)."""
        if len(data) == 0:
            return
        self._forward(self._decoder.decode(ordinal, bytes(data)))

    def finish(self) -> None:
        try:
            self._forward(self._decoder.flush())
            self._forward([(self._last + 1, np.zeros((0, 0, 3), np.uint8))])  # whatever never decoded
        finally:
            self._encoder.finish()
        if self._decoder.errors:
            self.job.warnings.append(f"camera {self.job.name}: {self._decoder.errors} video packet(s) failed to "
                                     "decode")

    def _forward(self, frames: list[tuple[int, np.ndarray]]) -> None:
        """Hand decoded frames on; a needed frame that did not decode goes on as an empty image, which the
        encoder replaces by the previous frame (and counts), so the video keeps its length."""
        for ordinal, img in frames:
            while self._next < len(self._due) and self._due[self._next] <= ordinal:
                due = int(self._due[self._next])
                self._encoder.put(due, img if due == ordinal else np.zeros((0, 0, 3), np.uint8))
                self._next += 1


def video_camera(job: CameraJob, fmt: str, keyframes: np.ndarray, video: VideoSettings
                 ) -> RemuxCamera | DecodeCamera:
    """Remux when possible, else decode and encode; a refusal that the recipe did not ask for is a warning."""
    why = remux_refusal(job, fmt, keyframes, video)
    if why is None:
        return RemuxCamera(job, fmt)
    if video.remux and VIDEO_FORMATS[fmt][1] == video.codec:
        job.warnings.append(f"camera {job.name}: {fmt} packets re-encoded, not remuxed: {why}")
    return DecodeCamera(job, fmt, int(keyframes[0]) if len(keyframes) else 0)

