"""GAE against a hand-computed example; the clipped surrogate's clipping; both FPO ratio variants."""

from __future__ import annotations

import math

import pytest
import torch

from flowpro_data.fpo.buffer import compute_gae
from flowpro_data.fpo.fpo import fpo_ratio_mean, fpo_ratio_per_sample
from flowpro_data.fpo.surrogate import clipped_surrogate_loss, ratio_stats


def test_gae_matches_a_hand_computed_example() -> None:
    # One environment, T = 4, the episode ends after step 1 (index 1); gamma 0.9, lambda 0.5.
    r = torch.tensor([[1.0], [2.0], [0.0], [3.0]], dtype=torch.float64)
    v = torch.tensor([[0.5], [1.0], [2.0], [-1.0]], dtype=torch.float64)
    d = torch.tensor([[False], [True], [False], [False]])
    v_last = torch.tensor([4.0], dtype=torch.float64)
    adv, ret = compute_gae(r, v, d, v_last, gamma=0.9, lam=0.5)
    # deltas: t3 = 3 + 0.9*4 - (-1) = 7.6; t2 = 0 + 0.9*(-1) - 2 = -2.9; t1 = 2 + 0 - 1 = 1 (done);
    # t0 = 1 + 0.9*1.0 - 0.5 = 1.4. Advantages: A3 = 7.6; A2 = -2.9 + 0.45*7.6 = 0.52; A1 = 1 (the episode
    # ended: nothing flows back across it); A0 = 1.4 + 0.45*1 = 1.85.
    expected = torch.tensor([[1.85], [1.0], [0.52], [7.6]], dtype=torch.float64)
    torch.testing.assert_close(adv, expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(ret, expected + v, rtol=0, atol=1e-12)


def test_gae_with_lambda_one_is_the_discounted_return_minus_value() -> None:
    g = torch.Generator().manual_seed(0)
    r, v = torch.randn(6, 3, generator=g, dtype=torch.float64), torch.randn(6, 3, generator=g, dtype=torch.float64)
    d = torch.zeros(6, 3, dtype=torch.bool)
    v_last = torch.randn(3, generator=g, dtype=torch.float64)
    adv, _ = compute_gae(r, v, d, v_last, gamma=0.8, lam=1.0)
    G = v_last.clone()
    for t in reversed(range(6)):
        G = r[t] + 0.8 * G
        torch.testing.assert_close(adv[t], G - v[t], rtol=0, atol=1e-12)


def test_surrogate_clips_only_where_the_ratio_moves_past_the_range_in_the_advantages_direction() -> None:
    clip = 0.2
    # rows: (A > 0, r above range) clipped; (A > 0, r below) not; (A < 0, r above) not; (A < 0, r below) clipped
    ratio = torch.tensor([[1.5], [0.5], [1.5], [0.5]], dtype=torch.float64, requires_grad=True)
    adv = torch.tensor([2.0, 2.0, -2.0, -2.0], dtype=torch.float64)
    loss = clipped_surrogate_loss(ratio, adv, clip)
    # objective per row: min(rA, clip(r)A) = 1.2*2, 0.5*2, 1.5*-2, 0.8*-2  -> loss = -mean
    assert loss.item() == pytest.approx(-(2.4 + 1.0 - 3.0 - 1.6) / 4)
    (grad,) = torch.autograd.grad(loss, ratio)
    assert grad.flatten().tolist() == [0.0, -0.5, 0.5, 0.0]


def test_surrogate_inside_the_range_is_the_plain_ratio_objective_and_shares_advantages_over_samples() -> None:
    ratio = torch.tensor([[1.0, 1.1, 0.9]], dtype=torch.float64, requires_grad=True)
    loss = clipped_surrogate_loss(ratio, torch.tensor([3.0], dtype=torch.float64), clip=0.2)
    assert loss.item() == pytest.approx(-3.0)
    (grad,) = torch.autograd.grad(loss, ratio)
    torch.testing.assert_close(grad, torch.full((1, 3), -1.0, dtype=torch.float64))


def test_ratio_stats() -> None:
    s = ratio_stats(torch.tensor([[1.0], [1.3], [0.9], [1.0]]), clip=0.2)
    assert s["clip_frac"] == 0.25 and s["ratio_max"] == pytest.approx(1.3)
    assert ratio_stats(torch.ones(5, 3), clip=0.2)["approx_kl"] == 0.0


def test_mean_ratio_clamps_each_difference_then_the_mean() -> None:
    l_old = torch.tensor([[10.0, 1.0, 1.0, 0.0]], dtype=torch.float64)
    l_new = torch.tensor([[0.0, 2.0, 1.0, 0.5]], dtype=torch.float64)
    # differences 10, -1, 0, -0.5 -> clamped 3, -1, 0, -0.5 -> mean 0.375
    r = fpo_ratio_mean(l_old, l_new, diff_clamp=3.0, log_ratio_clamp=3.0)
    assert r.shape == (1, 1) and float(r) == pytest.approx(math.exp(0.375))
    assert float(fpo_ratio_mean(l_old, l_new, 3.0, log_ratio_clamp=0.1)) == pytest.approx(math.exp(0.1))
    assert float(fpo_ratio_mean(l_new * 0 + 9, l_new * 0, 3.0, 3.0)) == pytest.approx(math.exp(3.0))


def test_per_sample_ratio_caps_losses_and_ratios() -> None:
    l_old = torch.tensor([[25.0, 5.0, 1.0, 1.0]], dtype=torch.float64)
    l_new = torch.tensor([[22.0, 0.0, 1.5, 1.0]], dtype=torch.float64, requires_grad=True)
    r = fpo_ratio_per_sample(l_old, l_new, loss_cap=20.0, ratio_cap=10.0)
    # both losses above the cap -> 1; exp(5) > 10 -> 10; exp(-0.5); exp(0) = 1
    torch.testing.assert_close(r, torch.tensor([[1.0, 10.0, math.exp(-0.5), 1.0]], dtype=torch.float64))
    (grad,) = torch.autograd.grad(r.sum(), l_new)
    assert grad[0, 0] == 0.0 and grad[0, 1] == 0.0  # capped: no gradient
    assert float(grad[0, 2]) == pytest.approx(-math.exp(-0.5))
