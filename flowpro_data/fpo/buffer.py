"""The rollout buffer shared by FPO and PPO, and generalised advantage estimation (GAE).

A rollout is T vector steps of E environments, stored time-major: (T, E, ...). ``dones[t]`` marks that
the episode of an environment ended at step t (terminated or truncated). A truncated episode did not
really end, so the harness adds gamma * V(final observation) to its last reward before GAE (the usual
time-limit bootstrap); after that, both kinds of ending cut the advantage recursion the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor


def compute_gae(rewards: Tensor, values: Tensor, dones: Tensor, next_value: Tensor, gamma: float, lam: float
                ) -> tuple[Tensor, Tensor]:
    """Advantages and value targets (both (T, E)) by GAE (Schulman et al. 2016, eq. 16).

    rewards, values (T, E) float; dones (T, E) bool; next_value (E,) = V(s_T), the value of the observation
    after the last step. With delta_t = r_t + gamma * V(s_{t+1}) * (1 - done_t) - V(s_t):
    A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1}, and the value target is A_t + V(s_t).
    """
    T = rewards.shape[0]
    not_done = (~dones).to(rewards.dtype)
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(T)):
        v_next = next_value if t == T - 1 else values[t + 1]
        delta = rewards[t] + gamma * v_next * not_done[t] - values[t]
        last = delta + gamma * lam * not_done[t] * last
        advantages[t] = last
    return advantages, advantages + values


@dataclass
class RolloutBuffer:
    """T x E transitions; ``extras`` holds what an algorithm stores per action for its ratio.

    PPO stores the old log-probability ("logp", (T, E)); FPO the (t, eps) draws ("t" (T, E, N),
    "eps" (T, E, N, 1, A)) and, once the rollout is complete, their CFM losses ("l_old", (T, E, N)).
    """

    obs: Tensor
    """(T, E, S) observations the actions were taken in."""
    actions: Tensor
    """(T, E, A) the policy's actions in environment units, before clipping to the action space."""
    rewards: Tensor
    """(T, E) rewards times the reward scale, with the truncation bootstrap added."""
    dones: Tensor
    """(T, E) bool: the episode ended at this step."""
    values: Tensor
    """(T, E) critic values V(obs)."""
    extras: dict[str, Tensor] = field(default_factory=dict)

    @classmethod
    def empty(cls, T: int, E: int, obs_dim: int, action_dim: int) -> RolloutBuffer:
        return cls(torch.zeros(T, E, obs_dim), torch.zeros(T, E, action_dim), torch.zeros(T, E),
                   torch.zeros(T, E, dtype=torch.bool), torch.zeros(T, E))

    def store(self, t: int, obs: Tensor, actions: Tensor, values: Tensor, extras: dict[str, Tensor]) -> None:
        """Write step t's inputs (rewards and dones follow once the environments have stepped)."""
        self.obs[t], self.actions[t], self.values[t] = obs, actions, values
        T = self.obs.shape[0]
        for k, v in extras.items():
            if k not in self.extras:
                self.extras[k] = torch.zeros(T, *v.shape, dtype=v.dtype)
            self.extras[k][t] = v

    def flat(self) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """obs (T*E, S), actions (T*E, A) and extras with the first two axes merged."""
        return (self.obs.flatten(0, 1), self.actions.flatten(0, 1),
                {k: v.flatten(0, 1) for k, v in self.extras.items()})
