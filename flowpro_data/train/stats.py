"""The one-sided Cochran-Mantel-Haenszel test the paper uses to compare success rates across seeds.

Each seed is a stratum with a 2x2 table (method A successes / failures, method B successes / failures).
Under H0 (no difference within any stratum) the count of A's successes a_k is hypergeometric with
mean n_Ak m_k / N_k and variance n_Ak n_Bk m_k (N_k - m_k) / (N_k^2 (N_k - 1)); the statistic
Z = (sum a_k - sum E a_k) / sqrt(sum Var a_k) is standard normal for large counts, and the one-sided
p-value for "A succeeds more often than B" is 1 - Phi(Z). Bonferroni: multiply by the number of tests.

A success rate's confidence interval is Wilson's score interval (Wilson 1927; Brown, Cai and DasGupta 2001
recommend it over the normal approximation for small n and rates near 0 or 1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from scipy.stats import norm


def cmh_one_sided(a_success: Sequence[int], a_n: Sequence[int], b_success: Sequence[int], b_n: Sequence[int]
                  ) -> tuple[float, float]:
    """(Z, one-sided p) of "A's success rate > B's" over strata (no continuity correction)."""
    num = var = 0.0
    for sa, na, sb, nb in zip(a_success, a_n, b_success, b_n, strict=True):
        N = na + nb
        m = sa + sb
        if N < 2:
            continue
        num += sa - na * m / N
        var += na * nb * m * (N - m) / (N * N * (N - 1))
    if var == 0.0:
        return 0.0, 1.0 if num <= 0 else 0.0
    z = num / math.sqrt(var)
    return z, float(norm.sf(z))


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson's score interval (lo, hi) of a success rate from ``successes`` of ``n`` trials:
    (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), z the two-sided normal quantile."""
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n and n >= 1, got {successes} of {n}")
    z = float(norm.isf((1 - confidence) / 2))
    p = successes / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    denom = 1 + z * z / n
    return max(0.0, (centre - half) / denom), min(1.0, (centre + half) / denom)
