"""The compact flow policy: shapes, normalisation, sampling and config checks."""

from __future__ import annotations

import pytest
import torch

from flowpro_data.train.policy import FlowPolicy, PolicyConfig


def test_config_reports_every_problem() -> None:
    with pytest.raises(ValueError, match="hidden must be >= 1, got 0; n_execute \\(40\\) cannot exceed horizon"):
        PolicyConfig(state_dim=3, action_dim=2, horizon=30, hidden=0, n_execute=40)


def test_chunk_losses_and_sampling_shapes() -> None:
    cfg = PolicyConfig(state_dim=12, action_dim=12, horizon=30, hidden=32, depth=2)
    policy = FlowPolicy(cfg, action_mean=torch.full((12,), 0.5), action_std=torch.full((12,), 2.0))
    s = torch.randn(4, 12)
    cond = policy.encode(s)
    losses = policy.chunk_losses(cond, torch.randn(4, 30, 12), torch.rand(4, 3), torch.randn(4, 3, 30, 12))
    assert losses.shape == (4, 3) and (losses >= 0).all()
    torch.manual_seed(0)
    a = policy.sample(s)
    assert a.shape == (4, 30, 12)
    zero = policy.sample(s, noise=torch.zeros(4, 30, 12))
    assert torch.allclose(zero, policy.sample(s, noise=torch.zeros(4, 30, 12)))  # deterministic given the noise


def test_normalisation_round_trip() -> None:
    cfg = PolicyConfig(state_dim=2, action_dim=3, horizon=4, hidden=8, depth=1, n_execute=2)
    policy = FlowPolicy(cfg, action_mean=torch.tensor([1.0, -2.0, 0.5]), action_std=torch.tensor([0.1, 2.0, 1.0]))
    x = torch.randn(5, 4, 3)
    assert torch.allclose(policy.unnormalize_actions(policy.normalize_actions(x)), x, atol=1e-6)
