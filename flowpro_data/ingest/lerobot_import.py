"""Write the contract-2 dataset of a checked LeRobot source (lerobot_source.py) into an empty directory.

Per source data file, in order: its frames are read once, every source episode is split at its
takeovers (takeovers.py) and written to the same data/chunk-XXX/file-XXX.parquet with new
episode_index, frame_index, timestamp and index columns plus intervention.phase and intervention.index;
every other column is carried over as it is. Episode metadata is written the way lerobot's own
dataset_tools (lerobot-edit-dataset) writes it: each episode row through LeRobotDatasetMetadata's
buffered parquet writer, then info.json totals and the aggregated stats.json once at the end
(save_episode would rewrite both after every episode, which is most of the cost for hundreds of
episodes). The rows hold:

- videos/<key>/chunk_index, file_index: the source episode's; the mp4 files are hard-linked (or copied)
  to the same relative paths;
- videos/<key>/from_timestamp = the source episode's from_timestamp + (first source frame of the new
  episode) / fps, and to_timestamp = from_timestamp + length / fps, so lerobot's decoder, which seeks
  to from_timestamp + timestamp, lands on the very frame the source showed;
- stats of numbers are computed from the new episode's frames; stats of videos and images (which would
  need decoding) are the source episode's, with their sample count scaled by the new episode's share of
  its frames, so the dataset-wide image stats equal the source's.

meta/interventions.parquet gets one row per takeover (columns as in dataset_writer.INTERVENTIONS_SCHEMA;
times are ns from the source episode's first frame because a LeRobot dataset has no absolute clock).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.feature_utils import get_hf_features_from_features
from lerobot.datasets.io_utils import write_info, write_stats
from lerobot.utils.utils import flatten_dict

from flowpro_data import __version__
from flowpro_data.errors import DatasetError
from flowpro_data.ingest.dataset_writer import INTERVENTIONS_SCHEMA, link_or_copy
from flowpro_data.ingest.lerobot_source import (
    DEFAULT_FEATURES,
    STATS_REUSED_DTYPES,
    LerobotSource,
    SourceEpisode,
    content_sha256,
    operator_mask,
)
from flowpro_data.ingest.takeovers import EpisodeSplit, operator_runs, split_episode
from flowpro_data.keys import FLOWPRO_META_PATH, INTERVENTION_INDEX, INTERVENTIONS_PATH, PHASE

SOURCE_FORMAT = "lerobot/v3.0"
"""meta/flowpro.json's ``profile`` for imported datasets (ingested logs have flowpro-log/1)."""
GRID_TOLERANCE_FRAMES = 0.25
"""A source timestamp may differ from frame_index / fps by this many frames (float32 rounding); more
means the frames are not on lerobot's grid and re-basing the video timestamps would be wrong."""
NS_PER_S = 1_000_000_000


@dataclass
class ImportResult:
    """Counts and messages of one import (filled while writing)."""

    episodes: int = 0
    frames: int = 0
    interventions: int = 0
    imported_source_episodes: int = 0
    rejected: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def target_features(source: LerobotSource) -> dict[str, dict[str, Any]]:
    """The source's features (lerobot's defaults are added back by create) plus the two label columns."""
    features = {k: {**v, "shape": tuple(v["shape"])} for k, v in source.features.items() if k not in DEFAULT_FEATURES}
    features[PHASE] = {"dtype": "int64", "shape": (1,), "names": None}
    features[INTERVENTION_INDEX] = {"dtype": "int64", "shape": (1,), "names": None}
    return features


def write_import(source: LerobotSource, build: Path, *, repo_id: str, negative_frames: int,
                 negative_seconds: float) -> ImportResult:
    """Write the whole dataset under ``build`` (which must not exist); see the module docstring."""
    info = source.info
    meta = LeRobotDatasetMetadata.create(
        repo_id=repo_id, fps=source.fps, features=target_features(source), robot_type=info.get("robot_type"),
        root=build, use_videos=info.get("video_path") is not None, chunks_size=info.get("chunks_size"),
        data_files_size_in_mb=info.get("data_files_size_in_mb"),
        video_files_size_in_mb=info.get("video_files_size_in_mb"))
    if source.tasks:
        meta.save_episode_tasks(list(source.tasks))
    sha256 = content_sha256(source.root)
    writer = _Writer(source, meta, negative_frames, sha256)
    files: dict[tuple[int, int], list[SourceEpisode]] = {}
    for ep in source.episodes:
        files.setdefault(ep.data_file, []).append(ep)
    for data_file, episodes in files.items():
        writer.write_file(data_file, episodes)
    meta.finalize()
    result = writer.result
    if result.episodes == 0:
        return result
    if writer.short_negatives:
        result.warnings.append(
            f"tau_l is shorter than {negative_frames} frames before {writer.short_negatives} takeover(s): the "
            "episode starts or the previous correction ends less than that before them")
    if not result.interventions:
        result.warnings.append(f"no frame has {source.column} set: every frame is autonomous (phase 0)")
    writer.link_videos(build)
    _finish_lerobot_metadata(meta, writer, len(source.tasks))
    pq.write_table(pa.Table.from_pylist(writer.intervention_rows, schema=INTERVENTIONS_SCHEMA),
                   build / INTERVENTIONS_PATH)
    flowpro_meta = {
        "profile": SOURCE_FORMAT, "flowpro_data_version": __version__, "recipe": None,
        "sources": [{
            "log": str(source.root.resolve()), "sha256": sha256,
            "episodes": [0, result.episodes - 1], "frames": result.frames, "interventions": result.interventions,
            "ingested_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "from_lerobot": {"kind": source.kind, "intervention_column": source.column,
                             "negative_seconds": negative_seconds, "negative_frames": negative_frames,
                             "source_codebase_version": info["codebase_version"],
                             "episode_map": writer.episode_map, "left_out": result.rejected},
        }],
    }
    (build / FLOWPRO_META_PATH).write_text(json.dumps(flowpro_meta, indent=1))
    return result


def _finish_lerobot_metadata(meta: LeRobotDatasetMetadata, writer: _Writer, n_tasks: int) -> None:
    """info.json totals and stats.json once, as lerobot's dataset_tools does after writing episode rows."""
    result = writer.result
    meta.info.total_episodes, meta.info.total_frames = result.episodes, result.frames
    meta.info.total_tasks = n_tasks
    meta.info.splits = {"train": f"0:{result.episodes}"}
    for key in meta.video_keys:
        if not meta.features[key].get("info"):  # sources written by lerobot have it; probe the linked file
            meta.update_video_info(key)
    write_info(meta.info, meta.root)
    write_stats(aggregate_stats(writer.episode_stats), meta.root)


class _Writer:
    """Running indices over the source's data files (episodes, frames, interventions are dataset-global)."""

    def __init__(self, source: LerobotSource, meta: LeRobotDatasetMetadata, negative_frames: int,
                 source_sha256: str) -> None:
        self.source = source
        self.source_sha256 = source_sha256
        self.meta = meta
        self.negative_frames = negative_frames
        self.schema = get_hf_features_from_features(meta.features).arrow_schema
        self.stat_features = {k: f for k, f in meta.features.items()
                              if f["dtype"] not in (*STATS_REUSED_DTYPES, "string", "language")}
        self.result = ImportResult()
        self.intervention_rows: list[dict[str, Any]] = []
        self.episode_map: list[list[int]] = []
        """[source episode, first new episode, last new episode] per imported source episode."""
        self.videos_used: set[tuple[str, int, int]] = set()
        self.episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        self.short_negatives = 0

    def write_file(self, data_file: tuple[int, int], episodes: list[SourceEpisode]) -> None:
        path = self.source.data_path(data_file)
        table = _sorted_frames(pq.read_table(path), path)
        ep_col = table["episode_index"].to_numpy()
        take: list[np.ndarray] = []
        labels: dict[str, list[np.ndarray]] = {k: [] for k in ("episode", "frame", "phase", "ivx")}
        pieces: list[tuple[SourceEpisode, int, int, int]] = []  # (source episode, new episode, first, stop)
        for ep in episodes:
            lo, hi = np.searchsorted(ep_col, [ep.index, ep.index + 1])
            rows = table.slice(int(lo), int(hi - lo))
            _check_episode(rows, ep, self.source.fps, path)
            mask = operator_mask(rows[self.source.column], f"{path}, episode {ep.index}")
            runs = operator_runs(mask)
            if runs and runs[0][0] == 0:
                self.result.rejected.append(
                    f"source episode {ep.index}: the operator drives from its first frame (frames 0-{runs[0][1]} "
                    f"of {ep.length}), so no policy frames precede the takeover")
                continue
            split = split_episode(mask, self.negative_frames)
            first_new = self.result.episodes
            first_ivx = len(self.intervention_rows)
            self._add_interventions(ep, split, first_new)
            stops = [*split.segment_starts[1:].tolist(), ep.length]
            for s, (a, b) in enumerate(zip(split.segment_starts.tolist(), stops, strict=True)):
                pieces.append((ep, first_new + s, a, b))
                labels["episode"].append(np.full(b - a, first_new + s, dtype=np.int64))
                labels["frame"].append(np.arange(b - a, dtype=np.int64))
            take.append(np.arange(lo, hi))
            labels["phase"].append(split.phase)
            labels["ivx"].append(np.where(split.takeover_of_frame >= 0,
                                          split.takeover_of_frame + first_ivx, -1))
            self.result.episodes += len(stops)
            self.result.imported_source_episodes += 1
            self.episode_map.append([ep.index, first_new, self.result.episodes - 1])
        if not take:
            return
        out = self._frames_table(table.take(pa.array(np.concatenate(take))), labels)
        dst = self.meta.root / self.meta.data_path.format(chunk_index=data_file[0], file_index=data_file[1])
        dst.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(out, dst, compression="snappy")
        self._save_episodes(out, pieces, data_file)

    def link_videos(self, build: Path) -> None:
        for key, chunk, file in sorted(self.videos_used):
            src = self.source.root / self.source.info["video_path"].format(video_key=key, chunk_index=chunk,
                                                                           file_index=file)
            dst = build / self.meta.video_path.format(video_key=key, chunk_index=chunk, file_index=file)
            dst.parent.mkdir(parents=True, exist_ok=True)
            link_or_copy(src, dst)

    # ------------------------------------------------------------------------------------------------
    def _add_interventions(self, ep: SourceEpisode, split: EpisodeSplit, first_new: int) -> None:
        fps = self.source.fps
        for k, tk in enumerate(split.takeovers):
            neg_ep = split.segment_of(tk.start - 1)
            neg_offset = int(split.segment_starts[neg_ep])
            if tk.start - tk.negative_first < self.negative_frames:
                self.short_negatives += 1
            self.intervention_rows.append({
                "intervention_index": len(self.intervention_rows), "kind": self.source.kind,
                "source_log": str(self.source.root), "source_sha256": self.source_sha256,
                "session_episode": str(ep.index), "log_intervention_id": k,
                "negative_episode_index": first_new + neg_ep, "negative_first_frame": tk.negative_first - neg_offset,
                "negative_last_frame": tk.start - 1 - neg_offset,
                "correction_episode_index": first_new + k + 1, "correction_first_frame": 0,
                "correction_last_frame": tk.last - tk.start,
                "rollback_to_ns": tk.negative_first * NS_PER_S // fps, "intervention_ns": tk.start * NS_PER_S // fps,
                "teleop_start_ns": tk.start * NS_PER_S // fps, "teleop_end_ns": (tk.last + 1) * NS_PER_S // fps,
                "session_success": None,
            })
        self.result.interventions = len(self.intervention_rows)

    def _frames_table(self, kept: pa.Table, labels: dict[str, list[np.ndarray]]) -> pa.Table:
        n = kept.num_rows
        episode = np.concatenate(labels["episode"])
        frame = np.concatenate(labels["frame"])
        new = {
            "episode_index": episode, "frame_index": frame,
            "timestamp": (frame / self.source.fps).astype(np.float32),
            "index": np.arange(self.result.frames, self.result.frames + n, dtype=np.int64),
            PHASE: np.concatenate(labels["phase"]), INTERVENTION_INDEX: np.concatenate(labels["ivx"]),
        }
        self.result.frames += n
        arrays = [pa.array(new[f.name]).cast(f.type) if f.name in new else kept[f.name].cast(f.type)
                  for f in self.schema]
        return pa.Table.from_arrays(arrays, schema=self.schema)

    def _save_episodes(self, out: pa.Table, pieces: list[tuple[SourceEpisode, int, int, int]],
                       data_file: tuple[int, int]) -> None:
        fps = self.source.fps
        columns = {k: _numpy(out[k]) for k in self.stat_features}
        task_index = columns["task_index"]
        row = 0
        first_index = int(out["index"][0].as_py())
        for ep, new_ep, a, b in pieces:
            length = b - a
            ep_data = {k: v[row:row + length] for k, v in columns.items()}
            stats = compute_episode_stats(ep_data, self.stat_features)
            for key, source_stats in ep.reused_stats.items():
                stats[key] = _scaled(source_stats, length / ep.length)
            metadata: dict[str, Any] = {"data/chunk_index": data_file[0], "data/file_index": data_file[1],
                                        "dataset_from_index": first_index + row,
                                        "dataset_to_index": first_index + row + length}
            for key, span in ep.videos.items():
                start_s = span.from_timestamp_s + a / fps
                metadata[f"videos/{key}/chunk_index"] = span.chunk_index
                metadata[f"videos/{key}/file_index"] = span.file_index
                metadata[f"videos/{key}/from_timestamp"] = start_s
                metadata[f"videos/{key}/to_timestamp"] = start_s + length / fps
                self.videos_used.add((key, span.chunk_index, span.file_index))
            tasks = [self.source.tasks[int(t)] for t in dict.fromkeys(task_index[row:row + length].tolist())]
            episode = {"episode_index": new_ep, "tasks": tasks, "length": length} | metadata
            self.meta._save_episode_metadata(episode | flatten_dict({"stats": stats}))  # as dataset_tools does
            self.episode_stats.append(stats)
            row += length


def _sorted_frames(table: pa.Table, path: Path) -> pa.Table:
    for name in ("episode_index", "frame_index", "timestamp"):
        if name not in table.column_names:
            raise DatasetError(f"{path}: frames lack the {name} column (they have {', '.join(table.column_names)})")
    ep, fi = table["episode_index"].to_numpy(), table["frame_index"].to_numpy()
    order = np.lexsort((fi, ep))
    if np.array_equal(order, np.arange(len(order))):
        return table
    return table.take(pa.array(order))


def _check_episode(rows: pa.Table, ep: SourceEpisode, fps: int, path: Path) -> None:
    """The frames of one source episode are complete and on lerobot's frame grid, and so is its video span."""
    n = rows.num_rows
    if n != ep.length:
        raise DatasetError(f"{path}: episode {ep.index} has {n} frames, its metadata says {ep.length}")
    frame = rows["frame_index"].to_numpy()
    if not np.array_equal(frame, np.arange(n)):
        raise DatasetError(f"{path}: episode {ep.index}: frame_index should run 0..{n - 1} without gaps")
    off_s = np.abs(rows["timestamp"].to_numpy().astype(np.float64) - frame / fps)
    worst = int(np.argmax(off_s))
    if off_s[worst] > GRID_TOLERANCE_FRAMES / fps:
        raise DatasetError(f"{path}: episode {ep.index}, frame {worst}: timestamp is "
                           f"{rows['timestamp'][worst].as_py():.6f} s, expected frame_index / fps = "
                           f"{worst / fps:.6f} s; the import needs frames on lerobot's {fps} fps grid")
    for key, span in ep.videos.items():
        frames = (span.to_timestamp_s - span.from_timestamp_s) * fps
        if abs(frames - n) > 0.5:
            raise DatasetError(f"{path}: episode {ep.index}: {key} spans {frames:.1f} frames of video "
                               f"(from_timestamp {span.from_timestamp_s}, to_timestamp {span.to_timestamp_s}) "
                               f"but the episode has {n} frames")


def _numpy(column: pa.ChunkedArray) -> np.ndarray:
    """A frame column as (n,) or (n, d) numpy."""
    arr = column.combine_chunks()
    if pa.types.is_fixed_size_list(arr.type):
        width = arr.type.list_size
        return np.asarray(arr.flatten().to_numpy(zero_copy_only=False)).reshape(len(arr), width)
    return np.asarray(arr.to_numpy(zero_copy_only=False))


def _scaled(stats: dict[str, np.ndarray], share: float) -> dict[str, np.ndarray]:
    """A source episode's image stats for a piece holding ``share`` of its frames (count scaled, >= 1)."""
    out = dict(stats)
    if "count" in out:
        out["count"] = np.maximum(np.rint(np.asarray(out["count"]) * share), 1).astype(np.int64)
    return out
