"""The optional camera input of the policy: a small CNN, and the frames of training tuples from the videos.

Off by default (the state policy trains on a CPU in minutes). With ``PolicyConfig.camera`` set, the head
also sees one camera, downsampled to ``image_size``: the encoder's features are concatenated with the
normalised state before the observation MLP, so they too are computed once per tuple and shared by the
chosen and the rejected chunk and by every noise draw.

Frames come from the dataset's mp4 files, decoded once per file with PyAV in order (no seeking) and
resized with OpenCV's area filter; each tuple's frame is found through the episode metadata's
``videos/<key>/from_timestamp`` (contract 2 datasets and lerobot's own share that layout).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow as pa
import torch
from torch import Tensor, nn

from flowpro_data.dataset import episode_files, parquet_columns, read_info, read_parquet
from flowpro_data.errors import DatasetError
from flowpro_data.keys import camera_key, video_keys


class ImageEncoder(nn.Module):
    """(B, 3, h, w) uint8 RGB -> (B, features): three strided convolutions and a linear layer (keeps where
    things are in the image, which a global pool would throw away)."""

    def __init__(self, image_size: tuple[int, int], features: int) -> None:
        super().__init__()
        h, w = image_size
        self.conv = nn.Sequential(nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.SiLU(),
                                  nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.SiLU(),
                                  nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.SiLU())
        with torch.no_grad():
            n = int(self.conv(torch.zeros(1, 3, h, w)).numel())
        self.head = nn.Linear(n, features)

    def forward(self, images: Tensor) -> Tensor:
        x = images.float() / 127.5 - 1.0
        return self.head(self.conv(x).flatten(1))


def resize_rgb(frame_rgb: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, h, w) uint8 with the area filter."""
    h, w = image_size
    small = cv2.resize(frame_rgb, (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small.transpose(2, 0, 1))


def _episode_videos(root: Path, key: str) -> pa.Table:
    cols = ["episode_index", f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"]
    tables = []
    for f in episode_files(root):
        names = parquet_columns(f)
        missing = [c for c in cols if c not in names]
        if missing:
            raise DatasetError(f"{root}: the episode metadata {f.name} has no {', '.join(missing)} "
                               f"(is {key} a camera of this dataset?)")
        tables.append(read_parquet(f, cols))
    return pa.concat_tables(tables)


def _decode(path: Path, wanted: Iterable[int], image_size: tuple[int, int]) -> dict[int, np.ndarray]:
    wanted_set = set(wanted)
    last = max(wanted_set)
    out: dict[int, np.ndarray] = {}
    with av.open(str(path)) as container:
        for i, frame in enumerate(container.decode(video=0)):
            if i in wanted_set:
                out[i] = resize_rgb(frame.to_ndarray(format="rgb24"), image_size)
            if i >= last:
                break
    return out


def tuple_images(root: Path, camera: str, episode_index: np.ndarray, frame_index: np.ndarray,
                 image_size: tuple[int, int]) -> Tensor:
    """(N, 3, h, w) uint8 frames of camera ``camera`` at the tuples' (episode, frame) states."""
    key = camera_key(camera)
    info = read_info(root)
    if key not in info["features"]:
        cams = [k.split(".")[-1] for k in video_keys(info["features"])]
        raise DatasetError(f"{root} has no camera {camera!r}; its cameras: {', '.join(cams) or 'none'}")
    fps = int(info["fps"])
    eps = _episode_videos(root, key)
    where = {int(e): (int(c), int(f), float(t)) for e, c, f, t in zip(*(eps[n].to_numpy() for n in eps.column_names),
                                                                     strict=True)}
    per_file: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for i, (ep, fr) in enumerate(zip(episode_index.tolist(), frame_index.tolist(), strict=True)):
        chunk, file, t0 = where[ep]
        per_file.setdefault((chunk, file), []).append((i, round(t0 * fps) + fr))
    h, w = image_size
    images = np.zeros((len(episode_index), 3, h, w), dtype=np.uint8)
    for (chunk, file), items in per_file.items():
        path = root / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
        if not path.exists():
            raise DatasetError(f"{root}: video file {path} is missing")
        frames = _decode(path, (j for _, j in items), image_size)
        for i, j in items:
            if j not in frames:
                raise DatasetError(f"{path} has no frame {j} (the episode metadata points past its end)")
            images[i] = frames[j]
    return torch.from_numpy(images)
