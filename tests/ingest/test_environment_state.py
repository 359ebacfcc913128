"""observation.environment_state: the recipe's optional world-state topics, resampled like the joint states."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from flowpro_data.ingest.run import IngestConfig, run_ingest
from flowpro_data.keys import OBS_ENV_STATE
from flowpro_data.recipe import load_recipe
from flowpro_data.sim import SimConfig, record_session, scene


@pytest.fixture(scope="module")
def cube_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    tmp = tmp_path_factory.mktemp("env")
    recipe = dataclasses.replace(load_recipe("sim_bimanual"), cameras={})
    summary = record_session(tmp / "logs" / "s.mcap", SimConfig(seed=3, episodes=1, mode="expert", cameras=(),
                                                               recipe=recipe))
    run_ingest(IngestConfig(inputs=(str(tmp / "logs"),), out=tmp / "ds", recipe=recipe))
    return tmp / "ds", summary


def test_cube_pose_becomes_environment_state(cube_dataset: tuple[Path, object]) -> None:
    root, summary = cube_dataset
    feats = json.loads((root / "meta" / "info.json").read_text())["features"]
    assert feats[OBS_ENV_STATE]["names"] == list(scene.CUBE_FEATURE_NAMES)
    table = pq.read_table(next((root / "data").glob("chunk-*/file-*.parquet")))
    env = np.stack(table[OBS_ENV_STATE].to_numpy(zero_copy_only=False))
    placement = summary.episode_results[0].placement  # type: ignore[attr-defined]
    expected = scene.cube_features(placement.xyz_m, placement.yaw_rad)
    np.testing.assert_allclose(env[0], expected, atol=1e-5)  # the cube rests where it was placed
    assert np.ptp(env[:, 2]) > 0.05  # and is lifted later in the demonstration


def test_recipe_without_environment_topics_writes_no_feature(cube_dataset: tuple[Path, object],
                                                             tmp_path: Path) -> None:
    recipe = dataclasses.replace(load_recipe("sim_bimanual"), cameras={})
    recipe = dataclasses.replace(recipe, topics=dataclasses.replace(recipe.topics, environment_state=()))
    logs = cube_dataset[0].parent / "logs"
    run_ingest(IngestConfig(inputs=(str(logs),), out=tmp_path / "ds", recipe=recipe))
    feats = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())["features"]
    assert OBS_ENV_STATE not in feats
