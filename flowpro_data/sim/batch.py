"""N simulator episodes stepped together as arrays: ``BimanualSim``'s physics, vectorised.

Same model and, per episode, the same floating-point operations as :meth:`BimanualSim.tick`, so a
batch reaches bitwise the states that N separate simulators reach under the same commands
(tests/sim/test_sim_batch.py). The servo, the limits, the held gripper's clamp and the fall are
elementwise array operations (the same on a row as on a vector). What is rare or needs the end
effector goes per episode through the scalar code of ``BimanualSim``: a grasp (when a gripper closes
through the cube's width), a release, and the held cube's pose, which follows the holding EE through
Pinocchio's forward kinematics. That pose is only needed when read (an observation, a release), so it
is computed then, from the joints of that tick, and not on every tick.

No operator, no rendering, no logging: this is for unassisted, unrecorded episodes (the success
evaluation of ``flowpro_data.train.rollout``). The interaction (grasp and release) is always on.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from flowpro_data.sim import scene
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.sim.scene import FloatArray, Placement

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


class BatchedSim:
    """N episodes of one ``BimanualSim``'s model (its arms, limits and parameters), on one clock.

    Use ``reset(placements)``, then ``step(q_target)`` with (N, 12) targets per control period;
    ``success()``, ``cube_pose(i)`` and ``q_rad`` read the state, ``keep(mask)`` drops finished
    episodes. Row i of every array is episode i of the current batch.
    """

    def __init__(self, sim: BimanualSim) -> None:
        self.sim = sim
        self.params = sim.params
        self.tick_count = 0
        prm = sim.params
        self._alpha = 1.0 - np.exp(-prm.dt_s / prm.time_constant_s)
        self._vmax = sim.velocity_limit_rad_s * prm.dt_s
        self._gi = np.asarray(sim.gripper_index)
        self.reset([])

    @property
    def n(self) -> int:
        return len(self.q_rad)

    @property
    def t_s(self) -> float:
        return self.tick_count * self.params.dt_s

    def reset(self, placements: Sequence[Placement], q_rad: FloatArray | None = None) -> None:
        """Every episode at time zero, arms at home (or ``q_rad``, (12,) or (N, 12)), at rest, the cube
        resting at its placement (as ``BimanualSim.reset``)."""
        sim, n = self.sim, len(placements)
        self.tick_count = 0
        q0 = sim.q_home_rad if q_rad is None else np.asarray(q_rad, dtype=np.float64)
        self.q_rad: FloatArray = np.clip(np.broadcast_to(q0, (n, sim.n_joints)), sim.lower_rad, sim.upper_rad)
        self.qd_rad_s: FloatArray = np.zeros((n, sim.n_joints))
        self.T_world_cube: FloatArray = np.stack([scene.CubeState.resting(p).T_world_cube for p in placements]
                                                 ) if n else np.zeros((0, 4, 4))
        """The free cube's pose; for a held cube its pose at the grasp (see ``cube_pose``)."""
        self.held_by: IntArray = np.full(n, -1, dtype=np.int64)
        self.T_ee_cube: FloatArray = np.tile(np.eye(4), (n, 1, 1))
        self.vz_m_s: FloatArray = np.zeros(n)
        self.grasp_tick: IntArray = np.full(n, -1, dtype=np.int64)

    def keep(self, mask: BoolArray | IntArray) -> None:
        """Keep only the episodes selected by ``mask`` (bool (N,) or indices), in order."""
        for name in ("q_rad", "qd_rad_s", "T_world_cube", "held_by", "T_ee_cube", "vz_m_s", "grasp_tick"):
            setattr(self, name, getattr(self, name)[mask])

    # ------------------------------------------------------------------------------ reading
    def _T_world_ee(self, arm: int, q_rad: FloatArray) -> FloatArray:
        """(4, 4) EE pose of ``arm`` at joints ``q_rad`` (12,), exactly as ``BimanualSim.T_world_ee``."""
        p, R = self.sim.arms[arm].ee_pose(q_rad[self.sim.arm_slices[arm]])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        return T

    def _held_pose(self, i: int, q_rad: FloatArray, tick: int) -> FloatArray:
        """Pose of episode i's held cube at ``tick`` with joints ``q_rad``: at the grasp tick it has not moved
        yet, after it it follows the EE."""
        if tick == self.grasp_tick[i]:
            return self.T_world_cube[i]
        return self._T_world_ee(int(self.held_by[i]), q_rad) @ self.T_ee_cube[i]

    def cube_pose(self, i: int) -> FloatArray:
        """(4, 4) the cube's pose in episode i now (``BimanualSim.cube.T_world_cube``)."""
        if self.held_by[i] >= 0:
            return self._held_pose(i, self.q_rad[i], self.tick_count)
        return self.T_world_cube[i]

    def _support_height_m(self, xy_m: FloatArray) -> FloatArray:
        inside = self._in_bin(xy_m)
        return np.where(inside, scene.BIN_FLOOR_Z_M, 0.0) + scene.CUBE_SIZE_M / 2

    @staticmethod
    def _in_bin(xy_m: FloatArray) -> BoolArray:
        dx = np.abs(xy_m[:, 0] - scene.BIN_CENTER_XY_M[0])
        dy = np.abs(xy_m[:, 1] - scene.BIN_CENTER_XY_M[1])
        return (dx <= scene.BIN_HALF_SIZE_M) & (dy <= scene.BIN_HALF_SIZE_M)

    def success(self) -> BoolArray:
        """(N,) ``BimanualSim.success`` per episode: the cube rests, released, inside the bin footprint."""
        xyz = self.T_world_cube[:, :3, 3]
        on_support = np.abs(xyz[:, 2] - self._support_height_m(xyz)) < 1e-6
        return (self.held_by < 0) & (self.vz_m_s == 0.0) & on_support & self._in_bin(xyz)

    # ------------------------------------------------------------------------------ dynamics
    def step(self, q_target_rad: FloatArray) -> None:
        """Hold the (N, 12) targets for one control period."""
        for _ in range(self.params.ticks_per_control):
            self.tick(q_target_rad)

    def tick(self, q_target_rad: FloatArray) -> None:
        """One physics step of every episode (``BimanualSim.tick``)."""
        sim, prm = self.sim, self.params
        dt = prm.dt_s
        # np.clip(x, lo, hi) is minimum(maximum(x, lo), hi), element by element: the ufuncs save its overhead
        lo, hi, vmax = sim.lower_rad, sim.upper_rad, self._vmax
        target = np.minimum(np.maximum(np.asarray(q_target_rad, dtype=np.float64), lo), hi)
        dq = np.minimum(np.maximum(self._alpha * (target - self.q_rad), -vmax), vmax)
        q_prev = self.q_rad
        q_new = np.minimum(np.maximum(q_prev + dq, lo), hi)
        contact = prm.gripper_contact_rad
        held = self.held_by >= 0
        rows = np.flatnonzero(held)
        if rows.size:  # a held cube blocks the holding gripper from closing past contact
            cols = self._gi[self.held_by[rows]]
            q_new[rows, cols] = np.maximum(q_new[rows, cols], np.minimum(q_prev[rows, cols], contact))
        self.q_rad = q_new
        self.qd_rad_s = (q_new - q_prev) / dt
        self.tick_count += 1
        self._update_cube(q_prev, held)

    def _update_cube(self, q_prev: FloatArray, held: BoolArray) -> None:
        """Release, grasp and fall as ``BimanualSim._update_cube``; the held cube's pose is read lazily."""
        prm, tick = self.params, self.tick_count
        contact = prm.gripper_contact_rad
        gi = self._gi
        fall = ~held
        held_rows = np.flatnonzero(held)
        if held_rows.size:
            opened = self.q_rad[held_rows, gi[self.held_by[held_rows]]] > contact + prm.release_margin_rad
            for i in held_rows[opened]:  # released: lands flat, starts falling from where it was last tick
                T = self._held_pose(int(i), q_prev[i], tick - 1).copy()
                T[:3, :3] = scene.yaw_rotation(scene.yaw_of(T[:3, :3]))
                self.T_world_cube[i] = T
                self.held_by[i] = -1
                self.T_ee_cube[i] = np.eye(4)
                self.vz_m_s[i] = 0.0
                self.grasp_tick[i] = -1
                fall[i] = True
        closing = ~held & ((q_prev[:, gi] > contact) & (contact >= self.q_rad[:, gi])).any(axis=1)
        for i in np.flatnonzero(closing):
            if self._try_grasp(int(i), q_prev[i]):
                fall[i] = False
        self._fall(np.flatnonzero(fall))

    def _try_grasp(self, i: int, q_prev: FloatArray) -> bool:
        """Episode i's grasp test after a gripper closed through the cube's width (``BimanualSim``'s, in arm
        order); on a grasp the gripper stops at contact and the cube is held where it is."""
        sim, prm = self.sim, self.params
        contact = prm.gripper_contact_rad
        xyz = self.T_world_cube[i, :3, 3]
        for arm, gi in enumerate(sim.gripper_index):
            if not q_prev[gi] > contact >= self.q_rad[i, gi]:
                continue
            p, _ = sim.arms[arm].ee_pose(self.q_rad[i, sim.arm_slices[arm]])
            d = p - xyz
            if np.hypot(d[0], d[1]) <= prm.grasp_radius_xy_m and abs(d[2]) <= prm.grasp_radius_z_m:
                self.q_rad[i, gi] = contact
                T_ee = self._T_world_ee(arm, self.q_rad[i])
                self.held_by[i] = arm
                self.T_ee_cube[i] = np.linalg.inv(T_ee) @ self.T_world_cube[i]
                self.vz_m_s[i] = 0.0
                self.grasp_tick[i] = self.tick_count
                return True
        return False

    def _fall(self, rows: IntArray) -> None:
        """Free fall of the free cubes in ``rows`` until they rest on their support (``BimanualSim._fall``)."""
        if not rows.size:
            return
        xyz = self.T_world_cube[rows, :3, 3]
        z_rest = self._support_height_m(xyz)
        z = xyz[:, 2]
        vz = self.vz_m_s[rows]
        resting = (z <= z_rest + 1e-12) & (vz == 0.0)
        vz_new = vz - scene.GRAVITY_M_S2 * self.params.dt_s
        z_new = z + vz_new * self.params.dt_s
        landed = ~resting & (z_new <= z_rest)
        falling = ~resting & ~landed
        self.T_world_cube[rows, 2, 3] = np.where(resting | landed, z_rest, z_new)
        self.vz_m_s[rows] = np.where(falling, vz_new, 0.0)
