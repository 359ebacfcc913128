"""Batched evaluation: all episodes stepped together give the one-at-a-time loop's results.

With the head sampled row by row (as the one-at-a-time loop samples it) the batched loop is exact: the same
success flags, completion times and every policy input along the way, bit for bit. With one sample call for
the whole batch, torch's CPU matrix kernels round a batch's rows differently from a single row (about one
float32 ulp of the chunk), so there the results agree to float tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import Tensor

from flowpro_data.recipe import load_recipe
from flowpro_data.sim import scene
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.train.policy import FlowPolicy, PolicyConfig
from flowpro_data.train.rollout import (
    ChunkPolicy,
    EpisodeOutcome,
    episode_noise_seeds,
    evaluate,
    run_episode,
    run_episodes,
)

PLACEMENTS = (
    scene.Placement(0.20, 0.25, 0.1),
    scene.Placement(0.21, 0.01, 0.3),    # dropped into the bin: solved from the first step unless an arm meddles
    scene.Placement(0.16, -0.30, -0.5),
    scene.Placement(0.19, -0.02, -0.2),  # in the bin too
    scene.Placement(0.26, 0.14, 0.7),
)
TIME_LIMIT_S = 1.5
"""Past the in-bin episodes' end (1 s after they are solved), so episodes leave the batch at different times."""


class RowByRow(FlowPolicy):
    """The same head, sampled one row at a time as the one-at-a-time loop does; notes every input it sees."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__(cfg)
        self.seen: list[np.ndarray] = []

    def sample(self, state: Tensor, noise: Tensor | None = None, steps: int | None = None,
               images: Tensor | None = None, noise_scale: float = 1.0) -> Tensor:
        assert noise is not None
        self.seen.extend(state.numpy().copy())
        return torch.cat([super(RowByRow, self).sample(state[i:i + 1], noise[i:i + 1], steps, images, noise_scale)
                          for i in range(len(state))])


def head(cls: type[FlowPolicy] = FlowPolicy) -> FlowPolicy:
    torch.manual_seed(0)
    return cls(PolicyConfig(state_dim=17, action_dim=12, horizon=30, hidden=32, depth=2, relative_actions=True))


def one_at_a_time(sim: BimanualSim, chunker: ChunkPolicy, seeds: list[int]) -> list[EpisodeOutcome]:
    out = []
    for placement, s in zip(PLACEMENTS, seeds, strict=True):
        chunker.reseed(s)
        out.append(run_episode(sim, chunker, placement, TIME_LIMIT_S))
    return out


@pytest.fixture(scope="module")
def sim() -> BimanualSim:
    return BimanualSim(load_recipe("sim_bimanual"))


@pytest.mark.parametrize("noise_scale", [0.0, 1.0])
def test_batched_episodes_are_the_one_at_a_time_loop_exactly(sim: BimanualSim, noise_scale: float) -> None:
    seeds = episode_noise_seeds(0, 7, False, len(PLACEMENTS))
    policy = head(RowByRow)
    assert isinstance(policy, RowByRow)
    single = one_at_a_time(sim, ChunkPolicy(policy, 30, 50, noise_scale=noise_scale), seeds)
    seen_single, policy.seen = policy.seen, []
    batched = run_episodes(sim, ChunkPolicy(policy, 30, 50, noise_scale=noise_scale), PLACEMENTS, TIME_LIMIT_S, seeds)
    assert batched == single
    assert [o.success for o in single] == [False, True, False, True, False]
    assert all(o.completion_s == pytest.approx(1 / 50) for o in single if o.success)
    # every policy input of every episode along the way, in whatever order: the same trajectories
    assert sorted(map(tuple, seen_single)) == sorted(map(tuple, policy.seen))
    assert len(seen_single) > 2 * len(PLACEMENTS)


def test_one_sample_call_per_replan_agrees_to_float_tolerance(sim: BimanualSim) -> None:
    seeds = episode_noise_seeds(0, 7, False, len(PLACEMENTS))
    policy = head()
    single = one_at_a_time(sim, ChunkPolicy(policy, 30, 50), seeds)
    chunker = ChunkPolicy(policy, 30, 50)
    batched = run_episodes(sim, chunker, PLACEMENTS, TIME_LIMIT_S, seeds)
    assert [o.success for o in batched] == [o.success for o in single]
    for a, b in zip(batched, single, strict=True):
        assert (a.completion_s is None) == (b.completion_s is None)
        if a.completion_s is not None and b.completion_s is not None:
            assert abs(a.completion_s - b.completion_s) <= 1 / 50 + 1e-9  # at most one control step apart
    state = torch.randn(len(PLACEMENTS), 17)
    noise = torch.randn(len(PLACEMENTS), 30, 12)
    rows = torch.cat([policy.sample(state[i:i + 1], noise[i:i + 1]) for i in range(len(state))])
    torch.testing.assert_close(policy.sample(state, noise), rows, rtol=0, atol=1e-5)


def test_evaluate_batches_by_default_and_both_loops_see_the_same_noise(sim: BimanualSim) -> None:
    policy = head(RowByRow)
    one = evaluate(sim, ChunkPolicy(policy, 30, 50, seed=3), 4, ood=True, seed=11, time_limit_s=1.0, batched=False)
    calls_single = len(policy.seen)
    policy.seen = []
    chunker = ChunkPolicy(policy, 30, 50, seed=3)
    many = evaluate(sim, chunker, 4, ood=True, seed=11, time_limit_s=1.0)
    assert many == one and many.noise_scale == 1.0 and many.split == "ood"
    assert chunker.chunks_sampled == calls_single == len(policy.seen)
    assert episode_noise_seeds(3, 11, True, 4) != episode_noise_seeds(4, 11, True, 4)
    assert episode_noise_seeds(3, 11, True, 4) == episode_noise_seeds(3, 11, True, 6)[:4]


def test_a_camera_policy_is_evaluated_one_episode_at_a_time(sim: BimanualSim, caplog: pytest.LogCaptureFixture
                                                             ) -> None:
    torch.manual_seed(0)
    policy = FlowPolicy(PolicyConfig(state_dim=17, action_dim=12, horizon=30, hidden=16, depth=1,
                                     relative_actions=True, camera="top", image_size=(16, 16)))
    chunker = ChunkPolicy.for_sim(policy, sim, 30, (32, 32))
    with pytest.raises(ValueError, match="camera"):
        run_episodes(sim, chunker, PLACEMENTS[:1], 0.1, [0])
    with caplog.at_level("INFO", logger="flowpro_data.train.rollout"):
        res = evaluate(sim, chunker, 1, ood=False, seed=0, time_limit_s=0.1)
    assert res.n == 1 and "one episode at a time" in caplog.text
