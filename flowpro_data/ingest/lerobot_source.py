"""Open a LeRobot v3.0 dataset that holds takeover interventions, and check it before anything is written.

Only the files' own bytes are read (info.json, the episodes and data parquet tables, file sizes of the
videos); no video is decoded and nothing in the source is ever opened for writing. Every problem is a
DatasetError that names the file, what was expected and what was found.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from flowpro_data.errors import DatasetError
from flowpro_data.keys import CHUNK_FILE_GLOB, EPISODES_DIR, INFO_PATH, INTERVENTION_INDEX, PHASE, video_keys

INTERVENTION_COLUMNS: dict[str, str] = {
    "intervention": "dagger",
    "complementary_info.is_intervention": "hil_serl",
}
"""Frame columns that mark operator frames -> the ``kind`` recorded in meta/interventions.parquet."""

SUPPORTED_VERSION = "v3.0"
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
"""lerobot's own per-frame columns; the import renumbers them."""
EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index")
STATS_REUSED_DTYPES = ("video", "image")
"""Features whose per-episode stats are taken over from the source episode (computing them needs decoding)."""


@dataclass(frozen=True)
class VideoSpan:
    """Where one episode's frames of one camera lie in the source's mp4 files."""

    chunk_index: int
    file_index: int
    from_timestamp_s: float
    to_timestamp_s: float


@dataclass(frozen=True)
class SourceEpisode:
    """One row of the source's meta/episodes tables (what the import needs of it)."""

    index: int
    length: int
    data_file: tuple[int, int]
    videos: dict[str, VideoSpan]
    reused_stats: dict[str, dict[str, np.ndarray]]
    """Per-episode stats of the video and image features (lerobot's layout, count included)."""


@dataclass(frozen=True)
class LerobotSource:
    """A checked source dataset."""

    root: Path
    info: dict[str, Any]
    column: str
    """The intervention column that was found."""
    kind: str
    """``dagger`` or ``hil_serl`` (INTERVENTION_COLUMNS)."""
    tasks: tuple[str, ...]
    """Task strings in task_index order."""
    episodes: tuple[SourceEpisode, ...]

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        return self.info["features"]

    @property
    def video_keys(self) -> list[str]:
        return video_keys(self.features)

    def data_path(self, chunk_file: tuple[int, int]) -> Path:
        return self.root / self.info["data_path"].format(chunk_index=chunk_file[0], file_index=chunk_file[1])

    def video_path(self, key: str, span: VideoSpan) -> Path:
        return self.root / self.info["video_path"].format(video_key=key, chunk_index=span.chunk_index,
                                                          file_index=span.file_index)


def open_source(root: Path) -> LerobotSource:
    """Read and check the source's metadata; every referenced data and video file must exist."""
    info_path = root / INFO_PATH
    if not root.is_dir():
        raise DatasetError(f"source dataset {root} does not exist or is not a directory")
    if not info_path.exists():
        raise DatasetError(f"{root} is not a LeRobot dataset: {info_path} is missing")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{info_path} is not valid JSON: {exc}") from exc
    version = info.get("codebase_version")
    if version != SUPPORTED_VERSION:
        raise DatasetError(
            f"{info_path}: codebase_version is {version!r}, expected {SUPPORTED_VERSION!r} (lerobot 0.4-0.6). "
            "Convert it with lerobot's converter first, into a copy if you want to keep the original: "
            f"python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id=<repo_id> --root={root} "
            "--push-to-hub=false (for v2.1; older versions convert to v2.1 with an older lerobot first)")
    features = info.get("features", {})
    for key in (PHASE, INTERVENTION_INDEX):
        if key in features:
            raise DatasetError(f"{info_path}: the frames already have {key}: this dataset was written by "
                               "flowpro-ingest and has contract 2 labels; use it as it is")
    column = _intervention_column(features, info_path)
    tasks = _read_tasks(root)
    episodes = _read_episodes(root, info)
    _check_files(root, info, episodes)
    return LerobotSource(root=root, info=info, column=column, kind=INTERVENTION_COLUMNS[column], tasks=tasks,
                         episodes=episodes)


def operator_mask(values: pa.ChunkedArray | pa.Array, where: str) -> np.ndarray:
    """The intervention column as (n,) bool: bool as is, numbers != 0 (HIL-SERL stores 0.0 / 1.0)."""
    arr = values.combine_chunks() if isinstance(values, pa.ChunkedArray) else values
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type):
        arr = arr.flatten()
    if not (pa.types.is_boolean(arr.type) or pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type)):
        raise DatasetError(f"{where}: the intervention column has type {arr.type}, expected bool or a number")
    if arr.null_count:
        raise DatasetError(f"{where}: the intervention column has {arr.null_count} null value(s)")
    out = np.asarray(arr.to_numpy(zero_copy_only=False))
    return out.astype(bool) if out.dtype == bool else out != 0


def content_sha256(root: Path) -> str:
    """A hash of the source's metadata and frame tables, with its videos by relative path and size.

    The videos are not read (hashing gigabytes of mp4 would take longer than the whole import); they
    are linked into the output unchanged, so their names and sizes identify them well enough.
    """
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root).as_posix()
        if rel.startswith(("meta/", "data/")):
            h.update(f"{rel}\0".encode())
            h.update(path.read_bytes())
        elif rel.startswith("videos/"):
            h.update(f"{rel}\0{path.stat().st_size}\0".encode())
    return h.hexdigest()


def _intervention_column(features: dict[str, Any], info_path: Path) -> str:
    found = [c for c in INTERVENTION_COLUMNS if c in features]
    if not found:
        raise DatasetError(
            f"{info_path}: no intervention column: expected one of {', '.join(INTERVENTION_COLUMNS)} "
            f"(lerobot's DAgger rollout and HIL-SERL write them); the frames have {', '.join(sorted(features))}")
    if len(found) > 1:
        raise DatasetError(f"{info_path}: the frames have both {found[0]} and {found[1]}; expected one "
                           "intervention column")
    spec = features[found[0]]
    if tuple(spec.get("shape") or (1,)) not in ((1,), ()) or spec.get("dtype") not in (
            "bool", "float32", "float64", "int64", "int32", "int8", "uint8"):
        raise DatasetError(f"{info_path}: {found[0]} has dtype {spec.get('dtype')} shape {spec.get('shape')}, "
                           "expected one bool or number per frame")
    return found[0]


def _read_tasks(root: Path) -> tuple[str, ...]:
    path = root / "meta" / "tasks.parquet"
    if not path.exists():
        raise DatasetError(f"{root} is not a complete LeRobot dataset: {path} is missing")
    frame = pq.read_table(path).to_pandas()
    if "task_index" not in frame.columns:
        raise DatasetError(f"{path}: expected a task_index column, found {', '.join(map(str, frame.columns))}")
    ordered = frame.sort_values("task_index")
    if ordered["task_index"].tolist() != list(range(len(ordered))):
        raise DatasetError(f"{path}: task_index should run 0..{len(ordered) - 1}, found "
                           f"{ordered['task_index'].tolist()}")
    return tuple(str(t) for t in ordered.index)


def _read_episodes(root: Path, info: dict[str, Any]) -> tuple[SourceEpisode, ...]:
    files = sorted((root / EPISODES_DIR).glob(CHUNK_FILE_GLOB + ".parquet"))
    if not files:
        raise DatasetError(f"{root} is not a complete LeRobot dataset: no {EPISODES_DIR}/{CHUNK_FILE_GLOB}.parquet")
    features = info["features"]
    video_features = video_keys(features)
    stats_keys = [k for k, f in features.items() if f["dtype"] in STATS_REUSED_DTYPES]
    wanted = list(EPISODE_COLUMNS)
    for key in video_features:
        wanted += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
    rows: list[dict[str, Any]] = []
    for path in files:
        names = pq.read_schema(path).names
        missing = [c for c in wanted if c not in names]
        if missing:
            raise DatasetError(f"{path}: episode metadata lacks {', '.join(missing)}")
        stats_cols = [c for c in names if any(c.startswith(f"stats/{k}/") for k in stats_keys)]
        rows += pq.read_table(path, columns=wanted + stats_cols).to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    indices = [r["episode_index"] for r in rows]
    if indices != list(range(len(rows))):
        raise DatasetError(f"{root}/meta/episodes: episode_index should run 0..{len(rows) - 1}, found {indices[:10]}"
                           + (" ..." if len(indices) > 10 else ""))
    if len(rows) != info.get("total_episodes"):
        raise DatasetError(f"{root / INFO_PATH}: total_episodes is {info.get('total_episodes')} but "
                           f"meta/episodes lists {len(rows)} episodes")
    return tuple(_episode(r, video_features, stats_keys) for r in rows)


def _episode(row: dict[str, Any], video_features: list[str], stats_keys: list[str]) -> SourceEpisode:
    videos = {k: VideoSpan(int(row[f"videos/{k}/chunk_index"]), int(row[f"videos/{k}/file_index"]),
                           float(row[f"videos/{k}/from_timestamp"]), float(row[f"videos/{k}/to_timestamp"]))
              for k in video_features}
    stats: dict[str, dict[str, np.ndarray]] = {}
    for key in stats_keys:
        prefix = f"stats/{key}/"
        entries = {c[len(prefix):]: np.asarray(v) for c, v in row.items() if c.startswith(prefix) and v is not None}
        if entries:
            stats[key] = entries
    return SourceEpisode(index=int(row["episode_index"]), length=int(row["length"]),
                         data_file=(int(row["data/chunk_index"]), int(row["data/file_index"])), videos=videos,
                         reused_stats=stats)


def _check_files(root: Path, info: dict[str, Any], episodes: tuple[SourceEpisode, ...]) -> None:
    missing: dict[str, list[int]] = {}
    for ep in episodes:
        data = root / info["data_path"].format(chunk_index=ep.data_file[0], file_index=ep.data_file[1])
        if not data.exists():
            missing.setdefault(str(data), []).append(ep.index)
        for key, span in ep.videos.items():
            video = root / info["video_path"].format(video_key=key, chunk_index=span.chunk_index,
                                                     file_index=span.file_index)
            if not video.exists():
                missing.setdefault(str(video), []).append(ep.index)
    if missing:
        listed = [f"{p} (episodes {_ranges(eps)})" for p, eps in sorted(missing.items())]
        more = f" and {len(listed) - 5} more" if len(listed) > 5 else ""
        raise DatasetError(f"{root} is incomplete: {len(listed)} file(s) that meta/episodes references are "
                           f"missing: {'; '.join(listed[:5])}{more}. Restore them (e.g. download the dataset "
                           "again) before importing")


def _ranges(indices: list[int]) -> str:
    """'0-3, 7' for [0, 1, 2, 3, 7]."""
    parts, start = [], indices[0]
    for prev, cur in zip(indices, [*indices[1:], None], strict=True):
        if cur is None or cur != prev + 1:
            parts.append(f"{start}" if start == prev else f"{start}-{prev}")
            start = cur if cur is not None else start
    return ", ".join(parts)
