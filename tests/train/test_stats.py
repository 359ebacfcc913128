"""The one-sided Cochran-Mantel-Haenszel test against hand-computed values and its symmetries."""

from __future__ import annotations

import math

import pytest

from flowpro_data.train.stats import cmh_one_sided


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
