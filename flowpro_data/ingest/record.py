"""The typed record of one ingested log (a "part"): what part.py builds, part.json holds, and run.py and
dataset_writer.py read back.

Frame positions inside a part are (piece, first frame, last frame) with pieces numbered in the order of
``PartRecord.episodes``; assembly turns pieces into dataset episodes. part.json is ``asdict`` of the record, so
its keys are the field names below (tuples are written as JSON lists).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any, Literal

PieceSpan = tuple[int, int, int]
"""(piece, first frame, last frame) of a part, frames counted from the piece's first, both ends included."""


@dataclass(frozen=True)
class PartEpisode:
    """One piece of a part: a contiguous control segment of a session episode, a dataset episode to be."""

    session_episode: str
    task: str
    success: bool | None
    segment: int
    """Which control segment of the session episode (0 before the first intervention)."""
    length: int
    """Frames."""
    t0_ns: int
    """Log time of the first frame."""


@dataclass(frozen=True)
class PartIntervention:
    """One intervention of a part: where tau_l and tau_w lie, and its event times (log ns)."""

    log_intervention_id: int
    session_episode: str
    negative: PieceSpan
    """tau_l, the rolled-back policy segment."""
    correction: PieceSpan
    """tau_w, the operator's correction."""
    rollback_to_ns: int
    intervention_ns: int
    teleop_start_ns: int
    teleop_end_ns: int
    session_success: bool | None


@dataclass(frozen=True)
class PartCamera:
    """One camera's encoded video of a part."""

    name: str
    file: str
    """The mp4's name in the part directory."""
    height: int
    width: int
    frames: int
    stats_samples: tuple[str, ...]
    """Per piece, the .npy file of sampled frames its image statistics are computed from."""


@dataclass(frozen=True)
class PartRecord:
    """What one log gave: names, episodes, interventions, videos, per-topic counts and what went wrong."""

    source: str
    files: tuple[str, ...]
    sha256: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    environment_names: tuple[str, ...]
    episodes: tuple[PartEpisode, ...]
    interventions: tuple[PartIntervention, ...]
    cameras: tuple[PartCamera, ...]
    counts: dict[str, dict[str, int]]
    """Per topic, the message counts of the ingest report (``TopicCounts.as_dict``)."""
    status: Literal["ok", "partial"]
    warnings: tuple[str, ...]
    errors: tuple[str, ...]
    seconds: float

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    @classmethod
    def from_json(cls, text: str) -> PartRecord:
        """The record part.json holds; TypeError, KeyError or ValueError when it is not one of this version."""
        d: dict[str, Any] = json.loads(text)
        return cls(**{
            **d,
            "files": tuple(d["files"]), "state_names": tuple(d["state_names"]),
            "action_names": tuple(d["action_names"]), "environment_names": tuple(d["environment_names"]),
            "episodes": tuple(PartEpisode(**e) for e in d["episodes"]),
            "interventions": tuple(PartIntervention(**{**iv, "negative": tuple(iv["negative"]),
                                                       "correction": tuple(iv["correction"])})
                                   for iv in d["interventions"]),
            "cameras": tuple(PartCamera(**{**c, "stats_samples": tuple(c["stats_samples"])}) for c in d["cameras"]),
            "warnings": tuple(d["warnings"]), "errors": tuple(d["errors"]),
        })


@dataclass(frozen=True)
class AddedPart:
    """What assembly added to the dataset from one part."""

    episodes: int
    frames: int
    interventions: int
    first_episode: int
    """The dataset episode_index of the part's first piece."""
