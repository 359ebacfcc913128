"""Resampling onto the frame grid: exact grid, interpolation, hold and nearest rules, gap runs."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flowpro_data.ingest.resample import (
    contiguous_runs,
    grid_times_ns,
    hold_index,
    interpolate_joints,
    nearest_index,
)

MS = 1_000_000


def test_grid_is_exact_in_integer_ns() -> None:
    t = grid_times_ns(10, 10 + 1_000_000_000, 30)
    assert len(t) == 31
    assert t[0] == 10 and t[-1] == 10 + 1_000_000_000
    assert np.all(np.diff(t) >= 33_333_333) and np.all(np.diff(t) <= 33_333_334)


def test_grid_empty_when_end_before_start() -> None:
    assert len(grid_times_ns(5, 4, 30)) == 0


def test_interpolation_is_linear_between_bracketing_samples() -> None:
    t_src = np.array([0, 10 * MS, 20 * MS], dtype=np.int64)
    q_src = np.array([[0.0], [1.0], [3.0]])
    q, ok = interpolate_joints(t_src, q_src, np.array([5 * MS, 15 * MS, 20 * MS]), tol_ns=8 * MS)
    assert ok.all()
    np.testing.assert_allclose(q[:, 0], [0.5, 2.0, 3.0])


def test_interpolation_gap_is_invalid() -> None:
    t_src = np.array([0, 200 * MS], dtype=np.int64)
    q_src = np.array([[0.0], [1.0]])
    _, ok = interpolate_joints(t_src, q_src, np.array([0, 100 * MS, 200 * MS]), tol_ns=50 * MS)
    assert ok.tolist() == [True, False, True]


def test_hold_never_uses_a_command_from_before_the_segment() -> None:
    t_src = np.array([0, 20 * MS, 40 * MS], dtype=np.int64)
    # segment starts at 30 ms: the command at 20 ms belongs to the rewind and is not used
    idx, ok = hold_index(t_src, np.array([30 * MS, 45 * MS]), tol_ns=15 * MS, lo_ns=30 * MS)
    assert idx.tolist() == [2, 2] and ok.tolist() == [True, True]
    idx, ok = hold_index(t_src, np.array([50 * MS]), tol_ns=5 * MS, lo_ns=0)
    assert not ok[0]


def test_nearest_respects_window() -> None:
    t_src = np.array([0, 33 * MS, 66 * MS], dtype=np.int64)
    idx, ok = nearest_index(t_src, np.array([30 * MS, 70 * MS]), 10 * MS, lo_ns=40 * MS)
    assert idx.tolist() == [2, 2] and ok.tolist() == [False, True]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 10_000), min_size=1, max_size=40, unique=True),
       st.lists(st.integers(-100, 10_100), min_size=1, max_size=40), st.integers(0, 500))
def test_nearest_matches_brute_force(src: list[int], query: list[int], tol: int) -> None:
    t_src = np.array(sorted(src), dtype=np.int64)
    t_q = np.array(query, dtype=np.int64)
    idx, ok = nearest_index(t_src, t_q, tol)
    for i, t in enumerate(t_q):
        d = np.abs(t_src - t)
        assert d[idx[i]] == d.min()
        assert ok[i] == (d.min() <= tol)


@given(st.lists(st.booleans(), max_size=60))
def test_runs_cover_exactly_the_true_entries(mask: list[bool]) -> None:
    arr = np.array(mask, dtype=bool)
    covered = np.zeros(len(arr), dtype=bool)
    for a, b in contiguous_runs(arr):
        assert a < b and arr[a:b].all()
        assert a == 0 or not arr[a - 1]
        assert b == len(arr) or not arr[b]
        covered[a:b] = True
    assert (covered == arr).all()
