"""Losses as small pure functions over per-sample flow-matching losses (FlowPRO / RPRO, arXiv 2606.05468).

Notation: l(s, a) is the per-sample flow-matching loss E_{t,eps} ||v(a_t, t | s) - (a - eps)||^2, used as a
-log-likelihood proxy; ``l_w``/``l_l`` of the chosen/rejected chunk under the policy, ``ref_w``/``ref_l``
under the frozen reference, all evaluated on the same (t, eps) draws (Diffusion-DPO, Wallace et al. 2023).
Every function takes (B,) tensors and returns a scalar mean unless it says otherwise.
"""

from __future__ import annotations

from torch import Tensor
from torch.nn import functional as F  # noqa: N812 (the usual torch alias)


def flow_matching_loss(v_pred: Tensor, a: Tensor, eps: Tensor) -> Tensor:
    """Per-sample CFM loss ||v - (a - eps)||^2 averaged over the chunk's H x A entries: (...,) from (..., H, A).

    FlowPRO: l_theta(s, a) = E_{t,eps} ||v_theta(a_t, t | s) - u||^2 with u = a - eps. The mean (not the
    sum) over action entries keeps beta's scale independent of H and A.
    """
    return (v_pred - (a - eps)).pow(2).mean(dim=(-2, -1))


def implicit_reward(l_ref: Tensor, l_theta: Tensor, beta: float) -> Tensor:
    """r_theta(s, a) = (beta / 2) * (l_ref(s, a) - l_theta(s, a)): zero when the policy equals the reference."""
    return 0.5 * beta * (l_ref - l_theta)


def contrastive_term(r_w: Tensor, r_l: Tensor) -> Tensor:
    """-log sigmoid(r_w - r_l): the Flow-DPO loss (Liu et al. 2501.13918; Diffusion-DPO, Wallace et al. 2023).

    For identical pairs r_w and r_l are the same tensor values, so this term's gradient is exactly zero.
    """
    return -F.logsigmoid(r_w - r_l).mean()


def proximal_term(r: Tensor) -> Tensor:
    """-1/2 (log sigmoid(r) + log sigmoid(-r)), per reward; smallest (log 2) at r = 0, growing with |r|.

    Equals KL(Bern(1/2) || Bern(sigmoid(r))) + log 2 (Guo, Li, Chen, NeurIPS 2025, arXiv 2505.23316).
    Returns (B,) so callers can sum it over a_w and a_l.
    """
    return -0.5 * (F.logsigmoid(r) + F.logsigmoid(-r))


def pro_loss(r_w: Tensor, r_l: Tensor) -> Tensor:
    """L_PRO = -E[log sigmoid(r_w - r_l) + sum_{a in {w, l}} 1/2 (log sigmoid(r_a) + log sigmoid(-r_a))]."""
    return contrastive_term(r_w, r_l) + (proximal_term(r_w) + proximal_term(r_l)).mean()


def sft_loss(l_w: Tensor) -> Tensor:
    """Behaviour cloning on the chosen chunk: E[l_theta(s, a_w)]."""
    return l_w.mean()


def dpo_sft_loss(r_w: Tensor, r_l: Tensor, l_w: Tensor, lambda_sft: float) -> Tensor:
    """Flow-DPO plus an SFT term on the chosen chunk (the paper's DPO+SFT ablation)."""
    return contrastive_term(r_w, r_l) + lambda_sft * sft_loss(l_w)


def rpro_loss(r_w: Tensor, r_l: Tensor, l_w: Tensor, lambda_pro: float, lambda_sft: float) -> Tensor:
    """L_RPRO = lambda_PRO * L_PRO + lambda_SFT * E[l_theta(s, a_w)] (FlowPRO, arXiv 2606.05468)."""
    return lambda_pro * pro_loss(r_w, r_l) + lambda_sft * sft_loss(l_w)
