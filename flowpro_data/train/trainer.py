"""Train one round: batch-mixed tuples, cached reference losses, AdamW with warm-up and cosine decay.

One trainer serves every method (``objective.METHODS``); they differ only in the loss. Per tuple, K
(t, eps) draws are made once for the round and stored, the frozen reference's losses on them are cached,
and the policy is evaluated on the same draws, so an RPRO step costs about one policy pass over the chosen
and the rejected chunks (one for identical tuples).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from flowpro_data.console import progress
from flowpro_data.errors import FlowproError
from flowpro_data.pairs.mixing import BUFFERS, BatchMixSampler, MixSchedule
from flowpro_data.train.objective import METHODS, LossWeights, TupleBatch, method_loss, reference_losses
from flowpro_data.train.policy import FlowPolicy


class TrainingDivergedError(FlowproError):
    """The loss or the gradients became NaN/inf; the policy holds the last good weights."""


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training round (``flowpro-train`` fills it from the recipe and the command line)."""

    method: str = "rpro"
    steps: int = 1000
    batch_size: int = 20
    """Global batch (the paper: 20)."""
    lr: float = 3e-4
    lr_final: float = 7.5e-5
    """Cosine decay ends here (the paper decays 1e-5 -> 2.5e-6, a factor 4; a head trained from scratch
    needs a larger lr than a pre-trained pi0)."""
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    k_draws: int = 4
    """(t, eps) draws per tuple, shared by chosen, rejected, policy and reference (not published for RPRO)."""
    weights: LossWeights = field(default_factory=LossWeights)
    seed: int = 0

    def __post_init__(self) -> None:
        problems = []
        if self.method not in METHODS:
            problems.append(f"method {self.method!r} (valid: {', '.join(METHODS)})")
        for name in ("steps", "batch_size", "k_draws"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.lr_final <= self.lr:
            problems.append(f"need 0 < lr_final <= lr, got lr={self.lr}, lr_final={self.lr_final}")
        if self.warmup_steps < 0 or self.grad_clip <= 0:
            problems.append(f"warmup_steps >= 0 and grad_clip > 0 required, got {self.warmup_steps}, {self.grad_clip}")
        if problems:
            raise ValueError("TrainConfig: " + "; ".join(problems))


@dataclass(frozen=True)
class TupleSet:
    """Training tuples in dataset units: state (N, S), chosen/rejected (N, H, A), identical (N,) bool."""

    state: Tensor
    chosen: Tensor
    rejected: Tensor
    identical: Tensor

    def __len__(self) -> int:
        return int(self.state.shape[0])


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to lr, then cosine decay to lr_final at the last step."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(cfg.steps - cfg.warmup_steps, 1)
    progress_frac = min((step - cfg.warmup_steps) / span, 1.0)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * progress_frac))


@dataclass
class RoundResult:
    losses: list[float]
    r_w: list[float]
    r_l: list[float]


def train_round(policy: FlowPolicy, reference: FlowPolicy | None, buffers: Mapping[str, TupleSet], round_k: int,
                cfg: TrainConfig, schedule: MixSchedule | None = None, metrics_path: Path | None = None
                ) -> RoundResult:
    """Optimise ``policy`` for cfg.steps steps on batch-mixed tuples of ``buffers`` (BUFFERS names)."""
    unknown = sorted(set(buffers) - set(BUFFERS))
    if unknown:
        raise ValueError(f"unknown buffer(s) {unknown}; valid: {', '.join(BUFFERS)}")
    if cfg.method in ("dpo", "dpo_sft", "pro", "rpro") and reference is None:
        raise ValueError(f"method {cfg.method} needs a reference policy")
    order = [b for b in BUFFERS if b in buffers and len(buffers[b])]
    data = TupleSet(*(torch.cat([getattr(buffers[b], f) for b in order]) for f in ("state", "chosen", "rejected",
                                                                                     "identical")))
    g = torch.Generator().manual_seed(cfg.seed)
    N, H, A = data.chosen.shape
    t = torch.rand(N, cfg.k_draws, generator=g)
    eps = torch.randn(N, cfg.k_draws, H, A, generator=g)
    chosen_n = policy.normalize_actions(data.chosen)
    rejected_n = policy.normalize_actions(data.rejected)
    if reference is not None:
        ref_w, ref_l = reference_losses(reference, data.state, chosen_n, rejected_n, data.identical, t, eps)
    else:
        ref_w = ref_l = torch.zeros(N)
    sampler = BatchMixSampler({b: len(buffers[b]) for b in order}, cfg.batch_size, max(round_k, 1), cfg.steps,
                              schedule=schedule, seed=cfg.seed)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    result = RoundResult([], [], [])
    good = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    metrics = open(metrics_path, "a") if metrics_path is not None else None  # noqa: SIM115
    try:
        for step, idx in enumerate(progress(sampler, desc=f"round {round_k} {cfg.method}", total=cfg.steps,
                                            unit="step")):
            ix = torch.as_tensor(idx)
            batch = TupleBatch(data.state[ix], chosen_n[ix], rejected_n[ix], data.identical[ix], t[ix], eps[ix],
                               ref_w[ix], ref_l[ix])
            for group in opt.param_groups:
                group["lr"] = lr_at(step, cfg)
            out = method_loss(policy, batch, cfg.method, cfg.weights)
            opt.zero_grad(set_to_none=True)
            out.loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
            if not (torch.isfinite(out.loss) and torch.isfinite(grad_norm)):
                policy.load_state_dict(good)
                raise TrainingDivergedError(f"round {round_k}, {cfg.method}: the loss or gradient became "
                                            f"{float(out.loss)} / {float(grad_norm)} at step {step}; the policy "
                                            "keeps the weights of the last good step")
            opt.step()
            if step % 50 == 0:
                good = {k: v.detach().clone() for k, v in policy.state_dict().items()}
            result.losses.append(float(out.loss))
            pref = ~batch.identical
            if out.r_w is not None and bool(pref.any()):
                result.r_w.append(float(out.r_w[pref].mean()))
                result.r_l.append(float(out.r_l[pref].mean()))  # type: ignore[index]
            if metrics is not None:
                record = {"round": round_k, "step": step, "method": cfg.method, "loss": result.losses[-1],
                          "l_w": float(out.l_w.mean()), "lr": lr_at(step, cfg), "grad_norm": float(grad_norm)}
                if out.r_w is not None and bool(pref.any()):
                    record |= {"r_w": result.r_w[-1], "r_l": result.r_l[-1]}
                metrics.write(json.dumps(record) + "\n")
    finally:
        if metrics is not None:
            metrics.close()
    return result


def config_json(cfg: TrainConfig) -> str:
    return json.dumps(asdict(cfg), indent=1)
