"""The names of contracts 2 and 3: frame feature keys, intervention phases and where files lie (no heavy imports
here, so any process can use them).

The LeRobot v3.0 layout (``INFO_PATH``, ``DATA_DIR``, ``EPISODES_DIR``, ``VIDEO_DIR``, ``CHUNK_FILE_PATTERN``)
has the names and values of ``lerobot.datasets.utils``; they are written out rather than imported because that
module loads torch and the Hugging Face datasets library (about 1 GB and several seconds), and
tests/test_dataset.py checks that the two agree. :mod:`flowpro_data.dataset` reads the files these name.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

OBS_STATE: Final = "observation.state"
OBS_ENV_STATE: Final = "observation.environment_state"
ACTION: Final = "action"
OBS_IMAGES_PREFIX: Final = "observation.images."
PHASE: Final = "intervention.phase"
INTERVENTION_INDEX: Final = "intervention.index"
EPISODE_INDEX: Final = "episode_index"
FRAME_INDEX: Final = "frame_index"

PHASE_AUTONOMOUS: Final = 0
PHASE_ROLLED_BACK: Final = 1
"""``intervention.phase`` of the rolled-back policy segment tau_l."""
PHASE_CORRECTION: Final = 2
"""``intervention.phase`` of the operator's correction tau_w."""

INFO_PATH: Final = "meta/info.json"
DATA_DIR: Final = "data"
EPISODES_DIR: Final = "meta/episodes"
VIDEO_DIR: Final = "videos"
CHUNK_FILE_PATTERN: Final = "chunk-{chunk_index:03d}/file-{file_index:03d}"
CHUNK_FILE_GLOB: Final = "chunk-*/file-*"
"""``CHUNK_FILE_PATTERN`` with wildcards: every chunk file of a folder (add the suffix)."""
INTERVENTIONS_PATH: Final = "meta/interventions.parquet"
FLOWPRO_META_PATH: Final = "meta/flowpro.json"
PAIRS_DIR: Final = "pairs"
PAIRS_FILE_PATTERN: Final = "round-{round_k:03d}.parquet"


def video_keys(features: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The video features of an info.json ``features`` mapping (dtype "video"), in its order."""
    return [k for k, f in features.items() if f.get("dtype") == "video"]


def camera_key(name: str) -> str:
    """The frame feature key of camera ``name``: observation.images.NAME."""
    return OBS_IMAGES_PREFIX + name
