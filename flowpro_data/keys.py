"""Contract 2's names: the frame feature keys and the extra metadata files (no heavy imports here)."""

from __future__ import annotations

from typing import Final

OBS_STATE: Final = "observation.state"
OBS_ENV_STATE: Final = "observation.environment_state"
ACTION: Final = "action"
OBS_IMAGES_PREFIX: Final = "observation.images."
PHASE: Final = "intervention.phase"
INTERVENTION_INDEX: Final = "intervention.index"
INTERVENTIONS_PATH: Final = "meta/interventions.parquet"
FLOWPRO_META_PATH: Final = "meta/flowpro.json"


def camera_key(name: str) -> str:
    """The frame feature key of camera ``name``: observation.images.NAME."""
    return OBS_IMAGES_PREFIX + name
