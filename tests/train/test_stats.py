"""The one-sided Cochran-Mantel-Haenszel test against hand-computed values and its symmetries."""

from __future__ import annotations

import math

import pytest

from flowpro_data.train.stats import cmh_one_sided, wilson_interval


def test_single_stratum_matches_the_hypergeometric_moments() -> None:
    # 10/10 vs 0/10: E[a] = 5, Var[a] = 10 * 10 * 10 * 10 / (20^2 * 19)
    z, p = cmh_one_sided([10], [10], [0], [10])
    assert z == pytest.approx(5 / math.sqrt(1e4 / (400 * 19)))
    assert p == pytest.approx(0.5 * math.erfc(z / math.sqrt(2)))


def test_equal_rates_give_z_zero_and_swapping_flips_the_sign() -> None:
    assert cmh_one_sided([5, 7], [10, 10], [5, 7], [10, 10]) == (0.0, 0.5)
    z_ab, p_ab = cmh_one_sided([8, 9, 7], [10, 10, 10], [4, 6, 5], [10, 10, 10])
    z_ba, p_ba = cmh_one_sided([4, 6, 5], [10, 10, 10], [8, 9, 7], [10, 10, 10])
    assert z_ab == pytest.approx(-z_ba) and z_ab > 0
    assert p_ab + p_ba == pytest.approx(1.0) and p_ab < 0.05


def test_strata_without_information_are_ignored() -> None:
    assert cmh_one_sided([10, 0], [10, 10], [10, 0], [10, 10]) == (0.0, 1.0)  # all succeed / all fail


def test_two_strata_by_hand() -> None:
    # stratum 1: A 3/4, B 1/4 -> N 8, m 4: E 2, Var 4*4*4*4 / (8^2 * 7) = 256/448
    # stratum 2: A 2/2, B 0/2 -> N 4, m 2: E 1, Var 2*2*2*2 / (4^2 * 3) = 16/48
    z, p = cmh_one_sided([3, 2], [4, 2], [1, 0], [4, 2])
    assert z == pytest.approx(((3 - 2) + (2 - 1)) / math.sqrt(256 / 448 + 16 / 48))
    assert z == pytest.approx(2.1026, abs=1e-4)
    assert p == pytest.approx(0.0178, abs=5e-4)  # 1 - Phi(2.10) from a normal table


def test_wilson_interval_by_hand() -> None:
    # 8 of 10, z = 1.96: (0.8 + 0.19208 -+ 1.96 sqrt(0.016 + 0.0096040)) / 1.38415 = (0.4902, 0.9433)
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo0, hi0 = wilson_interval(0, 10)  # z^2 / (n + z^2) = 3.8415 / 13.8415
    assert lo0 == 0.0 and hi0 == pytest.approx(3.8415 / 13.8415, abs=1e-4)
    lo1, hi1 = wilson_interval(10, 10)
    assert hi1 == pytest.approx(1.0) and lo1 == pytest.approx(1 - hi0, abs=1e-12)  # symmetric in successes <-> failures
    narrow = wilson_interval(80, 100)
    assert lo < narrow[0] < 0.8 < narrow[1] < hi  # 10x the trials: a narrower interval around the same rate


def test_wilson_interval_rejects_impossible_counts() -> None:
    with pytest.raises(ValueError):
        wilson_interval(11, 10)
    with pytest.raises(ValueError):
        wilson_interval(0, 0)
