"""One optimisation step's loss for every method, over a batch of tuples and cached reference losses.

Methods (``METHODS``): sft and dagger (behaviour cloning on the chosen chunk; DAgger's data are the
corrections), dpo (Flow-DPO), dpo_sft, pro (PRO without SFT) and rpro. Identical tuples (chosen ==
rejected) take one chunk pass: their rejected loss *is* the chosen loss tensor, so r_w == r_l exactly and
the contrastive gradient is exactly zero, as the paper requires.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import torch
from torch import Tensor

from flowpro_data.errors import UsageError
from flowpro_data.train.losses import contrastive_term, dpo_sft_loss, implicit_reward, pro_loss, rpro_loss
from flowpro_data.train.policy import FlowLossModel

Method = Literal["sft", "dagger", "dpo", "dpo_sft", "pro", "rpro"]
METHODS: tuple[str, ...] = get_args(Method)
PREFERENCE_METHODS = ("dpo", "dpo_sft", "pro", "rpro")


@dataclass(frozen=True)
class LossWeights:
    """beta and the lambdas (not published for RPRO: RESEARCH.md says sweep beta per method)."""

    beta: float = 10.0
    """Implicit-reward scale: r = (beta / 2) * (l_reference - l_policy). Not published and decides a lot: sweep it
    (bench/train/ablation.py does)."""
    lambda_pro: float = 1.0
    """Weight of the PRO term (rpro)."""
    lambda_sft: float = 1.0
    """Weight of the SFT term on the chosen chunk (rpro, dpo_sft)."""

    def __post_init__(self) -> None:
        if self.beta <= 0 or self.lambda_pro < 0 or self.lambda_sft < 0:
            raise UsageError(f"need beta > 0 and lambdas >= 0, got {self}")


@dataclass(frozen=True)
class TupleBatch:
    """B tuples: raw states (B, S), normalised chunks (B, H, A), identical mask (B,), the stored draws
    t (B, K) and eps (B, K, H, A), and the reference's losses of chosen/rejected on those draws (B,)."""

    state: Tensor
    chosen: Tensor
    rejected: Tensor
    identical: Tensor
    t: Tensor
    eps: Tensor
    ref_w: Tensor
    ref_l: Tensor
    images: Tensor | None = None
    """(B, 3, h, w) uint8 camera frames, for a policy that looks at a camera."""


@dataclass(frozen=True)
class StepOutput:
    loss: Tensor
    l_w: Tensor
    r_w: Tensor | None
    r_l: Tensor | None


def method_loss(model: FlowLossModel, batch: TupleBatch, method: str, w: LossWeights) -> StepOutput:
    """The training loss of ``method`` on ``batch`` (encoder once, one chunk pass for identical tuples)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    cond = model.encode(batch.state, batch.images)
    l_w = model.chunk_losses(cond, batch.chosen, batch.t, batch.eps).mean(1)
    if method in ("sft", "dagger"):
        return StepOutput(l_w.mean(), l_w, None, None)
    pref = ~batch.identical
    l_l = l_w
    if bool(pref.any()):
        idx = torch.nonzero(pref).squeeze(1)
        l_l_pref = model.chunk_losses(cond[idx], batch.rejected[idx], batch.t[idx], batch.eps[idx]).mean(1)
        l_l = l_w.index_put((idx,), l_l_pref)
    r_w = implicit_reward(batch.ref_w, l_w, w.beta)
    r_l = implicit_reward(batch.ref_l, l_l, w.beta)
    if method == "dpo":
        loss = contrastive_term(r_w, r_l)
    elif method == "dpo_sft":
        loss = dpo_sft_loss(r_w, r_l, l_w, w.lambda_sft)
    elif method == "pro":
        loss = pro_loss(r_w, r_l)
    else:
        loss = rpro_loss(r_w, r_l, l_w, w.lambda_pro, w.lambda_sft)
    return StepOutput(loss, l_w, r_w, r_l)


@torch.no_grad()
def reference_losses(ref: FlowLossModel, state: Tensor, chosen: Tensor, rejected: Tensor, identical: Tensor,
                     t: Tensor, eps: Tensor, batch_size: int = 512, images: Tensor | None = None
                     ) -> tuple[Tensor, Tensor]:
    """The frozen reference's l(s, a_w), l(s, a_l) for every tuple on its stored draws, computed once per
    round. Identical tuples get the same value for both, so their rewards cancel exactly."""
    ref_w = torch.empty(len(state))
    ref_l = torch.empty(len(state))
    for a in range(0, len(state), batch_size):
        sl = slice(a, a + batch_size)
        cond = ref.encode(state[sl], None if images is None else images[sl])
        ref_w[sl] = ref.chunk_losses(cond, chosen[sl], t[sl], eps[sl]).mean(1)
        ref_l[sl] = ref.chunk_losses(cond, rejected[sl], t[sl], eps[sl]).mean(1)
    ref_l = torch.where(identical, ref_w, ref_l)
    return ref_w, ref_l
