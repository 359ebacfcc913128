"""Read what pair building needs from a contract-2 dataset: frames (no video decoding) and interventions."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from flowpro_data.errors import DatasetError, NoInterventionsError
from flowpro_data.keys import ACTION, INTERVENTION_INDEX, INTERVENTIONS_PATH, OBS_STATE, PHASE

FRAME_COLUMNS = ("episode_index", "frame_index", OBS_STATE, ACTION, PHASE, INTERVENTION_INDEX)


@dataclass(frozen=True)
class Frames:
    """Every frame of a dataset as arrays, sorted by (episode_index, frame_index)."""

    root: Path
    fps: int
    state_names: list[str]
    action_names: list[str]
    episode_index: np.ndarray
    frame_index: np.ndarray
    state: np.ndarray  # (N, S) float64
    action: np.ndarray  # (N, A) float64
    phase: np.ndarray | None
    intervention_index: np.ndarray | None
    episode_start: dict[int, int]  # episode -> row of its first frame
    episode_length: dict[int, int]

    def rows(self, episode: int, first: int, last: int) -> np.ndarray:
        """Row indices of frames first..last (inclusive) of an episode."""
        start = self.episode_start[episode]
        return np.arange(start + first, start + last + 1)


def read_info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    if not path.exists():
        raise DatasetError(f"{root} is not a LeRobot dataset: {path} is missing")
    return json.loads(path.read_text())


def sorted_frames(files: list[Path], columns: list[str]) -> tuple[pa.Table, np.ndarray, np.ndarray, np.ndarray]:
    """The frames of data files sorted by (episode_index, frame_index): the table, each row's episode, and
    each episode's first row and length."""
    table = pa.concat_tables([pq.read_table(f, columns=columns) for f in files])
    order = np.lexsort((table["frame_index"].to_numpy(), table["episode_index"].to_numpy()))
    table = table.take(pa.array(order))
    ep = table["episode_index"].to_numpy()
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    return table, ep, starts, np.diff(np.r_[starts, len(ep)])


def column_matrix(table: pa.Table, name: str, dtype: type) -> np.ndarray:
    """A fixed-size-list column as an (N, D) array."""
    col = table[name].combine_chunks()
    return np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=dtype).reshape(len(col), -1)


def read_frames(root: Path, *, require_interventions: bool) -> Frames:
    """Load the frames of ``root``; names every missing flowpro column when it was not ingested by flowpro."""
    info = read_info(root)
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetError(f"{root} has no data/chunk-*/file-*.parquet files")
    names = set(pq.read_schema(files[0]).names)
    wanted = FRAME_COLUMNS if require_interventions else FRAME_COLUMNS[:4]
    missing = [c for c in wanted if c not in names]
    if missing:
        raise DatasetError(f"{root} was not ingested by flowpro-ingest: its frames lack {', '.join(missing)} "
                           f"(it has {', '.join(sorted(names))})")
    cols = [c for c in FRAME_COLUMNS if c in names]
    table, ep, starts, lengths = sorted_frames(files, cols)

    def mat(name: str) -> np.ndarray:
        return column_matrix(table, name, np.float64)

    feats = info["features"]
    return Frames(
        root=root, fps=int(info["fps"]), state_names=list(feats[OBS_STATE]["names"]),
        action_names=list(feats[ACTION]["names"]), episode_index=ep, frame_index=table["frame_index"].to_numpy(),
        state=mat(OBS_STATE), action=mat(ACTION),
        phase=table[PHASE].to_numpy() if PHASE in cols else None,
        intervention_index=table[INTERVENTION_INDEX].to_numpy() if INTERVENTION_INDEX in cols else None,
        episode_start={int(ep[s]): int(s) for s in starts},
        episode_length={int(ep[s]): int(n) for s, n in zip(starts, lengths, strict=True)},
    )


def read_interventions(root: Path) -> pa.Table:
    path = root / INTERVENTIONS_PATH
    if not path.exists():
        raise DatasetError(f"{root} was not ingested by flowpro-ingest: {INTERVENTIONS_PATH} is missing")
    table = pq.read_table(path)
    if table.num_rows == 0:
        raise NoInterventionsError(f"{root} has no interventions ({INTERVENTIONS_PATH} is empty): preference pairs "
                                   "need rollouts with operator corrections; plain demonstrations go in with --sft")
    return table
