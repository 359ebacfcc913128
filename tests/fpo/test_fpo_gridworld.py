"""The GridWorld (two_walls) dynamics: goal rows, rewards, truncation at 100 steps, action rounding."""

from __future__ import annotations

import numpy as np
import pytest

from flowpro_data.fpo.gridworld import GOAL_REWARD, MAX_STEPS, SADDLE_ROW, TwoWallsGridWorld, goal_of_row


def at(x: int, y: int) -> TwoWallsGridWorld:
    env = TwoWallsGridWorld()
    env.reset(seed=0, options={"start": (x, y)})
    return env


def test_spaces_and_observation_scaling() -> None:
    env = at(0, 2)
    assert env.observation_space.shape == (2,) and env.action_space.shape == (2,)
    assert np.array_equal(env.action_space.low, [-1, -1]) and np.array_equal(env.action_space.high, [1, 1])
    obs, info = env.reset(options={"start": (24, 12)})
    np.testing.assert_allclose(obs, [1.0, 0.0])
    assert obs.dtype == np.float32 and info["goal"] is None
    obs, _ = env.reset(options={"start": (6, 18)})
    np.testing.assert_allclose(obs, [-0.5, 0.5])


@pytest.mark.parametrize(("start", "action", "goal"), [((5, 2), (0.0, -1.0), "low"), ((5, 22), (0.0, 1.0), "high"),
                                                      ((0, 2), (-1.0, -0.9), "low")])
def test_reaching_a_goal_row_rewards_and_terminates(start: tuple[int, int], action: tuple[float, float],
                                                    goal: str) -> None:
    env = at(*start)
    _, reward, terminated, truncated, info = env.step(np.array(action))
    assert (reward, terminated, truncated) == (GOAL_REWARD, True, False)
    assert info["goal"] == goal and info["is_success"] is True
    assert [goal_of_row(y) for y in (0, 1, 2, 22, 23, 24)] == ["low", "low", None, None, "high", "high"]


def test_other_steps_give_nothing_and_truncate_at_100() -> None:
    env = at(3, SADDLE_ROW)
    for k in range(1, MAX_STEPS + 1):
        _, reward, terminated, truncated, _ = env.step(np.array([1.0, 0.0]))  # along the row, into the wall
        assert reward == 0.0 and not terminated
        assert truncated == (k == MAX_STEPS)
    assert tuple(env.cell) == (24, SADDLE_ROW)  # moves off the grid leave the agent on the border


@pytest.mark.parametrize(("action", "move"), [((0.49, -0.49), (0, 0)), ((0.51, -0.51), (1, -1)),
                                              ((0.5, -0.5), (0, 0)), ((1.5, -1.7), (1, -1)), ((7.0, 0.0), (1, 0))])
def test_actions_are_clipped_then_rounded(action: tuple[float, float], move: tuple[int, int]) -> None:
    env = at(12, 12)
    env.step(np.array(action, dtype=np.float32))
    assert tuple(env.cell) == (12 + move[0], 12 + move[1])


def test_starts_are_uniform_over_non_goal_cells() -> None:
    env = TwoWallsGridWorld()
    cells = np.array([env.reset(seed=s)[1]["cell"] for s in range(3000)])
    assert cells[:, 1].min() == 2 and cells[:, 1].max() == 22 and cells[:, 0].min() == 0 and cells[:, 0].max() == 24
    counts = np.bincount(cells[:, 1], minlength=25)[2:23]
    assert counts.min() > 3000 / 21 * 0.6 and counts.max() < 3000 / 21 * 1.4
    saddle = TwoWallsGridWorld(start_row=SADDLE_ROW)
    assert {int(saddle.reset(seed=s)[1]["cell"][1]) for s in range(50)} == {SADDLE_ROW}


def test_bad_starts_are_refused() -> None:
    with pytest.raises(ValueError, match=r"start must be a non-goal cell \(x in 0..24, y in 2..22\), got \(3, 1\)"):
        TwoWallsGridWorld().reset(options={"start": (3, 1)})
    with pytest.raises(ValueError, match="start_row must be a non-goal row"):
        TwoWallsGridWorld(start_row=23)
