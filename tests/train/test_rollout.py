"""ChunkPolicy: a 30-fps chunk played at the 50-Hz control rate, re-planned every n_execute frames."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from flowpro_data.recipe import load_recipe
from flowpro_data.sim import scene
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.train.policy import FlowPolicy, PolicyConfig
from flowpro_data.train.rollout import ChunkPolicy, evaluate, policy_input


def test_playback_interpolates_the_chunk_and_replans_after_n_execute_frames() -> None:
    sim = BimanualSim(load_recipe("sim_bimanual"))
    obs = sim.reset(scene.Placement(0.2, 0.25, 0.1))
    torch.manual_seed(0)
    policy = FlowPolicy(PolicyConfig(state_dim=17, action_dim=12, horizon=30, hidden=32, depth=2, n_execute=10,
                                     relative_actions=True))
    chunker = ChunkPolicy(policy, fps=30, control_hz=50, noise_scale=0.0)
    first = chunker.act(obs)
    chunk = policy.sample(torch.from_numpy(policy_input(obs, True))[None], noise=torch.zeros(1, 30, 12))[0].numpy()
    np.testing.assert_allclose(first, chunk[0], atol=1e-6)
    later = chunker.act(dataclasses.replace(obs, t_s=obs.t_s + 1.5 / 30))  # halfway between frames 1 and 2
    np.testing.assert_allclose(later, 0.5 * (chunk[1] + chunk[2]), atol=1e-5)
    assert chunker.chunks_sampled == 1
    for k in range(50):  # one second at 50 Hz: chunks start at 0, 0.34 and 0.68 s (10 frames = 1/3 s each)
        chunker.act(dataclasses.replace(obs, t_s=obs.t_s + k / 50))
    assert chunker.chunks_sampled == 3


def test_policy_input_is_the_dataset_layout() -> None:
    sim = BimanualSim(load_recipe("sim_bimanual"))
    obs = sim.reset(scene.Placement(0.2, -0.25, 0.3))
    x = policy_input(obs, with_environment=True)
    np.testing.assert_allclose(x[:12], obs.q_rad, atol=1e-6)
    np.testing.assert_allclose(x[12:], scene.cube_features(obs.cube_xyz_m, obs.cube_yaw_rad), atol=1e-6)
    assert policy_input(obs, with_environment=False).shape == (12,)


def test_evaluation_uses_the_same_placements_for_every_policy() -> None:
    sim = BimanualSim(load_recipe("sim_bimanual"))
    seen: list[list[float]] = []

    class Recorder:
        """Holds the arms still and notes the cube position of every episode start."""

        def reset(self) -> None:
            self.first = True

        def act(self, o):  # type: ignore[no-untyped-def]
            if self.first:
                seen[-1].append(float(o.cube_xyz_m[0]))
                self.first = False
            return o.q_rad

    for _ in range(2):
        seen.append([])
        res = evaluate(sim, Recorder(), 3, ood=False, seed=5, time_limit_s=0.1)  # type: ignore[arg-type]
        assert res.successes == 0 and res.n == 3
    assert seen[0] == seen[1] and len(set(seen[0])) == 3


def test_the_noise_scale_scales_the_initial_noise() -> None:
    torch.manual_seed(0)
    policy = FlowPolicy(PolicyConfig(state_dim=17, action_dim=12, horizon=30, hidden=32, depth=2,
                                     relative_actions=True)).eval()
    s = torch.randn(64, 17)
    eps = torch.randn(64, 30, 12)
    torch.testing.assert_close(policy.sample(s, noise=eps, noise_scale=0.5), policy.sample(s, noise=0.5 * eps))
    mode = policy.sample(s, noise_scale=0.0)  # no noise given: the deterministic mode, a_0 = 0
    torch.testing.assert_close(mode, policy.sample(s, noise=torch.zeros(64, 30, 12)))
    torch.testing.assert_close(policy.sample(s, noise=eps, noise_scale=0.0), mode)
    spread = [float((policy.sample(s, noise=eps, noise_scale=k) - mode).std()) for k in (0.25, 1.0)]
    assert 0 < spread[0] < spread[1]
    chunker = ChunkPolicy(policy, fps=30, control_hz=50, noise_scale=0.0)
    obs = BimanualSim(load_recipe("sim_bimanual")).reset(scene.Placement(0.2, 0.25, 0.1))
    state = torch.from_numpy(policy_input(obs, True))[None]
    np.testing.assert_allclose(chunker.act(obs), policy.sample(state, noise_scale=0.0)[0, 0].numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="noise_scale"):
        ChunkPolicy(policy, fps=30, control_hz=50, noise_scale=-1.0)
