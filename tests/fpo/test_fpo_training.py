"""The harness with both algorithms: the first ratio is exactly 1, EMA, and short runs that learn."""

from __future__ import annotations

import pytest
import torch

from flowpro_data.fpo.envs import build_agent
from flowpro_data.fpo.fpo import FlowAgent, FpoArgs
from flowpro_data.fpo.gridworld import TwoWallsGridWorld
from flowpro_data.fpo.harness import HarnessArgs, Trainer, evaluate, make_vector_env
from flowpro_data.fpo.ppo import PpoArgs


def trainer(algo: str, fpo: FpoArgs | None = None, seed: int = 0, **harness: int) -> Trainer:
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    h = HarnessArgs(**{"total_steps": 8192, "num_envs": 8, "rollout_steps": 128, "epochs": 4, "minibatches": 4,
                       "seed": seed, **harness})
    agent, critic = build_agent(algo, TwoWallsGridWorld(), fpo or FpoArgs(n_samples=8), PpoArgs(), g)
    return Trainer(agent, critic, make_vector_env(TwoWallsGridWorld, h.num_envs), h, g)


@pytest.mark.parametrize("ratio", ["mean", "per_sample"])
def test_fpo_ratio_is_exactly_one_before_the_first_update(ratio: str) -> None:
    tr = trainer("fpo", FpoArgs(n_samples=16, ratio=ratio), num_envs=3, rollout_steps=20, minibatches=3)
    buf, _, _ = tr.rollout()
    obs, actions, extras = buf.flat()
    assert set(extras) == {"t", "eps"} and extras["t"].shape == (60, 16) and extras["eps"].shape == (60, 16, 1, 2)
    minibatches = list(torch.tensor_split(torch.randperm(60), 3))
    extras = tr.agent.prepare(obs, actions, extras, minibatches)
    assert extras["l_old"].shape == (60, 16) and bool((extras["l_old"] > 0).all())
    for mb in minibatches:
        r = tr.agent.ratio(obs[mb], actions[mb], {k: v[mb] for k, v in extras.items()})
        assert r.shape == (len(mb), 1 if ratio == "mean" else 16)
        assert torch.equal(r, torch.ones_like(r))  # exactly, not approximately
    # ... and inside the real update, at every iteration (before the first step of each)
    for _ in range(2):
        record = tr.iterate()
        assert record["ratio_dev_first"] == 0.0
        assert record["ratio_max"] > 1.0  # later minibatches do move the policy


def test_ppo_ratio_is_exactly_one_before_the_first_update() -> None:
    tr = trainer("ppo", num_envs=3, rollout_steps=20, minibatches=3)
    for _ in range(2):
        record = tr.iterate()
        assert record["ratio_dev_first"] == 0.0 and record["ratio_max"] > 1.0


def test_ratio_is_not_one_when_the_stored_draws_are_replaced() -> None:
    """The check above can fail: fresh (t, eps) draws (a known mistake) give ratios away from 1."""
    tr = trainer("fpo", FpoArgs(n_samples=16, ratio="per_sample"), num_envs=3, rollout_steps=20)
    buf, _, _ = tr.rollout()
    obs, actions, extras = buf.flat()
    extras = tr.agent.prepare(obs, actions, extras, [torch.arange(60)])
    fresh = {**extras, "t": torch.rand(60, 16), "eps": torch.randn(60, 16, 1, 2)}
    assert (tr.agent.ratio(obs, actions, fresh) - 1).abs().max().item() > 0.1


def test_ema_tracks_the_weights_and_is_what_evaluation_uses() -> None:
    g = torch.Generator().manual_seed(0)
    agent, _ = build_agent("fpo", TwoWallsGridWorld(), FpoArgs(n_samples=4, ema_decay=0.9), PpoArgs(), g)
    assert isinstance(agent, FlowAgent) and agent.ema is not None
    before = [p.detach().clone() for p in agent.ema.parameters()]
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.add_(1.0)
    agent.after_step()
    for b, p_ema, p in zip(before, agent.ema.parameters(), agent.actor.parameters(), strict=True):
        torch.testing.assert_close(p_ema, 0.9 * b + 0.1 * p)
    obs = torch.zeros(2, 2)
    zero = torch.zeros(2, 1, 2)
    torch.testing.assert_close(agent.act_eval(obs, deterministic=True), agent.ema.sample(obs, noise=zero)[:, 0])
    assert not torch.allclose(agent.act_eval(obs, deterministic=True), agent.actor.sample(obs, noise=zero)[:, 0])


def test_short_gridworld_fpo_run_improves_its_return() -> None:
    tr = trainer("fpo", FpoArgs(n_samples=8), seed=0)
    before = evaluate(tr.agent, TwoWallsGridWorld, 100, seed=123)
    records = [tr.iterate() for _ in range(tr.args.iterations)]
    after = evaluate(tr.agent, TwoWallsGridWorld, 100, seed=123)
    assert records[-1]["env_steps"] == 8192
    # A random flow policy reaches a goal row in about 60 % of episodes; 8k steps of FPO take it near 100 %.
    assert before.summary()["eval_success_rate"] < 0.75
    assert after.summary()["eval_success_rate"] >= 0.9
    assert after.summary()["eval_return"] > before.summary()["eval_return"] + 5


def test_ppo_smoke() -> None:
    tr = trainer("ppo", seed=1)
    records = [tr.iterate() for _ in range(tr.args.iterations)]
    for key in ("policy_loss", "value_loss", "approx_kl", "clip_frac", "steps_per_s"):
        assert all(torch.isfinite(torch.tensor(r[key])) for r in records), key
    assert records[0]["std"] == pytest.approx(0.5**0.5)  # the fixed std of the GridWorld baseline
    assert records[-1]["std"] == records[0]["std"]
    assert evaluate(tr.agent, TwoWallsGridWorld, 100, seed=123).summary()["eval_success_rate"] >= 0.9


def test_critic_warmup_leaves_the_policy_alone() -> None:
    tr = trainer("fpo", critic_warmup=1, num_envs=2, rollout_steps=32, minibatches=2, epochs=2)
    actor0 = [p.detach().clone() for p in tr.agent.actor.parameters()]
    critic0 = [p.detach().clone() for p in tr.critic.parameters()]
    tr.iterate()
    assert all(torch.equal(a, b) for a, b in zip(actor0, tr.agent.actor.parameters(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(critic0, tr.critic.parameters(), strict=True))
    tr.iterate()
    assert not all(torch.equal(a, b) for a, b in zip(actor0, tr.agent.actor.parameters(), strict=True))
