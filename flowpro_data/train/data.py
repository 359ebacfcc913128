"""Training tuples from files: contract-3 pair tables and contract-2 frames -> ``TupleSet`` buffers.

The pairs table stores only (episode_index, frame_index) for a tuple's state, so observations are never
copied; the policy's input is read back from the dataset the row points at: ``observation.state``
followed by ``observation.environment_state`` when the dataset has it (the simulator's cube pose, lerobot's
key for object state). Rows with source "sft" point into the SFT dataset whose root the table's key-value
metadata records.

Buffers follow the batch-mix schedule (``train.mixing.BUFFERS``): ``current`` = this round's rollback and
correction tuples, ``earlier`` = those of every earlier round, ``sft`` = the demonstrations.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch
from torch import Tensor

from flowpro_data.dataset import feature_names, pairs_path, read_frame_table, read_pairs
from flowpro_data.errors import DatasetError
from flowpro_data.keys import ACTION, OBS_ENV_STATE, OBS_STATE
from flowpro_data.pairs.chunks import held_slice
from flowpro_data.train.trainer import TupleSet, concat_tuples
from flowpro_data.train.vision import tuple_images

SFT_ROOT_KEY = b"flowpro.sft_root"


@dataclass(frozen=True)
class PolicyFrames:
    """Every frame of one dataset as the policy sees it, sorted by (episode_index, frame_index)."""

    root: Path
    fps: int
    state_names: tuple[str, ...]
    """observation.state's names, then observation.environment_state's."""
    action_names: tuple[str, ...]
    state: np.ndarray  # (N, S) float32: policy input
    action: np.ndarray  # (N, A) float32
    episode_start: dict[int, int]
    episode_length: dict[int, int]

    def row_of(self, episode_index: np.ndarray, frame_index: np.ndarray, what: str) -> np.ndarray:
        """Row numbers of (episode, frame) pairs; a DatasetError names the first reference that is not there."""
        rows = np.empty(len(episode_index), dtype=np.int64)
        for i, (ep, fr) in enumerate(zip(episode_index.tolist(), frame_index.tolist(), strict=True)):
            n = self.episode_length.get(ep)
            if n is None or not 0 <= fr < n:
                raise DatasetError(f"{what}: row {i} points at episode {ep}, frame {fr}, which {self.root} does "
                                   "not have (was the dataset rebuilt after the pairs?)")
            rows[i] = self.episode_start[ep] + fr
        return rows


def read_policy_frames(root: Path) -> PolicyFrames:
    """Load state (+ environment state) and action columns of a dataset (no video is read)."""
    ft = read_frame_table(root, [OBS_STATE, ACTION], [OBS_ENV_STATE])
    keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in ft.table.column_names]
    return PolicyFrames(root=root, fps=int(ft.info["fps"]),
                        state_names=tuple(n for k in keys for n in feature_names(ft.info, k)),
                        action_names=tuple(feature_names(ft.info, ACTION)),
                        state=np.concatenate([ft.matrix(k, np.float32) for k in keys], axis=1),
                        action=ft.matrix(ACTION, np.float32),
                        episode_start=ft.episode_start, episode_length=ft.episode_length)


@dataclass(frozen=True)
class CameraInput:
    """Which camera frames go with the tuples (for a policy with ``PolicyConfig.camera``)."""

    camera: str
    image_size: tuple[int, int]

    def load(self, root: Path, episodes: np.ndarray, frame_index: np.ndarray) -> Tensor:
        """(N, 3, h, w) uint8 frames of the camera at the tuples' (episode, frame) states of dataset ``root``.
        Any object with this ``load`` can be a buffer's ``vision`` (``train.vla.VlaInput``: a VLA's cameras
        and prompts); its result is sliced and concatenated with the tuples."""
        return tuple_images(root, self.camera, episodes, frame_index, self.image_size)


def _images(frames: PolicyFrames, episodes: np.ndarray, frame_index: np.ndarray,
            vision: CameraInput | None) -> Tensor | None:
    if vision is None:
        return None
    return vision.load(frames.root, episodes, frame_index)


def demonstration_tuples(frames: PolicyFrames, horizon: int, stride: int = 1,
                         vision: CameraInput | None = None) -> TupleSet:
    """Identical tuples for every ``stride``-th frame: chosen = rejected = the next H actions (last one held
    past the episode's end, the rule flowpro-build-pairs uses for SFT rows), valid for the min(H, n - f)
    steps that are real."""
    rows, chunks, eps, fis, valid = [], [], [], [], []
    for ep, start in frames.episode_start.items():
        n = frames.episode_length[ep]
        for f in range(0, n, stride):
            rows.append(start + f)
            eps.append(ep)
            fis.append(f)
            chunks.append(held_slice(frames.action, start + f, start + n - 1, horizon))
            valid.append(min(horizon, n - f))
    if not rows:
        raise DatasetError(f"{frames.root} has no frames")
    chunk = torch.from_numpy(np.stack(chunks))
    lengths = torch.tensor(valid, dtype=torch.int32)
    return TupleSet(torch.from_numpy(frames.state[np.asarray(rows)]), chunk, chunk.clone(),
                    torch.ones(len(rows), dtype=torch.bool),
                    _images(frames, np.asarray(eps), np.asarray(fis), vision), lengths, lengths.clone())


def _chunks(column: pa.ChunkedArray, horizon: int, action_dim: int) -> np.ndarray:
    flat = column.combine_chunks().flatten().flatten().to_numpy(zero_copy_only=False)
    return np.array(flat, dtype=np.float32).reshape(len(column), horizon, action_dim)


def table_tuples(table: pa.Table, frames: PolicyFrames, what: str, vision: CameraInput | None = None) -> TupleSet:
    """The tuples of (a selection of) a pairs table, states (and frames) looked up in ``frames``' dataset."""
    horizon = len(table["chosen"][0].as_py())
    A = len(frames.action_names)
    episodes, frame_index = table["episode_index"].to_numpy(), table["frame_index"].to_numpy()
    rows = frames.row_of(episodes, frame_index, what)
    kind = table["kind"].to_numpy(zero_copy_only=False)
    # contract 3's valid lengths; a table built before they existed: every step counts as real
    valid = [torch.from_numpy(table[c].to_numpy().astype(np.int32)) if c in table.column_names else None
             for c in ("chosen_valid", "rejected_valid")]
    return TupleSet(torch.from_numpy(frames.state[rows]), torch.from_numpy(_chunks(table["chosen"], horizon, A)),
                    torch.from_numpy(_chunks(table["rejected"], horizon, A)),
                    torch.from_numpy(kind == "identical"), _images(frames, episodes, frame_index, vision), *valid)


def _filter(table: pa.Table, column: str, values: tuple[str, ...], keep: bool) -> pa.Table:
    mask = np.isin(table[column].to_numpy(zero_copy_only=False), values)
    return table.filter(pa.array(mask if keep else ~mask))


def round_buffers(dataset: Path | None, round_k: int, *, earlier: Sequence[tuple[Path, int]] | None = None,
                  corrections_only: bool = False, sft_frames: PolicyFrames | None = None,
                  vision: CameraInput | None = None) -> dict[str, TupleSet]:
    """The current / earlier / sft buffers for round ``round_k`` of ``dataset``'s pairs.

    ``dataset`` None: a round without new pairs (only ``earlier``). ``earlier`` lists the (dataset, round)
    pair tables of earlier rounds; by default every round < k that ``dataset`` itself holds (one dataset that
    grows round by round). ``corrections_only`` keeps only
    identical tuples (what DAgger trains on: the operator's corrections and the demonstrations, never the
    synthetic chunks).
    """
    if earlier is None:
        earlier = [] if dataset is None else [(dataset, k) for k in range(1, round_k)
                                              if pairs_path(dataset, k).exists()]
    interventions = ("rollback", "correction")
    sets: dict[str, list[TupleSet]] = {"current": [], "earlier": [], "sft": []}
    frames_of: dict[Path, PolicyFrames] = {}

    def add(buffer: str, root: Path, table: pa.Table, what: str) -> None:
        if corrections_only:
            table = _filter(table, "kind", ("identical",), True)
        if table.num_rows:
            if root not in frames_of:
                frames_of[root] = read_policy_frames(root)
            sets[buffer].append(table_tuples(table, frames_of[root], what, vision))

    for root, k in earlier:
        add("earlier", root, _filter(read_pairs(root, k), "source", interventions, True), str(pairs_path(root, k)))
    if dataset is None:
        return {k: concat_tuples(v) for k, v in sets.items() if v}
    current = read_pairs(dataset, round_k)
    sft_root = (current.schema.metadata or {}).get(SFT_ROOT_KEY, b"").decode()
    add("current", dataset, _filter(current, "source", interventions, True), str(pairs_path(dataset, round_k)))
    sft_rows = _filter(current, "source", ("sft",), True)
    if sft_rows.num_rows:
        if sft_frames is None and not sft_root:
            raise DatasetError(f"{pairs_path(dataset, round_k)} has SFT rows but no flowpro.sft_root metadata")
        if sft_frames is not None:
            frames_of[Path(sft_root or sft_frames.root)] = sft_frames
        add("sft", Path(sft_root) if sft_root else sft_frames.root, sft_rows,  # type: ignore[union-attr]
            f"{pairs_path(dataset, round_k)} (sft rows)")
    out = {k: concat_tuples(v) for k, v in sets.items() if v}
    if not out:
        path = pairs_path(dataset, round_k)
        raise DatasetError(f"{path} has no rows: round {round_k} built no tuples, so there is nothing to train on"
                           if current.num_rows == 0 else
                           f"none of the {current.num_rows} rows of {path} is an operator correction or an SFT "
                           "tuple, the only tuples a corrections-only method trains on")
    widths = {k: v.state.shape[1] for k, v in out.items()}
    if len(set(widths.values())) > 1:
        raise DatasetError(f"the pairs of round {round_k} mix datasets with different policy inputs: {widths} "
                           "(one has observation.environment_state and the other not?)")
    return out


def normalization_stats(tuples: TupleSet, relative_actions: bool) -> dict[str, torch.Tensor]:
    """Mean and std of the policy input and of the chunk entries (offsets from the state's joints when
    ``relative_actions``), per action dimension: what FlowPolicy normalises with.

    Only the real steps of each chosen chunk count (``chosen_valid``): the padding past an episode's end
    repeats the last command and would pull the action statistics towards "hold still"."""
    H, A = tuples.chosen.shape[1:]
    chunk = tuples.chosen - tuples.state[:, None, :A] if relative_actions else tuples.chosen
    if tuples.chosen_valid is None:
        flat = chunk.reshape(-1, A).double()
    else:
        real = torch.arange(H)[None, :] < tuples.chosen_valid[:, None].to(torch.long)
        flat = chunk[real].double()
    state = tuples.state.double()
    return {"state_mean": state.mean(0), "state_std": state.std(0), "action_mean": flat.mean(0),
            "action_std": flat.std(0)}
