"""The replay audit (flowpro_data.sim.replay) on a small simulated dataset: states M are rebuilt, chunks
are timed, and the scripted expert alone finishes the task from every genuine M."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from flowpro_data.dataset import pairs_path
from flowpro_data.ingest.run import IngestConfig, run_ingest
from flowpro_data.pairs.build import BuildConfig, build_pairs
from flowpro_data.recipe import load_recipe
from flowpro_data.sim import scene
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.sim.replay import StateReplay, _frames, replay_pairs, state_at
from flowpro_data.sim.session import SimConfig, record_session

RECIPE = load_recipe("sim_bimanual")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("replay")
    record_session(d / "rollout.mcap", SimConfig(seed=4, episodes=2, cameras=()))
    recipe = dataclasses.replace(RECIPE, cameras={})  # the cube pose topic is ingested, no camera was recorded
    assert run_ingest(IngestConfig(inputs=(str(d / "rollout.mcap"),), out=d / "ds", recipe=recipe)).exit_code == 0
    build_pairs(BuildConfig(dataset=d / "ds", round=1, recipe=RECIPE, stride=4))
    return d / "ds"


def test_states_are_rebuilt_with_the_grasp(dataset: Path) -> None:
    sim = BimanualSim()
    _, _, state, env = _frames(dataset)
    carried = [i for i in range(len(env)) if env[i, 2] > scene.support_height_m(env[i, :2]) + 0.02
               and env[i + 1 if i + 1 < len(env) else i, 2] >= env[i, 2] - 0.002]  # lifted, not falling
    assert carried, "the rollouts carry the cube"
    assert all(state_at(sim, state[i], env[i]).held_by >= 0 for i in carried[::10])
    first = state_at(sim, state[0], env[0])
    assert first.held_by == -1
    np.testing.assert_allclose(first.cube_xyz_m, env[0, :3])
    np.testing.assert_allclose(sim.q_rad, np.clip(state[0], sim.lower_rad, sim.upper_rad))


def test_replay_times_chunks_and_the_expert_succeeds_from_M(dataset: Path) -> None:
    replays = list(replay_pairs(dataset, pairs_path(dataset, 1), n_frames=RECIPE.chunk_horizon, max_states=4,
                                seed=1, time_limit_s=12.0))
    assert len(replays) == 4 and all(isinstance(r, StateReplay) for r in replays)
    genuine = [r for r in replays if not r.solved_at_m]
    assert genuine
    for r in genuine:
        assert r.expert_s is not None and 0 < r.expert_s < 12.0  # M was rebuilt soundly
        assert r.chosen_s is not None and r.chosen_s > 0  # a chosen chunk never ruins the task
        assert r.rejected_s is None or r.rejected_s > 0
        assert r.verdict() in ("better", "tie", "worse")
        assert 1 <= r.played_frames <= RECIPE.chunk_horizon
    assert StateReplay(0, 0, 0, -1, False, 30, 3.0, 3.0, None).verdict() == "better"
    assert StateReplay(0, 0, 0, -1, False, 30, 3.0, 4.0, 3.95).verdict() == "tie"
    assert StateReplay(0, 0, 0, -1, False, 30, 3.0, None, 5.0).verdict() == "worse"
