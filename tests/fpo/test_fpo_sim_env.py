"""The bimanual simulator as a gymnasium environment: the trained policies' observation, ChunkPolicy's
playback of chunks, the documented reward, success and the time limit; and flowpro-fpo --env sim."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from flowpro_data.fpo.cli import main
from flowpro_data.fpo.sim_env import BimanualSimEnv, sim_env_options
from flowpro_data.sim import scene
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.train.checkpoint import save_checkpoint
from flowpro_data.train.policy import FlowPolicy, PolicyConfig
from flowpro_data.train.rollout import ChunkPolicy, policy_input


def tiny_policy(with_environment: bool = True) -> FlowPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig(state_dim=17 if with_environment else 12, action_dim=12, horizon=6, n_execute=4, hidden=32,
                       depth=2, relative_actions=True)
    return FlowPolicy(cfg, action_std=torch.full((12,), 0.05))


@pytest.mark.parametrize("with_environment", [True, False])
def test_observation_is_the_trained_policies_input(with_environment: bool) -> None:
    env = BimanualSimEnv(**sim_env_options(tiny_policy(with_environment)))
    obs, info = env.reset(seed=3)
    assert obs.shape == ((17,) if with_environment else (12,)) and env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs, policy_input(env.sim.observation(), with_environment))
    assert env.action_space.shape == (5, 12)  # n_execute + 1 frames of a 6-frame chunk
    assert isinstance(info["placement"], scene.Placement)


def test_chunks_play_back_exactly_as_chunk_policy_plays_them() -> None:
    policy = tiny_policy()
    env = BimanualSimEnv(**sim_env_options(policy))
    obs, info = env.reset(seed=5)
    gen = torch.Generator().manual_seed(11)
    for _ in range(4):
        noise = torch.randn(1, 6, 12, generator=gen)
        chunk = policy.sample(torch.from_numpy(obs)[None], noise=noise)[0, :5].numpy()
        obs, *_ = env.step(chunk)
    # the same episode through flowpro-train's ChunkPolicy (same noise stream), control step by control step
    sim = BimanualSim()
    sim.reset(info["placement"])
    chunker = ChunkPolicy(policy, fps=env.fps, control_hz=sim.params.control_hz, seed=11)
    while chunker.chunks_sampled < 5:
        o = sim.observation()
        target = chunker.act(o)
        if chunker.chunks_sampled == 5:
            break
        sim.step(target)
    assert sim.t_s == pytest.approx(env.sim.t_s)
    np.testing.assert_array_equal(sim.q_rad, env.sim.q_rad)


def test_shaping_is_potential_based_and_the_time_limit_truncates() -> None:
    env = BimanualSimEnv(n_execute=4, frames=5, time_limit_s=1.0, gamma=1.0)
    env.reset(seed=1)
    phi0 = env.potential()
    hold = np.tile(env.sim.q_home_rad.astype(np.float32), (5, 1))
    hold[:, 0] += 0.3  # swing the left shoulder: the EE moves, the cube does not
    total, steps, truncated, terminated = 0.0, 0, False, False
    while not (truncated or terminated):
        _, r, terminated, truncated, info = env.step(hold)
        total += r
        steps += 1
    assert truncated and not terminated and info["is_success"] is False
    assert env.sim.t_s == pytest.approx(1.0) and steps == 8  # 7 decisions of 0.14 s (7 control steps), then 0.02 s
    assert total == pytest.approx(env.potential() - phi0, abs=1e-12)  # with gamma = 1 the shaping telescopes
    assert env.potential() != phi0


def test_success_terminates_with_the_bonus() -> None:
    env = BimanualSimEnv(n_execute=4, frames=5, shaping=0.0, success_bonus=1.0)
    env.reset(seed=0)
    T = np.eye(4)
    T[:3, 3] = [scene.BIN_CENTER_XY_M[0], scene.BIN_CENTER_XY_M[1], 0.1]  # released above the bin: it falls in
    env.sim.restore_scene(scene.CubeState(T_world_cube=T))
    _, r, terminated, truncated, info = env.step(np.tile(env.sim.q_home_rad.astype(np.float32), (5, 1)))
    assert (r, terminated, truncated, info["is_success"]) == (1.0, True, False, True)


def test_flowpro_fpo_sim_fine_tunes_a_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = save_checkpoint(tiny_policy(), tmp_path / "sft")
    assert main(["--env", "sim", "--out", str(tmp_path / "x"), "-q"]) == 2
    assert capsys.readouterr().err.strip() == ("flowpro-fpo: error: --env sim fine-tunes a flowpro-train checkpoint: "
                                               "use --algo fpo --init CKPT")
    out = tmp_path / "fpo"
    assert main(["--env", "sim", "--init", str(ckpt), "--out", str(out), "--total-steps", "32", "--num-envs", "2",
                 "--rollout-steps", "16", "--minibatches", "2", "--epochs", "1", "--eval-every", "0",
                 "--eval-episodes", "2", "--sim-time-limit-s", "2", "-q"]) == 0
    recs = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert recs[0]["kind"] == "train" and recs[0]["ratio_dev_first"] == 0.0 and recs[0]["episodes"] >= 2
    assert recs[-1]["kind"] == "eval" and recs[-1]["eval_success_rate"] == 0.0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["env_options"] == {"time_limit_s": 2.0}
    from flowpro_data.train.checkpoint import load_checkpoint

    tuned, _ = load_checkpoint(out / "final" / "policy")
    assert tuned.cfg == tiny_policy().cfg
