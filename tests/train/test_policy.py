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
    assert losses.shape == (4, 3)
    torch.manual_seed(0)
    a = policy.sample(s)
    assert a.shape == (4, 30, 12)
    zero = policy.sample(s, noise=torch.zeros(4, 30, 12))
    assert torch.allclose(zero, policy.sample(s, noise=torch.zeros(4, 30, 12)))  # deterministic given the noise


def _linear_field(c: float, mean: float = 0.0, std: float = 1.0) -> FlowPolicy:
    """A policy whose velocity is v(a_t, t | s) = c * a_t: the MLP's output layer zeroed, the skip path c * I."""
    cfg = PolicyConfig(state_dim=1, action_dim=1, horizon=2, hidden=8, depth=1, n_execute=1)
    policy = FlowPolicy(cfg, action_mean=torch.tensor([mean]), action_std=torch.tensor([std]))
    with torch.no_grad():
        out = policy.velocity_net[-1]
        assert isinstance(out, torch.nn.Linear)
        out.weight.zero_()
        out.bias.zero_()
        policy.skip.weight.copy_(c * torch.eye(2))
    return policy


def test_chunk_losses_of_a_known_field_by_hand() -> None:
    # v = 2 a_t, chunk a = (1, 2), eps = (0, 1), so u = a - eps = (1, 1).
    # t = 0.5: a_t = (0.5, 1.5), v = (1, 3), (v - u)^2 = (0, 4), mean 2.
    # t = 0:   a_t = eps = (0, 1), v = (0, 2), (v - u)^2 = (1, 1), mean 1.
    # t = 1:   a_t = a = (1, 2), v = (2, 4), (v - u)^2 = (1, 9), mean 5.
    policy = _linear_field(2.0)
    cond = policy.encode(torch.zeros(1, 1))
    chunk = torch.tensor([[[1.0], [2.0]]])
    eps = torch.tensor([[0.0], [1.0]]).expand(1, 3, 2, 1)
    losses = policy.chunk_losses(cond, chunk, torch.tensor([[0.5, 0.0, 1.0]]), eps)
    torch.testing.assert_close(losses, torch.tensor([[2.0, 1.0, 5.0]]))


def test_sampling_integrates_a_known_field_with_forward_euler() -> None:
    # v = c a: each of n Euler steps multiplies a by (1 + c / n); the result is unnormalised with mean, std.
    policy = _linear_field(0.5, mean=1.0, std=2.0)
    noise = torch.tensor([[[1.0], [-2.0]]])
    n = policy.cfg.euler_steps
    a = policy.sample(torch.zeros(1, 1), noise=noise)
    torch.testing.assert_close(a, noise * (1 + 0.5 / n) ** n * 2.0 + 1.0)
    torch.testing.assert_close(policy.sample(torch.zeros(1, 1), noise=noise, steps=1), noise * 1.5 * 2.0 + 1.0)


def test_normalisation_round_trip() -> None:
    cfg = PolicyConfig(state_dim=2, action_dim=3, horizon=4, hidden=8, depth=1, n_execute=2)
    policy = FlowPolicy(cfg, action_mean=torch.tensor([1.0, -2.0, 0.5]), action_std=torch.tensor([0.1, 2.0, 1.0]))
    x = torch.randn(5, 4, 3)
    assert torch.allclose(policy.unnormalize_actions(policy.normalize_actions(x)), x, atol=1e-6)
