"""The built-in bimanual simulator as a gymnasium environment, for FPO fine-tuning of flowpro-train policies.

One environment step is one chunk decision of a ``flowpro-train`` policy, played exactly as
``flowpro_data.train.rollout.ChunkPolicy`` plays it in the success evaluation: the action holds the first
``frames`` frames of a chunk (frames, 12) of joint-position targets (rad, recipe order, on the dataset's
frame grid of ``fps``); the simulator is commanded at its control rate (50 Hz) by linear interpolation
between frames, for n_execute / fps seconds (re-planning on the first control step at or after that time,
like ChunkPolicy). ``frames`` is n_execute + 1 when the chunk is longer than n_execute (the interpolation
towards the next frame uses it), else n_execute.

Observation: ``flowpro_data.train.rollout.policy_input``, the vector the trained policies take:
the 12 measured joint positions (rad), then, for policies trained with the environment state, the cube
features ``sim.scene.CUBE_FEATURE_NAMES`` (x, y, z in m, cos 4 yaw, sin 4 yaw).

Task reward (per decision step):

    r = success_bonus * [success] + shaping * (gamma * Phi(s') - Phi(s)),
    Phi(s) = -(|cube_xy - bin_xy| + 0.5 * [cube not held] * min_arm |p_ee - cube|)   (m)

``success`` is the simulator's task test (the cube at rest, released, inside the bin footprint); the
episode terminates there. The second term is potential-based shaping (Ng, Harada, Russell 1999): it
rewards progress of the cube towards the bin and, before the grasp, of the nearer gripper towards the
cube, and leaves the optimal policy unchanged when gamma equals the learner's discount. Episodes are
truncated at ``time_limit_s`` (25 s, flowpro-train's evaluation limit). Starts are
``sim.scene.sample_placement`` draws (in-distribution, or the wider ``ood`` range), the arms at home.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from flowpro_data.recipe import load_recipe
from flowpro_data.sim import scene
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.train.policy import FlowPolicy
from flowpro_data.train.rollout import policy_input

JOINTS = 12
FloatArray = np.ndarray


def sim_env_options(policy: FlowPolicy) -> dict[str, Any]:
    """Constructor options that make the environment play a checkpoint's chunks the way it was trained."""
    cfg = policy.cfg
    return {"n_execute": cfg.n_execute, "frames": min(cfg.n_execute + 1, cfg.horizon),
            "with_environment": cfg.state_dim > JOINTS}


class BimanualSimEnv(gym.Env[FloatArray, FloatArray]):
    """Pick the cube and drop it in the bin with two SO-101 arms (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(self, n_execute: int = 10, frames: int | None = None, with_environment: bool = True,
                 recipe: str = "sim_bimanual", time_limit_s: float = 25.0, ood: bool = False,
                 success_bonus: float = 1.0, shaping: float = 1.0, gamma: float = 0.99) -> None:
        frames = n_execute + 1 if frames is None else frames
        if n_execute < 1 or not n_execute <= frames <= n_execute + 1:
            raise ValueError(f"need n_execute >= 1 and frames in [n_execute, n_execute + 1], got {n_execute}, {frames}")
        self.recipe = load_recipe(recipe)
        self.sim = BimanualSim(self.recipe)
        if self.sim.n_joints != JOINTS:
            raise ValueError(f"recipe {recipe!r} has {self.sim.n_joints} joints; the environment expects {JOINTS}")
        self.fps = self.recipe.fps
        self.n_execute, self.frames, self.with_environment = n_execute, frames, with_environment
        self.time_limit_s, self.ood = time_limit_s, ood
        self.success_bonus, self.shaping, self.gamma = success_bonus, shaping, gamma
        lo, hi = self.sim.lower_rad.astype(np.float32), self.sim.upper_rad.astype(np.float32)
        self.action_space = spaces.Box(np.tile(lo, (frames, 1)), np.tile(hi, (frames, 1)), dtype=np.float32)
        if with_environment:
            lo_env = np.array([scene.TABLE_X_M[0], scene.TABLE_Y_M[0], 0.0, -1.0, -1.0], dtype=np.float32)
            hi_env = np.array([scene.TABLE_X_M[1], scene.TABLE_Y_M[1], 0.5, 1.0, 1.0], dtype=np.float32)
            lo, hi = np.concatenate([lo, lo_env]), np.concatenate([hi, hi_env])
        self.observation_space = spaces.Box(lo, hi, dtype=np.float32)
        self._potential = 0.0

    # ------------------------------------------------------------------------------------------ helpers
    def _obs(self) -> FloatArray:
        return policy_input(self.sim.observation(), self.with_environment)

    def potential(self) -> float:
        """Phi(s) of the module docstring (m, <= 0)."""
        cube = self.sim.cube.xyz_m
        phi = -float(np.hypot(cube[0] - scene.BIN_CENTER_XY_M[0], cube[1] - scene.BIN_CENTER_XY_M[1]))
        if self.sim.cube.held_by < 0:
            p_ee, _ = self.sim.ee_poses()
            phi -= 0.5 * float(np.linalg.norm(p_ee - cube, axis=1).min())
        return phi

    # ------------------------------------------------------------------------------------------ gymnasium
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[FloatArray, dict[str, Any]]:
        """Arms at home, the cube at a placement drawn from the environment's generator."""
        super().reset(seed=seed)
        placement = scene.sample_placement(self.np_random, self.ood)
        self.sim.reset(placement)
        self._potential = self.potential()
        return self._obs(), {"placement": placement, "is_success": False}

    def step(self, action: FloatArray) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        """Play ``frames`` chunk frames (frames, 12) for n_execute / fps seconds of control steps."""
        chunk = np.asarray(action, dtype=np.float64).reshape(self.frames, JOINTS)
        t0 = self.sim.t_s
        period = self.n_execute / self.fps - 1e-9
        success = False
        while True:
            elapsed = self.sim.t_s - t0
            if elapsed >= period or self.sim.t_s >= self.time_limit_s:
                break
            x = elapsed * self.fps
            j = min(int(x), self.frames - 1)
            k = min(j + 1, self.frames - 1)
            frac = min(x - j, 1.0)
            self.sim.step((1 - frac) * chunk[j] + frac * chunk[k])
            if self.sim.success():
                success = True
                break
        phi = self.potential()
        reward = self.success_bonus * success + self.shaping * (self.gamma * phi - self._potential)
        self._potential = phi
        truncated = not success and self.sim.t_s >= self.time_limit_s
        return self._obs(), float(reward), success, truncated, {"is_success": success}
