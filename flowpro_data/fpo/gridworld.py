"""The FPO GridWorld ("two_walls"), re-implemented from its description as a gymnasium environment.

As in FPO's code (docs/method.md): a 25 x 25 grid whose goal cells are the two bottom rows y in {0, 1} and the
two top rows y in {23, 24}. Reaching a goal gives +20 and ends the episode (terminated); every other step
gives 0; an episode is truncated after 100 steps. Starts are uniform over the non-goal cells, the
observation is (cell - 12) / 12 in [-1, 1]^2, and the 2-D continuous action is clipped to [-1, 1] and
rounded to a move in {-1, 0, 1}^2 (numpy's half-to-even rounding, so +-0.5 means "stay"). A move off the
grid leaves the agent on the border.

The saddle row y = 12 is equally far from both goal walls: an optimal policy started there may go either
way, which is what makes the GridWorld a test of multimodality (FPO is reported to keep both goal rows,
a unimodal Gaussian PPO policy to pick one). ``reset(options={"start": (x, y)})`` starts from a given cell
for that test; the goal row an episode ends in is in ``info["goal"]`` ("low", "high", or None).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

GRID_SIZE = 25
CENTER = GRID_SIZE // 2
"""12: the observation is (cell - CENTER) / CENTER, and the saddle row is y = CENTER."""
SADDLE_ROW = CENTER
LOW_GOAL_ROWS = (0, 1)
HIGH_GOAL_ROWS = (GRID_SIZE - 2, GRID_SIZE - 1)
GOAL_REWARD = 20.0
MAX_STEPS = 100

FloatArray = np.ndarray


def goal_of_row(y: int) -> str | None:
    """'low' for rows 0-1, 'high' for rows 23-24, None elsewhere."""
    if y in LOW_GOAL_ROWS:
        return "low"
    if y in HIGH_GOAL_ROWS:
        return "high"
    return None


class TwoWallsGridWorld(gym.Env[FloatArray, FloatArray]):
    """Grid world with goal rows at the bottom and the top wall (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(self, max_steps: int = MAX_STEPS, start_row: int | None = None) -> None:
        """``start_row`` restricts starts to one row (x uniform), e.g. SADDLE_ROW for the mode test."""
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if start_row is not None and not (0 <= start_row < GRID_SIZE and goal_of_row(start_row) is None):
            raise ValueError(f"start_row must be a non-goal row (2..22), got {start_row}")
        self.max_steps = max_steps
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        ys = [y for y in range(GRID_SIZE) if goal_of_row(y) is None] if start_row is None else [start_row]
        self._start_cells = np.array([(x, y) for y in ys for x in range(GRID_SIZE)], dtype=np.int64)  # (525 or 25, 2)
        self.cell = np.zeros(2, dtype=np.int64)
        self.steps = 0

    def _obs(self) -> FloatArray:
        return ((self.cell - CENTER) / CENTER).astype(np.float32)

    def _info(self) -> dict[str, Any]:
        goal = goal_of_row(int(self.cell[1]))
        return {"cell": self.cell.copy(), "goal": goal, "is_success": goal is not None}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[FloatArray, dict[str, Any]]:
        """Start on a uniformly drawn non-goal cell (of ``start_row`` if set), or on ``options["start"] = (x, y)``."""
        super().reset(seed=seed)
        start = (options or {}).get("start")
        if start is None:
            self.cell = self._start_cells[self.np_random.integers(len(self._start_cells))].copy()
        else:
            x, y = (int(v) for v in start)
            if not (0 <= x < GRID_SIZE and 0 <= y < GRID_SIZE) or goal_of_row(y) is not None:
                raise ValueError(f"start must be a non-goal cell (x in 0..24, y in 2..22), got {start}")
            self.cell = np.array([x, y], dtype=np.int64)
        self.steps = 0
        return self._obs(), self._info()

    def step(self, action: FloatArray) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        """Move by round(clip(action, -1, 1)); +20 and terminated on a goal row; truncated after max_steps."""
        move = np.round(np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)).astype(np.int64)
        self.cell = np.clip(self.cell + move, 0, GRID_SIZE - 1)
        self.steps += 1
        info = self._info()
        terminated = bool(info["is_success"])
        truncated = not terminated and self.steps >= self.max_steps
        return self._obs(), GOAL_REWARD if terminated else 0.0, terminated, truncated, info
