"""Pieces both algorithms share: observation/action scaling from the spaces, and the critic."""

from __future__ import annotations

import itertools

import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor, nn


def box_affine(space: spaces.Space) -> tuple[Tensor, Tensor]:
    """(mean, half-range) of a Box, so that (x - mean) / half_range maps its bounds to [-1, 1].

    Dimensions with an infinite or degenerate bound get mean 0 and scale 1 (left as they are).
    """
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"expected a 1-D Box space, got {space}")
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    finite = np.isfinite(low) & np.isfinite(high) & (high > low)
    mean = np.where(finite, (high + low) / 2, 0.0)
    half = np.where(finite, (high - low) / 2, 1.0)
    return torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(half, dtype=torch.float32)


def mlp(sizes: list[int], activation: type[nn.Module] = nn.Tanh) -> nn.Sequential:
    """Linear layers with ``activation`` between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


class Critic(nn.Module):
    """V(s): an MLP on the scaled observation (B, S) -> (B,)."""

    def __init__(self, obs_mean: Tensor, obs_scale: Tensor, hidden: int = 64, depth: int = 2) -> None:
        super().__init__()
        self.register_buffer("obs_mean", obs_mean.float().clone())
        self.register_buffer("obs_scale", obs_scale.float().clamp_min(1e-6).clone())
        self.net = mlp([obs_mean.numel(), *[hidden] * depth, 1])

    def forward(self, obs: Tensor) -> Tensor:
        return self.net((obs - self.obs_mean) / self.obs_scale).squeeze(-1)
