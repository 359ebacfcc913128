"""The scripted human operator: spots the policy's failures and teleoperates the corrections.

The operator watches the policy (with a human reaction delay), and when it goes wrong stops it,
rewinds the robot by a rollback Delta drawn uniformly from ``rollback_s``, resets the scene and
teleoperates the right motion from exactly that state. Teleoperation is the scripted agent with
the true aim, a slower, per-correction pace and a shaky hand: low-pass filtered gaussian noise
on the EE targets, larger in gross moves than in the fine ones near the cube and the bin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from flowpro_data.sim import motion, scene
from flowpro_data.sim.physics import BimanualSim, Observation
from flowpro_data.sim.policy import ScriptedAgent

TeleopGoal = Literal["grasp", "place", "full"]


@dataclass(frozen=True)
class OperatorParams:
    """How the scripted operator behaves (times in s, distances in m)."""

    rollback_s: tuple[float, float] = (0.5, 2.0)
    """Range of the rollback Delta (uniform); bounded by the current control segment's start."""
    reaction_s: tuple[float, float] = (0.15, 0.45)
    """Delay between a failure becoming visible and the intervention."""
    scene_reset_s: tuple[float, float] = (0.6, 1.2)
    """Time the operator takes to put the cube back after the rewind."""
    settle_tol_rad: float = 2e-4
    settle_min_s: float = 0.3
    settle_max_s: float = 2.0
    speed_scale: tuple[float, float] = (0.7, 0.95)
    """Teleoperation pace relative to the policy, drawn per correction (or per expert episode)."""
    noise_sigma_m: tuple[float, float] = (0.004, 0.0015)
    """Hand tremor std per axis: (gross moves, fine moves near the cube or bin)."""
    noise_cutoff_hz: float = 1.0
    teleop_timeout_s: float = 12.0
    max_interventions: int = 5
    off_target_m: float = 0.025
    """A gripper this far (horizontally) from the cube while low over the table is clearly off."""
    near_table_z_m: float = 0.06


def cube_in_or_falling_into_bin(obs: Observation) -> bool:
    """The task is solved or about to be: the cube is free and over the bin's footprint.

    A released cube falls straight down (physics), so a free cube over the footprint is either resting
    in the bin (``BimanualSim.success``) or falling into it.
    """
    return obs.cube_held_by < 0 and scene.in_bin_footprint(obs.cube_xyz_m[:2])


def detect_failure(sim: BimanualSim, obs: Observation, was_held: bool, prm: OperatorParams) -> str | None:
    """What the operator would call a failure in this observation, or None.

    - a gripper closed past the cube's width without holding it (closed on air);
    - a gripper low over the table but clearly beside the cube (aiming off);
    - the cube let go outside the bin after having been held in this segment.

    Never once the cube rests in or falls into the bin: an arm lingering by the bin, or a gripper
    closing again after the release, is no failure of a solved task (a correction from there would
    label the chunk that solved it as the rejected one).
    """
    if obs.cube_held_by >= 0 or cube_in_or_falling_into_bin(obs):
        return None
    cube = obs.cube_xyz_m
    for i, gi in enumerate(sim.gripper_index):
        if obs.q_rad[gi] < sim.params.gripper_contact_rad - 0.05:
            return f"{sim.arms[i].name} gripper closed without the cube"
        p = obs.p_world_ee[i]
        d = float(np.hypot(p[0] - cube[0], p[1] - cube[1]))
        if p[2] < prm.near_table_z_m and prm.off_target_m < d < 0.12:
            return f"{sim.arms[i].name} gripper {d * 100:.1f} cm off the cube"
    if was_held and not scene.in_bin_footprint(cube[:2]):
        return "cube released outside the bin"
    return None


class FailureMonitor:
    """The operator's eyes: a failure becomes an intervention after a random reaction delay."""

    def __init__(self, sim: BimanualSim, params: OperatorParams, rng: np.random.Generator) -> None:
        self.sim = sim
        self.params = params
        self.rng = rng
        self.reset()

    def reset(self, cube_held: bool = False) -> None:
        """Start watching a new control segment."""
        self._was_held = cube_held
        self._fire_at_s: float | None = None
        self.reason: str | None = None

    def update(self, obs: Observation) -> bool:
        """True when the operator intervenes at this control step (never while the cube is in or falling
        into the bin; a failure awaiting the reaction delay is dropped then)."""
        if obs.cube_held_by >= 0:
            self._was_held = True
        if cube_in_or_falling_into_bin(obs):  # solved meanwhile: a failure seen before is moot
            self._fire_at_s = None
            self.reason = None
            return False
        if self._fire_at_s is None:
            reason = detect_failure(self.sim, obs, self._was_held, self.params)
            if reason is not None:
                self.reason = reason
                self._fire_at_s = obs.t_s + float(self.rng.uniform(*self.params.reaction_s))
            return False
        return obs.t_s >= self._fire_at_s


class Teleoperator(ScriptedAgent):
    """The operator's hands: correct aim, slower pace, smooth tremor; ``finished`` ends a correction.

    Goals: ``grasp`` ends once the cube is held and lifted; ``place`` once it rests in the bin and
    the gripper has risen above the release height; ``full`` (expert demonstrations) never ends
    by itself.
    """

    def __init__(self, sim: BimanualSim, params: OperatorParams, rng: np.random.Generator,
                 goal: TeleopGoal) -> None:
        noise = motion.SmoothNoise(rng, params.noise_cutoff_hz, sim.params.control_hz)
        super().__init__(sim, speed_scale=float(rng.uniform(*params.speed_scale)), noise=noise,
                         noise_sigma_m=params.noise_sigma_m)
        self.goal = goal
        self._placing_arm: int | None = None

    def act(self, observation: Observation) -> np.ndarray:
        if observation.cube_held_by >= 0:
            self._placing_arm = observation.cube_held_by
        return super().act(observation)

    def finished(self, obs: Observation) -> bool:
        if self.goal == "grasp":
            held = obs.cube_held_by
            return held >= 0 and float(obs.p_world_ee[held][2]) >= motion.LIFT_Z_M - 0.015
        if self.goal == "place":
            arm = self._placing_arm
            return (arm is not None and obs.cube_held_by < 0 and obs.cube_resting
                    and scene.in_bin_footprint(obs.cube_xyz_m[:2])
                    and float(obs.p_world_ee[arm][2]) >= motion.RELEASE_Z_M + 0.03)
        return False


def teleop_goal(obs: Observation) -> TeleopGoal:
    """What a correction from this state has to do: place a held cube, else grasp it."""
    return "place" if obs.cube_held_by >= 0 else "grasp"
