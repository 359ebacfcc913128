"""Camera frames of one episode, decoded from the dataset's mp4 with PyAV and re-encoded as JPEG for Rerun.

The ingest writes one mp4 per camera per log with pts = frame number at the dataset fps, and an episode
starts at ``videos/<key>/from_timestamp`` seconds in it (meta/episodes), so frame k of the episode is the
video frame at time from_timestamp + k / fps. Only the requested frames are decoded (seek to the nearest
key frame first; the default GOP is 2), and each is kept as a JPEG: a few kB per frame instead of
H x W x 3 bytes, which bounds the .rrd and the viewer's memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import av
import cv2
import numpy as np

from flowpro_data.errors import DatasetError
from flowpro_data.view.source import EpisodeVideo

JPEG_QUALITY = 90


@dataclass(frozen=True)
class CameraFrames:
    """JPEG frames of one camera: ``frame_index`` (N,) int64 episode frames, ``jpegs`` their encoded images."""

    camera: str
    frame_index: np.ndarray
    jpegs: list[bytes]
    height: int
    width: int


def decode_frames(video: EpisodeVideo, first: int, last: int, fps: int,
                  quality: int = JPEG_QUALITY) -> CameraFrames:
    """Frames ``first``..``last`` (inclusive, episode frame numbers) of ``video`` as JPEG.

    Raises DatasetError when the file cannot be decoded or holds fewer frames than asked for.
    """
    t_first = video.from_timestamp + first / fps
    idx: list[int] = []
    jpegs: list[bytes] = []
    height = width = 0
    try:
        with av.open(str(video.path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            tb = stream.time_base
            if tb is None:
                raise DatasetError(f"{video.path}: the video stream has no time base")
            container.seek(int(t_first / float(tb)), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                k = round((float(frame.pts * tb) - video.from_timestamp) * fps)
                if k < first or (idx and k <= idx[-1]):
                    continue
                if k > last:
                    break
                bgr = frame.to_ndarray(format="bgr24")
                height, width = bgr.shape[:2]
                ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
                if not ok:
                    raise DatasetError(f"{video.path}: frame {k} could not be encoded as JPEG")
                idx.append(k)
                jpegs.append(buf.tobytes())
    except av.error.FFmpegError as exc:
        raise DatasetError(f"{video.path}: cannot decode camera {video.camera}: {exc}") from exc
    expected = last - first + 1
    if len(idx) != expected:
        raise DatasetError(f"{video.path}: camera {video.camera} has {len(idx)} of the {expected} frames "
                           f"{first}..{last} of its episode (from_timestamp {video.from_timestamp} s)")
    return CameraFrames(video.camera, np.asarray(idx, dtype=np.int64), jpegs, height, width)
