"""The step-level simulator: two arms with first-order joint servos and a graspable cube.

Kinematic, not dynamic: each joint follows its commanded position through a first-order lag
(time constant ``time_constant_s``), limited in velocity and position; the cube is rigidly
attached to an end effector while a closing gripper holds it, and falls straight down onto the
table or into the bin when released. There is no randomness here (the session adds the noise), so
the same commands give the same states.

Joint vectors are (12,) in the recipe's dataset order: the left arm's 5 joints and gripper, then
the right arm's; rad. ``step`` advances one control period (50 Hz, 4 physics ticks of 5 ms).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from flowpro_data.errors import RecipeError
from flowpro_data.kinematics import ArmModel, gripper_q_from_width, gripper_width
from flowpro_data.recipe import Recipe, load_recipe
from flowpro_data.sim import scene
from flowpro_data.sim.scene import CubeState, FloatArray, Placement

N_ARMS = 2
HOME_ARM_Q_RAD = (0.0, -1.0, 0.6, 1.5, 0.0)
"""The rest pose of an SO-101 (rad): the EE about 18 cm in front of the base, 11 cm up, tilted 27 deg."""
HOME_GRIP = 0.6
"""Normalised gripper opening at rest."""


@dataclass(frozen=True)
class PhysicsParams:
    """Rates and servo model of the simulator.

    The SO-101's STS3215 servos settle a step command in roughly 0.2-0.3 s; a first-order lag of
    65 ms (about 3 time constants to settle) and a 3 rad/s speed cap reproduce that.
    """

    physics_hz: int = 200
    control_hz: int = 50
    time_constant_s: float = 0.065
    max_velocity_rad_s: float = 3.0
    grasp_radius_xy_m: float = 0.018
    """The EE (jaw centre) must be this close to the cube centre horizontally for a grasp."""
    grasp_radius_z_m: float = 0.02
    gripper_contact_rad: float = 0.25
    """Gripper angle at which the jaws touch the 3 cm cube; a held cube blocks closing past it."""
    release_margin_rad: float = 0.08
    """Opening this far past contact releases the cube."""

    @property
    def dt_s(self) -> float:
        return 1.0 / self.physics_hz

    @property
    def ticks_per_control(self) -> int:
        return self.physics_hz // self.control_hz


@dataclass(frozen=True)
class Observation:
    """What a policy sees at one control step (privileged: the cube pose is exact).

    Attributes:
        t_s: time since ``reset`` (s).
        q_rad: (12,) joint positions, recipe order.
        qd_rad_s: (12,) joint velocities.
        p_world_ee: (2, 3) EE positions (m), left then right.
        R_world_ee: (2, 3, 3) EE orientations.
        gripper_width: (2,) normalised openings in [0, 1].
        cube_xyz_m, cube_yaw_rad: the cube's centre and yaw in the world frame.
        cube_held_by: 0 (left), 1 (right) or -1.
        cube_resting: the cube is neither held nor falling.
        images: camera name -> (H, W, 3) uint8 BGR, only when rendered on request.
    """

    t_s: float
    q_rad: FloatArray
    qd_rad_s: FloatArray
    p_world_ee: FloatArray
    R_world_ee: FloatArray
    gripper_width: FloatArray
    cube_xyz_m: FloatArray
    cube_yaw_rad: float
    cube_held_by: int
    cube_resting: bool
    images: Mapping[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class SimSnapshot:
    """Everything needed to put the simulator back into a state (the operator's rollback)."""

    tick: int
    q_rad: FloatArray
    qd_rad_s: FloatArray
    cube: CubeState


def check_recipe(recipe: Recipe) -> None:
    """The simulator needs two arms, each with a gripper joint; RecipeError otherwise."""
    if len(recipe.arms) != N_ARMS or any(a.gripper_joint is None for a in recipe.arms):
        found = ", ".join(f"{a.name} (gripper {a.gripper_joint})" for a in recipe.arms) or "none"
        raise RecipeError(f"recipe {recipe.name!r}: the simulator needs exactly 2 arms with a gripper joint; "
                          f"found: {found}")


def down_rotation(yaw_rad: float) -> FloatArray:
    """(3, 3) EE orientation pointing straight down (z_ee = -z_world), x_ee = -(cos yaw, sin yaw, 0).

    For the SO-101 ``gripper_frame_link`` yaw equal to the azimuth of the EE seen from the arm's
    base is the natural, unrolled wrist.
    """
    z = np.array([0.0, 0.0, -1.0])
    x = np.array([-np.cos(yaw_rad), -np.sin(yaw_rad), 0.0])
    return np.stack([x, np.cross(z, x), z], axis=1)


class BimanualSim:
    """Two arms of a recipe on a table with a cube and a bin.

    Use ``reset(placement)``, then ``step(q_target)`` once per control period (or ``tick`` per
    physics step); ``observation()`` reads the state. ``snapshot``/``restore`` save and restore it.
    """

    def __init__(self, recipe: Recipe | None = None, params: PhysicsParams | None = None) -> None:
        self.recipe = recipe if recipe is not None else load_recipe()
        check_recipe(self.recipe)
        self.params = params or PhysicsParams()
        self.arms: tuple[ArmModel, ...] = tuple(ArmModel(a) for a in self.recipe.arms)
        names = self.recipe.joint_names
        assert names is not None
        self.joint_names: tuple[str, ...] = names
        offsets = np.cumsum([0] + [a.n_joints + 1 for a in self.arms])
        self.arm_slices = tuple(slice(int(o), int(o) + a.n_joints) for o, a in zip(offsets, self.arms, strict=False))
        self.gripper_index = tuple(int(o) + a.n_joints for o, a in zip(offsets, self.arms, strict=False))
        n = int(offsets[-1])
        self.lower_rad = np.empty(n)
        self.upper_rad = np.empty(n)
        self.velocity_limit_rad_s = np.empty(n)
        for arm, sl, gi in zip(self.arms, self.arm_slices, self.gripper_index, strict=True):
            self.lower_rad[sl], self.upper_rad[sl] = arm.lower_rad, arm.upper_rad
            self.lower_rad[gi], self.upper_rad[gi] = arm.gripper_limits_rad
            self.velocity_limit_rad_s[sl] = np.minimum(arm.velocity_limit_rad_s, self.params.max_velocity_rad_s)
            self.velocity_limit_rad_s[gi] = min(arm.gripper_velocity_limit_rad_s, self.params.max_velocity_rad_s)
        self.q_home_rad = self._home_configuration()
        self.p_home_ee = np.stack([a.ee_pose(self.q_home_rad[sl])[0] for a, sl in zip(self.arms, self.arm_slices,
                                                                                         strict=True)])
        self.tick_count = 0
        self.q_rad = self.q_home_rad.copy()
        self.qd_rad_s = np.zeros(n)
        self.cube = CubeState.resting(Placement(0.2, 0.2, 0.0))
        self.interaction_enabled = True
        """When False (the operator's rewind) the grippers neither grasp nor release."""
        self._version = 0
        self._ee_cache: tuple[int, FloatArray, FloatArray] | None = None

    # ------------------------------------------------------------------------------ set-up
    def _home_configuration(self) -> FloatArray:
        """Both arms at ``HOME_ARM_Q_RAD`` (clipped into their limits), grippers at ``HOME_GRIP``."""
        q = np.zeros(len(self.lower_rad))
        for arm, sl, gi in zip(self.arms, self.arm_slices, self.gripper_index, strict=True):
            home = np.zeros(arm.n_joints)
            k = min(arm.n_joints, len(HOME_ARM_Q_RAD))
            home[:k] = HOME_ARM_Q_RAD[:k]
            q[sl] = arm.clip(home)
            q[gi] = float(gripper_q_from_width(arm, HOME_GRIP))
        return q

    @property
    def state_version(self) -> int:
        """Changes whenever the joints may have changed (tick, reset, restore): a key for caches."""
        return self._version

    @property
    def n_joints(self) -> int:
        return len(self.lower_rad)

    @property
    def t_s(self) -> float:
        return self.tick_count * self.params.dt_s

    def reset(self, placement: Placement, q_rad: FloatArray | None = None) -> Observation:
        """Arms at home (or ``q_rad``), at rest; the cube resting at ``placement``; time zero."""
        self.tick_count = 0
        self.q_rad = np.clip(self.q_home_rad if q_rad is None else np.asarray(q_rad, dtype=np.float64),
                             self.lower_rad, self.upper_rad).copy()
        self.qd_rad_s = np.zeros(self.n_joints)
        self.cube = CubeState.resting(placement)
        self.interaction_enabled = True
        self._version += 1
        return self.observation()

    def reset_to_state(self, q_rad: FloatArray, cube_xyz_m: FloatArray, cube_yaw_rad: float, held_by: int = -1,
                       qd_rad_s: FloatArray | None = None) -> Observation:
        """Put the simulator into a recorded state M; time zero, interaction on.

        Args:
            q_rad: (12,) joint positions, recipe order (clipped into the limits).
            cube_xyz_m, cube_yaw_rad: the cube's centre (world frame, m) and yaw (rad).
            held_by: the arm holding the cube (0 left, 1 right) or -1. A held cube keeps its pose relative
                to that arm's EE from now on (as after a grasp at this pose); a free cube above its support
                falls from rest on the next tick, one at its support height rests.
            qd_rad_s: (12,) joint velocities (default zero). The servo model is first order, so the
                velocity only shows in the next observation's ``qd_rad_s``, never in the motion.
        """
        if held_by not in (-1, *range(N_ARMS)):
            raise ValueError(f"held_by must be -1 or an arm index 0..{N_ARMS - 1}, got {held_by}")
        self.tick_count = 0
        self.q_rad = np.clip(np.asarray(q_rad, dtype=np.float64), self.lower_rad, self.upper_rad).copy()
        self.qd_rad_s = np.zeros(self.n_joints) if qd_rad_s is None else np.asarray(qd_rad_s, dtype=np.float64).copy()
        self.interaction_enabled = True
        self._version += 1
        T = np.eye(4)
        T[:3, :3] = scene.yaw_rotation(float(cube_yaw_rad))
        T[:3, 3] = np.asarray(cube_xyz_m, dtype=np.float64)
        T_ee_cube = np.linalg.inv(self.T_world_ee(held_by)) @ T if held_by >= 0 else np.eye(4)
        self.cube = CubeState(T_world_cube=T, held_by=held_by, T_ee_cube=T_ee_cube)
        return self.observation()

    def snapshot(self) -> SimSnapshot:
        return SimSnapshot(self.tick_count, self.q_rad.copy(), self.qd_rad_s.copy(), self.cube)

    def restore_scene(self, cube: CubeState) -> None:
        """Put the cube back into a recorded state (the operator resetting the scene)."""
        self.cube = cube

    def restore(self, snap: SimSnapshot) -> None:
        """Restore joints and cube (not the clock: time only moves forward)."""
        self.q_rad, self.qd_rad_s, self.cube = snap.q_rad.copy(), snap.qd_rad_s.copy(), snap.cube
        self._version += 1

    # ------------------------------------------------------------------------------ kinematics
    def ee_poses(self) -> tuple[FloatArray, FloatArray]:
        """(p_world_ee (2, 3) m, R_world_ee (2, 3, 3)) at the current joint state (cached)."""
        if self._ee_cache is None or self._ee_cache[0] != self._version:
            p = np.empty((N_ARMS, 3))
            R = np.empty((N_ARMS, 3, 3))
            for i, (arm, sl) in enumerate(zip(self.arms, self.arm_slices, strict=True)):
                p[i], R[i] = arm.ee_pose(self.q_rad[sl])
            self._ee_cache = (self._version, p, R)
        return self._ee_cache[1], self._ee_cache[2]

    def T_world_ee(self, arm_index: int) -> FloatArray:
        p, R = self.ee_poses()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[arm_index], p[arm_index]
        return T

    def gripper_widths(self) -> FloatArray:
        return np.array([float(gripper_width(a, self.q_rad[gi])) for a, gi in zip(self.arms, self.gripper_index,
                                                                                    strict=True)])

    def nearer_arm(self, xy_m: FloatArray) -> int:
        """Index of the arm whose base is nearer to a table point (ties go to the left arm)."""
        d = [float(np.hypot(*(np.asarray(xy_m[:2]) - a.T_world_base[:2, 3]))) for a in self.arms]
        return int(np.argmin(d))

    def success(self) -> bool:
        """The task test: the cube rests, released, with its centre inside the bin footprint."""
        return self.cube.resting_on_support() and scene.in_bin_footprint(self.cube.xyz_m[:2])

    def observation(self, images: Mapping[str, np.ndarray] | None = None) -> Observation:
        p, R = self.ee_poses()
        return Observation(
            t_s=self.t_s, q_rad=self.q_rad.copy(), qd_rad_s=self.qd_rad_s.copy(), p_world_ee=p.copy(),
            R_world_ee=R.copy(), gripper_width=self.gripper_widths(), cube_xyz_m=self.cube.xyz_m.copy(),
            cube_yaw_rad=self.cube.yaw_rad, cube_held_by=self.cube.held_by,
            cube_resting=self.cube.held_by < 0 and self.cube.vz_m_s == 0.0, images=dict(images or {}))

    # ------------------------------------------------------------------------------ dynamics
    def step(self, q_target_rad: FloatArray) -> Observation:
        """Hold ``q_target_rad`` (12,) for one control period; returns the new observation."""
        for _ in range(self.params.ticks_per_control):
            self.tick(q_target_rad)
        return self.observation()

    def tick(self, q_target_rad: FloatArray) -> None:
        """One physics step: servo lag, velocity and position limits, grasp, release, fall."""
        prm = self.params
        dt = prm.dt_s
        target = np.clip(np.asarray(q_target_rad, dtype=np.float64), self.lower_rad, self.upper_rad)
        alpha = 1.0 - np.exp(-dt / prm.time_constant_s)
        vmax = self.velocity_limit_rad_s * dt
        dq = np.clip(alpha * (target - self.q_rad), -vmax, vmax)
        q_prev = self.q_rad
        q_new = np.clip(q_prev + dq, self.lower_rad, self.upper_rad)
        held = self.cube.held_by
        if held >= 0:  # the cube blocks the holding gripper from closing past contact
            gi = self.gripper_index[held]
            q_new[gi] = max(q_new[gi], min(q_prev[gi], prm.gripper_contact_rad))
        self.q_rad = q_new
        self.qd_rad_s = (q_new - q_prev) / dt
        self.tick_count += 1
        self._version += 1
        self._update_cube(q_prev)

    def _update_cube(self, q_prev: FloatArray) -> None:
        prm = self.params
        cube = self.cube
        contact = prm.gripper_contact_rad
        if cube.held_by >= 0:
            i = cube.held_by
            gi = self.gripper_index[i]
            if self.interaction_enabled and self.q_rad[gi] > contact + prm.release_margin_rad:
                T = cube.T_world_cube.copy()
                T[:3, :3] = scene.yaw_rotation(scene.yaw_of(T[:3, :3]))  # lands flat
                self.cube = CubeState(T_world_cube=T, held_by=-1, vz_m_s=0.0)
                self._fall()
                return
            self.cube = replace(cube, T_world_cube=self.T_world_ee(i) @ cube.T_ee_cube)
            return
        if self.interaction_enabled:
            p_ee, _ = self.ee_poses()
            for i, gi in enumerate(self.gripper_index):
                if not q_prev[gi] > contact >= self.q_rad[gi]:  # the jaws close through the cube's width
                    continue
                d = p_ee[i] - cube.xyz_m
                if np.hypot(d[0], d[1]) <= prm.grasp_radius_xy_m and abs(d[2]) <= prm.grasp_radius_z_m:
                    q = self.q_rad.copy()
                    q[gi] = contact
                    self.q_rad = q
                    self._version += 1
                    T_ee = self.T_world_ee(i)
                    self.cube = CubeState(T_world_cube=cube.T_world_cube, held_by=i,
                                          T_ee_cube=np.linalg.inv(T_ee) @ cube.T_world_cube)
                    return
        self._fall()

    def _fall(self) -> None:
        """Free fall of a released cube until it rests on its support (bin floor or table)."""
        cube = self.cube
        if cube.held_by >= 0:
            return
        z_rest = scene.support_height_m(cube.xyz_m[:2])
        z = float(cube.xyz_m[2])
        if z <= z_rest + 1e-12 and cube.vz_m_s == 0.0:
            if z != z_rest:
                T = cube.T_world_cube.copy()
                T[2, 3] = z_rest
                self.cube = replace(cube, T_world_cube=T)
            return
        dt = self.params.dt_s
        vz = cube.vz_m_s - scene.GRAVITY_M_S2 * dt
        z_new = z + vz * dt
        T = cube.T_world_cube.copy()
        if z_new <= z_rest:
            T[2, 3] = z_rest
            self.cube = replace(cube, T_world_cube=T, vz_m_s=0.0)
        else:
            T[2, 3] = z_new
            self.cube = replace(cube, T_world_cube=T, vz_m_s=vz)
