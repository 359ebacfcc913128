"""The PPO objective both algorithms optimise; they differ only in how the ratio is computed.

PPO (Schulman et al. 2017, eq. 7): L_clip = E[min(r A, clip(r, 1 - c, 1 + c) A)], maximised. FPO
(McAllister et al. 2025) keeps this objective and replaces the likelihood ratio by exp(L_cfm(old) -
L_cfm(new)) (``flowpro_data.fpo.fpo``).
"""

from __future__ import annotations

import torch
from torch import Tensor


def clipped_surrogate_loss(ratio: Tensor, advantages: Tensor, clip: float) -> Tensor:
    """-E[min(r A, clip(r, 1 - clip, 1 + clip) A)] for ratios (B, K) and advantages (B,).

    K is 1 for a ratio per action (PPO, FPO averaged over its N draws) and N for FPO++'s one ratio per
    (t, eps) draw; the action's advantage is shared by its K ratios, and the mean runs over B and K.
    """
    adv = advantages[:, None]
    return -torch.minimum(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv).mean()


def value_loss(values: Tensor, returns: Tensor) -> Tensor:
    """1/2 E[(V(s) - R)^2] against the GAE value targets, (B,) each."""
    return 0.5 * (values - returns).pow(2).mean()


def ratio_stats(ratio: Tensor, clip: float) -> dict[str, float]:
    """Diagnostics of a batch of ratios: mean, max, the share outside [1 - clip, 1 + clip], and the
    approximate KL E[(r - 1) - log r] (Schulman's k3 estimator, zero when every ratio is 1)."""
    r = ratio.detach()
    return {"ratio_mean": float(r.mean()), "ratio_max": float(r.max()),
            "clip_frac": float(((r - 1.0).abs() > clip).float().mean()),
            "approx_kl": float(((r - 1.0) - r.clamp_min(1e-12).log()).mean())}
