"""Compressed video in logs (foxglove CompressedVideo: one H.264 or H.265 frame per message): formats,
keyframes, decoding. How such a camera becomes the dataset's video is in :mod:`.video_remux`.
"""

from __future__ import annotations

from collections.abc import Callable

import av
import numpy as np

VIDEO_SCHEMAS = ("foxglove.CompressedVideo", "foxglove_msgs/msg/CompressedVideo")
"""Message types of video packets: the JSON schema name and the ROS 2 / ROS 1 message type."""


def _h264_key(nal: int) -> bool:
    return nal & 0x1F == 5  # IDR slice


def _h265_key(nal: int) -> bool:
    return 16 <= (nal >> 1) & 0x3F <= 23  # IRAP (BLA, IDR, CRA and reserved IRAP types)


VIDEO_FORMATS: dict[str, tuple[str, str, Callable[[int], bool]]] = {
    "h264": ("h264", "h264", _h264_key),
    "h265": ("hevc", "hevc", _h265_key),
}
"""foxglove ``format`` -> (FFmpeg decoder, the recipe's video codec that remuxes it, keyframe test on the
first byte of a NAL unit)."""


def nal_first_bytes(data: bytes) -> list[int]:
    """The first byte of every NAL unit of an Annex B packet (after each 00 00 01 start code)."""
    out, i = [], data.find(b"\x00\x00\x01")
    while i >= 0 and i + 3 < len(data):
        out.append(data[i + 3])
        i = data.find(b"\x00\x00\x01", i + 3)
    return out


def is_keyframe(data: bytes, fmt: str) -> bool:
    """Whether an Annex B packet of ``fmt`` holds a keyframe (H.264 IDR, H.265 IRAP)."""
    test = VIDEO_FORMATS[fmt][2]
    return any(test(b) for b in nal_first_bytes(data))


class PacketDecoder:
    """Decodes one camera's packets in log order; each frame comes back with its message ordinal."""

    def __init__(self, fmt: str) -> None:
        self._ctx = av.CodecContext.create(VIDEO_FORMATS[fmt][0], "r")
        self.errors = 0

    def decode(self, ordinal: int, data: bytes) -> list[tuple[int, np.ndarray]]:
        """Feed one message's packet; the frames that became ready, as (ordinal, BGR (H, W, 3) uint8)."""
        packet = av.Packet(data)
        packet.pts = ordinal
        return self._frames(packet)

    def flush(self) -> list[tuple[int, np.ndarray]]:
        return self._frames(None)

    def _frames(self, packet: av.Packet | None) -> list[tuple[int, np.ndarray]]:
        try:
            frames = self._ctx.decode(packet)
        except av.error.FFmpegError:
            self.errors += 1
            return []
        return [(int(f.pts if f.pts is not None else -1), f.to_ndarray(format="bgr24")) for f in frames]
