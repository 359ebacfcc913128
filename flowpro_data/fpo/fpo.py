"""Flow Policy Optimization (FPO; McAllister et al., arXiv 2507.21053; FPO++, arXiv 2602.02481).

The policy is ``flowpro_data.train.policy.FlowPolicy``, the same flow-matching head ``flowpro-train``
trains (reused, not copied). An action chunk (H, A) is sampled by integrating the velocity field from
noise with forward Euler. For each action, N pairs (t, eps) are drawn at rollout time and stored; the CFM
losses l_i = ||v(a_t_i, t_i | s) - (a - eps_i)||^2 on them (``FlowPolicy.chunk_losses``) stand in for
-log pi(a | s), and the PPO ratio becomes exp(L_old - L_new) (FPO; docs/method.md), in two variants:

- ``ratio="mean"`` (the GridWorld reference): each difference l_old,i - l_new,i is clamped to
  [-diff_clamp, diff_clamp], the N differences are averaged, the mean is clamped to
  [-log_ratio_clamp, log_ratio_clamp], then exponentiated: one ratio per action. With both bounds equal
  (3 and 3 in the reference) the second clamp never binds; it matters only with a tighter second bound.
- ``ratio="per_sample"`` (FPO++): one ratio per draw, exp(min(l_old,i, loss_cap) - min(l_new,i, loss_cap))
  capped at ratio_cap (losses capped at 20, ratio at 10), each in the clipped surrogate with the action's
  advantage.

Also from FPO++: an exponential moving average of the actor's weights (``ema_decay`` > 0) and zero initial
noise at evaluation (``eval_zero_noise``). Rollouts always use the trained weights, so the behaviour
policy the ratio refers to is the policy being optimised; the EMA copy is only evaluated and saved.

Why L_old is computed after the rollout: the stored (t, eps) draws and the stored action fully determine
it, and the weights do not change during a rollout, so computing it once over the batch is the same
number as computing it at every step, in one pass instead of T small ones. It is computed on exactly the
minibatches the first update epoch will use, so the first ratio of every iteration is exactly 1 (the
harness logs its largest deviation as ``ratio_dev_first``; other implementations are reported to fail
this check, e.g. through float differences between a per-step and a batched forward pass).
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import torch
from torch import Tensor, nn

from flowpro_data.errors import UsageError
from flowpro_data.train.checkpoint import save_checkpoint
from flowpro_data.train.policy import FlowPolicy

Ratio = Literal["mean", "per_sample"]
RATIOS: tuple[str, ...] = get_args(Ratio)


@dataclass(frozen=True)
class FpoArgs:
    """FPO settings (defaults: the GridWorld reference; FPO++ values in the docstrings)."""

    n_samples: int = 50
    """N, (t, eps) draws stored per action (GridWorld reference 50; MuJoCo Playground 8; FPO++ 16)."""
    ratio: Ratio = "mean"
    """'mean': average the clamped loss differences over N, then exp (GridWorld reference);
    'per_sample': one capped ratio per draw (FPO++)."""
    diff_clamp: float = 3.0
    """'mean': each per-draw difference l_old - l_new is clamped to [-diff_clamp, diff_clamp]."""
    log_ratio_clamp: float = 3.0
    """'mean': the averaged difference is clamped again to [-log_ratio_clamp, log_ratio_clamp] before exp."""
    loss_cap: float = 20.0
    """'per_sample': CFM losses are capped at this value (FPO++: 20)."""
    ratio_cap: float = 10.0
    """'per_sample': each ratio is capped at this value (FPO++: 10)."""
    hidden: int = 64
    """Width of the FlowPolicy built from scratch (ignored with --init, which brings its own)."""
    depth: int = 2
    """Hidden layers of the velocity network built from scratch (GridWorld reference: 64 -> 64)."""
    euler_steps: int = 10
    """Forward-Euler steps when sampling (the reference: 10); a checkpoint given with --init keeps its own."""
    ema_decay: float = 0.0
    """EMA of the actor's weights for evaluation and the saved policy (FPO++); 0 turns it off."""
    eval_zero_noise: bool = False
    """Evaluate from zero initial noise (FPO++), i.e. the flow's deterministic 'mode' action."""

    def __post_init__(self) -> None:
        problems = []
        if self.ratio not in RATIOS:
            problems.append(f"ratio {self.ratio!r} (valid: {', '.join(RATIOS)})")
        for k in ("n_samples", "hidden", "depth", "euler_steps"):
            if getattr(self, k) < 1:
                problems.append(f"{k} must be >= 1, got {getattr(self, k)}")
        for k in ("diff_clamp", "log_ratio_clamp", "loss_cap", "ratio_cap"):
            if not getattr(self, k) > 0:
                problems.append(f"{k} must be > 0, got {getattr(self, k)}")
        if not 0.0 <= self.ema_decay < 1.0:
            problems.append(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if problems:
            raise UsageError("FpoArgs: " + "; ".join(problems))


def fpo_ratio_mean(l_old: Tensor, l_new: Tensor, diff_clamp: float, log_ratio_clamp: float) -> Tensor:
    """GridWorld-reference ratio (B, 1) from CFM losses (B, N): exp(clamp(mean_i clamp(l_old,i - l_new,i)))."""
    diff = (l_old - l_new).clamp(-diff_clamp, diff_clamp).mean(dim=1, keepdim=True)
    return diff.clamp(-log_ratio_clamp, log_ratio_clamp).exp()


def fpo_ratio_per_sample(l_old: Tensor, l_new: Tensor, loss_cap: float, ratio_cap: float) -> Tensor:
    """FPO++ ratios (B, N): exp(min(l_old, cap) - min(l_new, cap)), each capped at ratio_cap."""
    return (l_old.clamp(max=loss_cap) - l_new.clamp(max=loss_cap)).exp().clamp(max=ratio_cap)


class FlowAgent:
    """The FPO side of the harness's Agent protocol (``flowpro_data.fpo.harness.Agent``).

    Stored actions are whole chunks flattened to (E, H * A) in environment units: the behaviour policy
    sampled the whole chunk and the CFM loss is over the whole chunk, so the ratio is that of the chunk,
    including frames the environment never plays. The environment gets the frames its action space holds.
    """

    name = "fpo"

    def __init__(self, policy: FlowPolicy, args: FpoArgs, action_shape: tuple[int, ...],
                 generator: torch.Generator) -> None:
        self.actor = policy
        self.args = args
        self.action_shape = action_shape
        self.generator = generator
        self.ema = copy.deepcopy(policy).requires_grad_(False) if args.ema_decay > 0 else None
        cfg = policy.cfg
        self.chunk_shape = (cfg.horizon, cfg.action_dim)
        # (A,): one action per step (horizon-1 policies); (F, A): the first F frames of each chunk.
        self.frames = action_shape[0] if len(action_shape) == 2 else 1
        if action_shape[-1] != cfg.action_dim or len(action_shape) > 2 or self.frames > cfg.horizon:
            raise ValueError(f"the environment's action shape {action_shape} is neither (action_dim,) nor "
                             f"(frames <= horizon, action_dim) for the policy's chunk {self.chunk_shape}")

    # ------------------------------------------------------------------------------------------ acting
    def _env_action(self, chunk: Tensor) -> Tensor:
        return chunk[:, : self.frames].reshape(chunk.shape[0], *self.action_shape)

    def act(self, obs: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """Sample chunks from fresh noise; draw and return the N (t, eps) pairs to store with them."""
        E, (H, A), N = obs.shape[0], self.chunk_shape, self.args.n_samples
        noise = torch.randn(E, H, A, generator=self.generator)
        chunk = self.actor.sample(obs, noise=noise)  # (E, H, A), environment units
        t = torch.rand(E, N, generator=self.generator)
        eps = torch.randn(E, N, H, A, generator=self.generator)
        return chunk.flatten(1), self._env_action(chunk), {"t": t, "eps": eps}

    def act_eval(self, obs: Tensor, deterministic: bool) -> Tensor:
        """The evaluation policy (EMA weights when enabled), from zero noise when ``deterministic`` or
        eval_zero_noise, else from fresh noise."""
        policy = self.ema if self.ema is not None else self.actor
        E, (H, A) = obs.shape[0], self.chunk_shape
        zero = deterministic or self.args.eval_zero_noise
        noise = torch.zeros(E, H, A) if zero else torch.randn(E, H, A, generator=self.generator)
        return self._env_action(policy.sample(obs, noise=noise))

    # ------------------------------------------------------------------------------------------ ratio
    def cfm_losses(self, obs: Tensor, actions: Tensor, extras: dict[str, Tensor]) -> Tensor:
        """Per-draw CFM losses (B, N) of stored actions (B, H * A) on their stored (t, eps)."""
        chunk = self.actor.normalize_actions(actions.view(-1, *self.chunk_shape), obs)
        return self.actor.chunk_losses(self.actor.encode(obs), chunk, extras["t"], extras["eps"])

    def prepare(self, obs: Tensor, actions: Tensor, extras: dict[str, Tensor], minibatches: list[Tensor]
                ) -> dict[str, Tensor]:
        """Adds L_old ("l_old", (B, N)) under the rollout's weights, on the first epoch's minibatches."""
        l_old = torch.zeros(obs.shape[0], self.args.n_samples)
        with torch.no_grad():
            for mb in minibatches:
                l_old[mb] = self.cfm_losses(obs[mb], actions[mb], {k: v[mb] for k, v in extras.items()})
        return {**extras, "l_old": l_old}

    def ratio(self, obs: Tensor, actions: Tensor, extras: dict[str, Tensor]) -> Tensor:
        """(B, 1) for ratio='mean', (B, N) for ratio='per_sample'."""
        l_new = self.cfm_losses(obs, actions, extras)
        a = self.args
        if a.ratio == "mean":
            return fpo_ratio_mean(extras["l_old"], l_new, a.diff_clamp, a.log_ratio_clamp)
        return fpo_ratio_per_sample(extras["l_old"], l_new, a.loss_cap, a.ratio_cap)

    # ------------------------------------------------------------------------------------------ training
    def parameters(self) -> Iterator[nn.Parameter]:
        return self.actor.parameters()

    @torch.no_grad()
    def after_step(self) -> None:
        """EMA update: theta_ema <- d * theta_ema + (1 - d) * theta (buffers are copied)."""
        if self.ema is None:
            return
        d = self.args.ema_decay
        for p_ema, p in zip(self.ema.parameters(), self.actor.parameters(), strict=True):
            p_ema.lerp_(p, 1.0 - d)
        for b_ema, b in zip(self.ema.buffers(), self.actor.buffers(), strict=True):
            b_ema.copy_(b)

    def info(self) -> dict[str, float]:
        return {}

    def save_policy(self, path: Path, extra: dict[str, Any] | None = None) -> None:
        """``path/`` as a flowpro checkpoint (``flowpro_data.train.checkpoint``) of the evaluation policy:
        the EMA weights when enabled, else the trained ones. flowpro-train's tools and --init load it."""
        save_checkpoint(self.ema if self.ema is not None else self.actor, path, extra)
