"""Arm kinematics on Pinocchio: forward kinematics, frame Jacobians and damped least-squares IK.

Everything is expressed in the **world** frame of the recipe (the table frame, z up, metres), not
in the URDF's base frame: an arm's base sits at ``T_world_base`` built from the recipe's
``base_xyz`` (m) and ``base_rpy`` (rad, roll-pitch-yaw about fixed x, y, z: R = Rz(yaw) Ry(pitch) Rx(roll)).
Joint vectors are in the recipe's joint order (``ArmSpec.joints``), radians for revolute joints;
every other joint of the URDF (the gripper included, unless a function takes it) is held at its
neutral position. Arrays are float64.

Shapes: ``q_tj`` (T, n) joint positions over T samples; ``p_world_ee`` (T, 3) m; ``R_world_ee``
(T, 3, 3); Jacobians (6, n) with rows (vx, vy, vz, wx, wy, wz) in the world-aligned frame at the
end-effector origin (Pinocchio's LOCAL_WORLD_ALIGNED, rotated into the recipe world frame).

Batches: Pinocchio is called once per configuration, ~25 us each through Python. For many
configurations (``fk``, ``ArmModel.ee_poses``, ``ee_poses_and_jacobians``, ``solve_ik_batch``) the
end-effector chain is evaluated with numpy over the whole batch instead (checked against Pinocchio
when the model is built); it rounds every configuration the same whatever else is in the batch.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cache

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from flowpro_data.errors import RecipeError
from flowpro_data.recipe import IK_MODES, ArmSpec, IkMode

FloatArray = NDArray[np.float64]


class ArmModel:
    """One arm of a recipe as a Pinocchio model, placed in the world frame.

    Attributes:
        spec: the recipe's arm description.
        n_joints: number of arm joints (``len(spec.joints)``, gripper excluded).
        joint_q_index: (n,) int, where each recipe joint sits in the model's configuration vector.
        gripper_q_index: the gripper joint's index in the configuration vector, or None.
        lower_rad, upper_rad: (n,) joint position limits of the arm joints (from the URDF).
        velocity_limit_rad_s: (n,) joint velocity limits (from the URDF).
        gripper_limits_rad, gripper_velocity_limit_rad_s: the gripper joint's limits ((0, 0) and 0
            without a gripper joint).
        T_world_base: (4, 4) homogeneous pose of the URDF root in the world frame.
        ee_frame_id: Pinocchio frame id of ``spec.ee_frame``.
        ik_mode: the IK mode for this arm's targets (the recipe's ``ik_mode``, or derived from its DOF).
    """

    def __init__(self, spec: ArmSpec) -> None:
        path = spec.urdf_path()
        if not path.exists():
            raise RecipeError(f"arm {spec.name!r}: URDF {path} does not exist")
        try:
            model = pin.buildModelFromUrdf(str(path))
        except (RuntimeError, ValueError) as exc:
            raise RecipeError(f"arm {spec.name!r}: cannot load URDF {path}: {exc}") from exc
        self.spec = spec
        self.model = model
        self._data = model.createData()
        if not model.existFrame(spec.ee_frame):
            frames = ", ".join(f.name for f in model.frames)
            raise RecipeError(f"arm {spec.name!r}: end-effector frame {spec.ee_frame!r} is not in {path.name}; "
                              f"the model has frames: {frames}")
        self.ee_frame_id: int = model.getFrameId(spec.ee_frame)
        joint_names = list(model.names)[1:]
        wanted = list(spec.joints) + ([spec.gripper_joint] if spec.gripper_joint else [])
        missing = [j for j in wanted if j not in joint_names]
        if missing:
            raise RecipeError(f"arm {spec.name!r}: joint(s) {', '.join(missing)} not in {path.name}; "
                              f"the model has joints: {', '.join(joint_names)}")
        for j in wanted:
            if model.joints[model.getJointId(j)].nq != 1:
                raise RecipeError(f"arm {spec.name!r}: joint {j!r} is not a 1-DOF joint")
        self.joint_q_index = np.array([model.joints[model.getJointId(j)].idx_q for j in spec.joints], dtype=int)
        self._joint_v_index = np.array([model.joints[model.getJointId(j)].idx_v for j in spec.joints],
                                       dtype=int)
        self.gripper_q_index: int | None = (
            int(model.joints[model.getJointId(spec.gripper_joint)].idx_q) if spec.gripper_joint else None)
        self.n_joints = len(spec.joints)
        self.ik_mode: IkMode = spec.resolved_ik_mode
        self.lower_rad: FloatArray = np.asarray(model.lowerPositionLimit, dtype=np.float64)[self.joint_q_index]
        self.upper_rad: FloatArray = np.asarray(model.upperPositionLimit, dtype=np.float64)[self.joint_q_index]
        self.velocity_limit_rad_s: FloatArray = np.asarray(
            model.velocityLimit, dtype=np.float64)[self._joint_v_index]
        if self.gripper_q_index is not None:
            gv = int(model.joints[model.getJointId(spec.gripper_joint)].idx_v)
            self.gripper_limits_rad: tuple[float, float] = (
                float(model.lowerPositionLimit[self.gripper_q_index]),
                float(model.upperPositionLimit[self.gripper_q_index]))
            self.gripper_velocity_limit_rad_s = float(model.velocityLimit[gv])
        else:
            self.gripper_limits_rad = (0.0, 0.0)
            self.gripper_velocity_limit_rad_s = 0.0
        self._q_neutral: FloatArray = np.asarray(pin.neutral(model), dtype=np.float64)
        self.T_world_base: FloatArray = base_pose(spec.base_xyz, spec.base_rpy)
        self._M_world_base = pin.SE3(self.T_world_base[:3, :3].copy(), self.T_world_base[:3, 3].copy())
        self._chain: _SerialChain | None = _serial_chain(self)

    @property
    def name(self) -> str:
        return self.spec.name

    def neutral_q(self) -> FloatArray:
        """(n,) the arm joints at the model's neutral configuration, clipped into the limits."""
        return np.clip(self._q_neutral[self.joint_q_index], self.lower_rad, self.upper_rad)

    def frame_id(self, frame: str) -> int:
        """Pinocchio id of a frame of this arm; RecipeError listing the frames if unknown."""
        if not self.model.existFrame(frame):
            raise RecipeError(f"arm {self.name!r} has no frame {frame!r}; frames: "
                              + ", ".join(f.name for f in self.model.frames))
        return int(self.model.getFrameId(frame))

    def full_q(self, q_j: FloatArray, q_gripper_rad: float | None = None) -> FloatArray:
        """The model's configuration vector for arm joints ``q_j`` (n,), other joints at neutral."""
        q = self._q_neutral.copy()
        q[self.joint_q_index] = q_j
        if q_gripper_rad is not None and self.gripper_q_index is not None:
            q[self.gripper_q_index] = q_gripper_rad
        return q

    def clip(self, q_j: FloatArray) -> FloatArray:
        """Arm joints clipped into the URDF position limits."""
        return np.clip(q_j, self.lower_rad, self.upper_rad)

    # -- single-configuration primitives (Pinocchio; the per-target IK loop builds on these) --
    def _placement(self, q_full: FloatArray, frame_id: int) -> pin.SE3:
        pin.forwardKinematics(self.model, self._data, q_full)
        return self._M_world_base * pin.updateFramePlacement(self.model, self._data, frame_id)

    def ee_pose(self, q_j: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(p_world_ee (3,) m, R_world_ee (3, 3)) for one configuration ``q_j`` (n,) rad."""
        M = self._placement(self.full_q(np.asarray(q_j, dtype=np.float64)), self.ee_frame_id)
        return np.array(M.translation), np.array(M.rotation)

    def ee_pose_and_jacobian(self, q_j: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(p_world_ee (3,), R_world_ee (3, 3), J (6, n)) at ``q_j``; J world-aligned, see module doc."""
        q_full = self.full_q(np.asarray(q_j, dtype=np.float64))
        pin.computeJointJacobians(self.model, self._data, q_full)
        M = self._M_world_base * pin.updateFramePlacement(self.model, self._data, self.ee_frame_id)
        J_base = pin.getFrameJacobian(self.model, self._data, self.ee_frame_id, pin.LOCAL_WORLD_ALIGNED)
        R_wb = self.T_world_base[:3, :3]
        J = np.empty((6, self.n_joints))
        J[:3] = R_wb @ J_base[:3, self._joint_v_index]
        J[3:] = R_wb @ J_base[3:, self._joint_v_index]
        return np.array(M.translation), np.array(M.rotation), J

    def frame_poses(self, q_j: FloatArray, frame_ids: list[int] | tuple[int, ...],
                    q_gripper_rad: float | None = None) -> FloatArray:
        """(K, 4, 4) world poses of the given frames at one configuration (gripper joint optional)."""
        pin.forwardKinematics(self.model, self._data, self.full_q(np.asarray(q_j, dtype=np.float64),
                                                                   q_gripper_rad))
        out = np.empty((len(frame_ids), 4, 4))
        for k, fid in enumerate(frame_ids):
            out[k] = (self._M_world_base * pin.updateFramePlacement(self.model, self._data, fid)).homogeneous
        return out

    # -- batches of configurations: numpy over the serial chain (Pinocchio per configuration as a fallback) --
    def ee_poses(self, q_nj: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(p_world_ee (N, 3) m, R_world_ee (N, 3, 3)) for configurations ``q_nj`` (N, n) rad."""
        q = np.asarray(q_nj, dtype=np.float64)
        p, R = np.empty((len(q), 3)), np.empty((len(q), 3, 3))
        if self._chain is not None:
            for b in range(0, len(q), _CHAIN_BLOCK):
                p[b:b + _CHAIN_BLOCK], R[b:b + _CHAIN_BLOCK], _ = _chain_kinematics(
                    self._chain, q[b:b + _CHAIN_BLOCK], self.n_joints, jacobian=False)
            return p, R
        for t in range(len(q)):
            p[t], R[t] = self.ee_pose(q[t])
        return p, R

    def ee_poses_and_jacobians(self, q_nj: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(p (N, 3), R (N, 3, 3), J (N, 6, n)) at configurations ``q_nj`` (N, n); J as in the module doc."""
        q = np.asarray(q_nj, dtype=np.float64)
        if self._chain is not None and len(q) <= _CHAIN_BLOCK:  # one block: its arrays are the result
            p_b, R_b, J_b = _chain_kinematics(self._chain, q, self.n_joints, jacobian=True)
            assert J_b is not None
            return p_b, R_b, J_b
        p, R, J = np.empty((len(q), 3)), np.empty((len(q), 3, 3)), np.empty((len(q), 6, self.n_joints))
        if self._chain is not None:
            for b in range(0, len(q), _CHAIN_BLOCK):
                blk = slice(b, b + _CHAIN_BLOCK)
                p[blk], R[blk], J_blk = _chain_kinematics(self._chain, q[blk], self.n_joints, jacobian=True)
                assert J_blk is not None
                J[blk] = J_blk
            return p, R, J
        for t in range(len(q)):
            p[t], R[t], J[t] = self.ee_pose_and_jacobian(q[t])
        return p, R, J


_CHAIN_BLOCK = 2048
"""Configurations evaluated together by the numpy chain: its temporaries stay in cache (~1 us per
configuration; three times that for 25k at once)."""


Terms = tuple[tuple[int, float], ...]
"""A linear combination sum_j coef_j * v_j of frame axes, as (j, coef) pairs in increasing j, zeros left out."""


@dataclass(frozen=True)
class _SerialChain:
    """The EE frame's support chain as numpy constants, every arm joint turned to move about (along) z.

    Frames G_k follow each arm joint k's motion, rotated by a constant A_k so that the joint's axis is
    G_k's z axis: G_k = G_{k-1} C_k Z_k(q_k), with C_k constant (the first one places joint 0 in the
    world; URDF joints that are not arm joints are folded in at their neutral position) and Z_k a
    rotation about z (revolute) or a translation along z (prismatic). The EE frame is G_last C_ee.

    A constant is kept as what it does to a frame's axes x, y, z (columns of its rotation, world
    vectors): ``R_terms[k][i]`` makes the new axis i and ``p_terms[k]`` the offset, as sparse
    combinations of the old axes. Index 0 of both is the first placement from the world (constant
    columns, ``R_first``/``p_first``), and the last entries (``R_ee_terms``, ``p_ee_terms``) the EE frame.
    """

    R_first: FloatArray
    p_first: FloatArray
    R_terms: tuple[tuple[Terms, Terms, Terms], ...]
    p_terms: tuple[Terms, ...]
    revolute: tuple[bool, ...]
    col: tuple[int, ...]
    """Each chain joint's position in the recipe's joint order."""
    R_ee_terms: tuple[Terms, Terms, Terms]
    p_ee_terms: Terms


_DROP_BELOW = 1e-15
"""Entries of the chain's constant rotations and offsets this small (rounding residue of the URDF's rpy)
are left out of the products: they change no pose by more than 1e-15."""


def _terms(v: FloatArray) -> Terms:
    return tuple((j, float(c)) for j, c in enumerate(v) if abs(c) >= _DROP_BELOW)


def _combine(axes: list[FloatArray], terms: Terms, shape: tuple[int, int]) -> FloatArray:
    """sum_j coef_j * axes[j] in increasing j (a fixed order: every row rounds the same in any batch)."""
    out: FloatArray | None = None
    for j, c in terms:
        term = axes[j] if c == 1.0 else -axes[j] if c == -1.0 else c * axes[j]
        out = term if out is None else out + term
    return np.zeros(shape) if out is None else out


def _frame_with_z(axis: FloatArray) -> FloatArray:
    """A rotation A with A e_z = axis (unit): the joint's motion exp([axis] q) is A Rz(q) A^T."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, axis)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(axis, x), axis], axis=1)


def _serial_chain(arm: ArmModel) -> _SerialChain | None:
    """The arm's EE chain as numpy constants, or None where it cannot be expressed so.

    Pinocchio costs ~25 us per configuration through Python; the batched numpy chain costs ~1 us per
    configuration in batches of hundreds, which is what batched IK needs. Joints must be
    revolute or prismatic (motion subspace a pure rotation or translation). The chain is checked
    against Pinocchio at a few configurations, so a joint model it misreads falls back to Pinocchio
    rather than giving wrong poses.
    """
    model, data = arm.model, arm.model.createData()
    frame = model.frames[arm.ee_frame_id]
    support: list[int] = []
    j = int(frame.parentJoint)
    while j > 0:
        support.append(j)
        j = int(model.parents[j])
    col_of = {int(model.getJointId(name)): k for k, name in enumerate(arm.spec.joints)}
    q0 = arm.full_q(np.zeros(arm.n_joints))
    pin.forwardKinematics(model, data, q0)
    pin.computeJointJacobians(model, data, q0)
    R_c: list[FloatArray] = []
    p_c: list[FloatArray] = []
    revolute: list[bool] = []
    cols: list[int] = []
    M = arm._M_world_base.copy()  # from the last aligned frame G (the world at first) to here
    for jid in reversed(support):
        if jid not in col_of:
            M = M * data.liMi[jid]  # held at its neutral position
            continue
        S = np.asarray(pin.getJointJacobian(model, data, jid, pin.LOCAL))[:, model.joints[jid].idx_v]
        lin, ang = float(np.linalg.norm(S[:3])), float(np.linalg.norm(S[3:]))
        if lin < 1e-12 and abs(ang - 1.0) < 1e-9:
            revolute.append(True)
            A = _frame_with_z(S[3:])
        elif ang < 1e-12 and abs(lin - 1.0) < 1e-9:
            revolute.append(False)
            A = _frame_with_z(S[:3])
        else:
            return None
        M = M * model.jointPlacements[jid] * pin.SE3(A, np.zeros(3))
        R_c.append(np.array(M.rotation))
        p_c.append(np.array(M.translation))
        cols.append(col_of[jid])
        M = pin.SE3(A.T, np.zeros(3))
    M = M * frame.placement
    if not R_c:
        return None  # no arm joint moves the EE frame
    R_ee, p_ee = np.array(M.rotation), np.array(M.translation)
    chain = _SerialChain(
        R_first=R_c[0], p_first=p_c[0],
        R_terms=tuple((_terms(R[:, 0]), _terms(R[:, 1]), _terms(R[:, 2])) for R in R_c),
        p_terms=tuple(_terms(p) for p in p_c), revolute=tuple(revolute), col=tuple(cols),
        R_ee_terms=(_terms(R_ee[:, 0]), _terms(R_ee[:, 1]), _terms(R_ee[:, 2])), p_ee_terms=_terms(p_ee))
    rng = np.random.default_rng(0)
    q_check = rng.uniform(np.maximum(arm.lower_rad, -3.0), np.minimum(arm.upper_rad, 3.0), (4, arm.n_joints))
    p, R, J = _chain_kinematics(chain, q_check, arm.n_joints, jacobian=True)
    assert J is not None
    for t in range(len(q_check)):
        p_ref, R_ref, J_ref = arm.ee_pose_and_jacobian(q_check[t])
        if not (np.allclose(p[t], p_ref, atol=1e-9) and np.allclose(R[t], R_ref, atol=1e-9)
                and np.allclose(J[t], J_ref, atol=1e-9)):
            return None
    return chain


def _chain_kinematics(chain: _SerialChain, q: FloatArray, n_joints: int, *, jacobian: bool
                      ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Batched EE pose, and the world-aligned Jacobian at the EE origin, of configurations q (N, n).

    The current frame is its three axes (N, 3 each, world vectors) and origin (N, 3). A revolute
    joint's Jacobian column is (z x (p_ee - o), z), a prismatic one's (z, 0), with z the joint's axis
    and o its origin in the world frame: the z axis and the origin of its aligned frame G_k.
    Everything is elementwise in a fixed order (no BLAS, whose kernels depend on the batch size), so
    a configuration's result does not depend on the others in the batch.
    """
    N = len(q)
    shape = (N, 3)
    # The constants stay (3,) until a joint's motion makes them (N, 3): broadcasting gives the same values.
    axes = [chain.R_first[:, i] for i in range(3)]
    p: FloatArray = chain.p_first
    z_world: list[FloatArray] = []
    o_world: list[FloatArray] = []
    for k in range(len(chain.revolute)):
        if k:
            p = p + _combine(axes, chain.p_terms[k], shape)
            axes = [_combine(axes, chain.R_terms[k][i], shape) for i in range(3)]
        qk = q[:, chain.col[k], None]
        if chain.revolute[k]:  # turn x and y about z by q
            c, s = np.cos(qk), np.sin(qk)
            x, y = axes[0], axes[1]
            axes = [c * x + s * y, c * y - s * x, axes[2]]
        else:
            p = p + axes[2] * qk
        z_world.append(axes[2])
        o_world.append(p)
    p_ee = np.empty(shape)
    p_ee[:] = p + _combine(axes, chain.p_ee_terms, shape)
    R_ee = np.empty((N, 3, 3))
    for i in range(3):
        R_ee[:, :, i] = _combine(axes, chain.R_ee_terms[i], shape)
    if not jacobian:
        return p_ee, R_ee, None
    J = np.zeros((N, 6, n_joints))
    for k, (z, o) in enumerate(zip(z_world, o_world, strict=True)):
        col = chain.col[k]
        if chain.revolute[k]:
            r = p_ee - o
            J[:, 0, col] = z[..., 1] * r[:, 2] - z[..., 2] * r[:, 1]
            J[:, 1, col] = z[..., 2] * r[:, 0] - z[..., 0] * r[:, 2]
            J[:, 2, col] = z[..., 0] * r[:, 1] - z[..., 1] * r[:, 0]
            J[:, 3:, col] = z
        else:
            J[:, :3, col] = z
    return p_ee, R_ee, J


def base_pose(xyz: tuple[float, float, float] | FloatArray,
              rpy: tuple[float, float, float] | FloatArray) -> FloatArray:
    """(4, 4) T_world_base from a position (m) and roll-pitch-yaw (rad, R = Rz(y) Ry(p) Rx(r))."""
    T = np.eye(4)
    T[:3, :3] = pin.rpy.rpyToMatrix(*(float(a) for a in rpy))
    T[:3, 3] = np.asarray(xyz, dtype=np.float64)
    return T


def _as_tj(arm: ArmModel, q_tj: FloatArray) -> FloatArray:
    q = np.asarray(q_tj, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != arm.n_joints:
        raise ValueError(f"arm {arm.name!r}: expected q of shape (T, {arm.n_joints}), found {q.shape}")
    return q


def fk(arm: ArmModel, q_tj: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Batch forward kinematics of the end-effector frame.

    Args:
        arm: the arm model.
        q_tj: (T, n) arm joint positions, rad, recipe order.

    Returns:
        p_world_ee (T, 3) in m and R_world_ee (T, 3, 3), the EE frame in the world frame.
    """
    return arm.ee_poses(_as_tj(arm, q_tj))


def frame_jacobian(arm: ArmModel, q_j: FloatArray) -> FloatArray:
    """(6, n) EE Jacobian at ``q_j`` (n,) rad: d(v, w)/dq with v, w in world axes at the EE origin."""
    return arm.ee_pose_and_jacobian(q_j)[2]


def gripper_width(arm: ArmModel, q_gripper_rad: FloatArray | float) -> FloatArray:
    """Gripper opening g in [0, 1] (0 closed, 1 open) from the joint angle, via ``gripper_range``.

    ``gripper_range = (closed, open)`` in the joint's unit; values beyond it are clipped.
    """
    closed, opened = arm.spec.gripper_range
    g = (np.asarray(q_gripper_rad, dtype=np.float64) - closed) / (opened - closed)
    return np.clip(g, 0.0, 1.0)


def gripper_q_from_width(arm: ArmModel, g: FloatArray | float) -> FloatArray:
    """The inverse of :func:`gripper_width`: joint angle for an opening g in [0, 1]."""
    closed, opened = arm.spec.gripper_range
    return closed + np.clip(np.asarray(g, dtype=np.float64), 0.0, 1.0) * (opened - closed)


# ------------------------------------------------------------------------------------------- IK
@dataclass(frozen=True)
class IkParams:
    """Settings of :func:`solve_ik` (damped least squares, Levenberg-Marquardt style).

    ``rot_weight_m_per_rad`` scales the rotation error against the position error in ``pose`` mode:
    0.1 m/rad means one radian of orientation error costs as much as 10 cm of position error, about
    the length of an SO-101 gripper, so neither term swamps the other while converging.
    """

    max_iters: int = 100
    damping: float = 1e-2
    """lambda of dq = J^T (J J^T + lambda^2 I)^-1 e (in the weighted error's unit)."""
    max_step_rad: float = 0.3
    """Largest joint change per iteration (rad); keeps the linearisation valid far from the goal."""
    tol_pos_m: float = 1e-4
    tol_rot_rad: float = 1e-3
    rot_weight_m_per_rad: float = 0.1


@dataclass(frozen=True)
class IkResult:
    """Solutions of :func:`solve_ik` for T targets.

    Attributes:
        q_rad: (T, n) joint solutions, always inside the joint limits.
        residual: (T,) the error the mode minimises: ``pose``: sqrt(|e_p|^2 + (w * |e_R|)^2) in m with
            w = ``rot_weight_m_per_rad``; ``position``: |e_p| in m.
        pos_err_m: (T,) |p_target - p(q)| in m.
        rot_err_rad: (T,) geodesic angle between R_target and R(q) in rad (nan without rotation targets).
        success: (T,) the mode's tolerances were met (position only in ``position`` mode).
        iterations: (T,) iterations used per target.
    """

    q_rad: FloatArray
    residual: FloatArray
    pos_err_m: FloatArray
    rot_err_rad: FloatArray
    success: NDArray[np.bool_]
    iterations: NDArray[np.int64]


_NULLSPACE_RCOND = 1e-3
"""Singular values below this fraction of the largest count as zero in the null-space projector."""
_SECONDARY_DAMPING = 0.1
"""Damping of the secondary (orientation) task in ``position`` mode, rad: it may be sloppy."""
_SECONDARY_STEP_TOL = 1e-4
"""``position`` mode stops improving the orientation once its step is this small (rad)."""
_SECONDARY_MAX_STEP_RAD = 0.05
"""Cap of one orientation step (rad): small steps keep the second-order drift of the position small."""
_POLISH_ITERS = 10
"""The last iterations of ``position`` mode correct the position alone."""


def _row_norms(v: FloatArray) -> FloatArray:
    """(N,) |v| of rows v (N, k): ``np.linalg.norm(v, axis=1)``'s own arithmetic, without its dispatch."""
    return np.sqrt(np.add.reduce(v * v, axis=1))


@cache
def _eye(k: int) -> FloatArray:
    """The identity matrix of size k, built once (np.eye costs as much as the tiny solve it pads); read only."""
    eye = np.eye(k)
    eye.flags.writeable = False
    return eye


def rotation_log(R: FloatArray) -> FloatArray:
    """Rotation vectors (N, 3) (axis * angle, rad, angle in [0, pi]) of rotations R (N, 3, 3): a batched log3.

    With vee(R - R^T) = 2 sin(theta) a: theta = atan2(|vee| / 2, (tr R - 1) / 2) (accurate at every
    angle, unlike arccos near 0 and pi) and a = vee / |vee|; near pi, where vee vanishes, the axis
    comes from the symmetric part (R + R^T) / 2 - cos(theta) I = (1 - cos(theta)) a a^T and only its
    sign from vee.
    """
    R = np.asarray(R, dtype=np.float64)
    cos = (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0) / 2.0
    vee = np.empty((len(R), 3))
    vee[:, 0] = R[:, 2, 1] - R[:, 1, 2]
    vee[:, 1] = R[:, 0, 2] - R[:, 2, 0]
    vee[:, 2] = R[:, 1, 0] - R[:, 0, 1]
    sin = _row_norms(vee) / 2.0
    theta = np.arctan2(sin, cos)
    small = theta < 1e-4
    k = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, sin)))
    w = k[:, None] * vee
    near = theta > np.pi - 1e-3
    if near.any():
        near_pi = np.flatnonzero(near)
        Rn, c = R[near_pi], cos[near_pi]
        B = (Rn + Rn.transpose(0, 2, 1)) / 2.0 - c[:, None, None] * np.eye(3)
        i = np.argmax(np.diagonal(B, axis1=1, axis2=2), axis=1)
        a = B[np.arange(len(i)), :, i]
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        sign = np.where(np.einsum("ki,ki->k", a, vee[near_pi]) < 0.0, -1.0, 1.0)
        w[near_pi] = (theta[near_pi] * sign)[:, None] * a
    return w


def _solve_sym3(A: FloatArray, b: FloatArray) -> FloatArray:
    """x = A^-1 b for symmetric positive definite A (N, 3, 3), b (N, 3, k), in closed form (the adjugate).

    numpy's batched LAPACK costs ~3 us per tiny system; this is a few dozen array operations for all N.
    Only A's upper triangle is read.
    """
    a00, a01, a02 = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    a11, a12, a22 = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    adj = np.empty((len(A), 3, 3))
    adj[:, 0, 0], adj[:, 0, 1], adj[:, 0, 2] = c00, c01, c02
    adj[:, 1, 0], adj[:, 1, 1], adj[:, 1, 2] = c01, c11, c12
    adj[:, 2, 0], adj[:, 2, 1], adj[:, 2, 2] = c02, c12, c22
    return (adj @ b) / det[:, None, None]


def _damped_solve_batch(J: FloatArray, e: FloatArray, damping: float) -> FloatArray:
    """dq = J^T (J J^T + lambda^2 I)^-1 e for stacked tasks J (N, m, n), e (N, m): (N, n).

    A joint whose column of J is zero gets dq = 0, and the others the solution without it: this is
    how the batched steps leave out joints per problem.
    """
    Jt = J.transpose(0, 2, 1)
    A = J @ Jt + (damping**2) * _eye(J.shape[1])
    y = _solve_sym3(A, e[:, :, None]) if J.shape[1] == 3 else np.linalg.solve(A, e[:, :, None])
    return (Jt @ y)[:, :, 0]


def _limited_step_batch(J: FloatArray, e: FloatArray, q: FloatArray, lo: FloatArray, hi: FloatArray,
                        damping: float) -> FloatArray:
    """DLS steps (N, n) for tasks (J (N, m, n), e (N, m)) at q (N, n) that never leave the joint limits.

    Per problem: joints the step would push past a limit are clamped there, their motion is taken out
    of the task error, and the remaining joints are solved again (an active set, at most n passes);
    problems whose step stays inside the limits are done after the pass.
    """
    N, _, n = J.shape
    out = np.empty((N, n))
    todo = np.arange(N)
    fixed = np.zeros((N, n), dtype=bool)
    dq_fixed = np.zeros((N, n))
    dq = np.zeros((N, n))
    for _ in range(n):
        Jt, qt = J[todo], q[todo]
        rhs = e[todo] - (Jt @ dq_fixed[:, :, None])[:, :, 0]
        dq = np.where(fixed, dq_fixed, _damped_solve_batch(Jt * ~fixed[:, None, :], rhs, damping))
        q_new = qt + dq
        over = ~fixed & ((q_new < lo) | (q_new > hi))
        done = ~over.any(axis=1)
        out[todo[done]] = dq[done]
        more = ~done
        if not more.any():
            return out
        todo, dq, fixed = todo[more], dq[more], fixed[more] | over[more]
        dq_fixed = np.where(over[more], np.clip(q_new[more], lo, hi) - qt[more], dq_fixed[more])
    out[todo] = np.clip(q[todo] + dq, lo, hi) - q[todo]
    return out


def _nullspace_projectors(A: FloatArray) -> FloatArray:
    """I - pinv(A) A for A (N, 3, n), singular values under _NULLSPACE_RCOND of the largest treated as zero.

    pinv(A) A = A^T (A A^T)^-1 A when every singular value is kept, which det(G) > rcond^2 tr(G)^3
    (G = A A^T) guarantees: lambda_min >= det / tr^2 and lambda_max <= tr. The other problems take the
    SVD (slow in numpy for many tiny matrices, and rare).
    """
    N, _, n = A.shape
    At = A.transpose(0, 2, 1)
    G = A @ At
    tr = G[:, 0, 0] + G[:, 1, 1] + G[:, 2, 2]
    det = (G[:, 0, 0] * (G[:, 1, 1] * G[:, 2, 2] - G[:, 1, 2] ** 2)
           - G[:, 0, 1] * (G[:, 0, 1] * G[:, 2, 2] - G[:, 1, 2] * G[:, 0, 2])
           + G[:, 0, 2] * (G[:, 0, 1] * G[:, 1, 2] - G[:, 1, 1] * G[:, 0, 2]))
    ok = det > (_NULLSPACE_RCOND**2) * tr**3
    if ok.all():  # the common case, without the masked copies
        return _eye(n) - np.ascontiguousarray(At) @ _solve_sym3(G, A)  # At's layout as At[ok]'s
    P = np.empty((N, n, n))
    if ok.any():
        P[ok] = At[ok] @ _solve_sym3(G[ok], A[ok])
    bad = np.flatnonzero(~ok)
    if bad.size:
        _, s, Vh = np.linalg.svd(A[bad], full_matrices=False)
        keep = s > _NULLSPACE_RCOND * s[:, :1]
        Vk = Vh * keep[:, :, None]
        P[bad] = Vk.transpose(0, 2, 1) @ Vk
    return _eye(n) - P


def _secondary_step_batch(J1: FloatArray, J2: FloatArray, e2: FloatArray, q: FloatArray, lo: FloatArray,
                          hi: FloatArray) -> FloatArray:
    """Steps (N, n) toward tasks (J2, e2) inside the null spaces of J1 (N, 3, n) that never leave the limits.

    Per problem: joints resting on a limit that the step pushes outward are left out (the null space
    is taken over the other joints); the step is then shortened, never clamped joint by joint, so it
    stays in the null space and the secondary task cannot undo the primary one.
    """
    N, _, n = J1.shape
    free = np.ones((N, n), dtype=bool)
    dq = np.zeros((N, n))
    todo = np.arange(N)
    for pass_ in range(n):
        if pass_ == 0:  # every problem, every joint free: the masks would multiply by True (exact no-ops)
            f, qt = free, q
            Nm = _nullspace_projectors(J1)
            d = (Nm @ _damped_solve_batch(J2 @ Nm, e2, _SECONDARY_DAMPING)[:, :, None])[:, :, 0]
            dq[:] = d
        else:
            f, qt = free[todo], q[todo]
            mask = f[:, :, None] & f[:, None, :]
            Nm = _nullspace_projectors(J1[todo] * f[:, None, :]) * mask
            d = (Nm @ _damped_solve_batch(J2[todo] @ Nm, e2[todo], _SECONDARY_DAMPING)[:, :, None])[:, :, 0]
            dq[todo] = d
        pushing = f & (((qt <= lo + 1e-9) & (d < 0)) | ((qt >= hi - 1e-9) & (d > 0)))
        more = pushing.any(axis=1)
        if not more.any():
            break
        free[todo[more]] &= ~pushing[more]
        todo = todo[more]
    room = np.full((N, n), np.inf)  # the largest fraction of dq that keeps each joint inside its limits
    np.divide(hi - q, dq, out=room, where=dq > 0)
    np.divide(lo - q, dq, out=room, where=dq < 0)
    return np.clip(room.min(axis=1), 0.0, 1.0)[:, None] * dq


def _solve_batch(arm: ArmModel, p_target: FloatArray, R_target: FloatArray | None, q0: FloatArray, mode: IkMode,
                 prm: IkParams) -> IkResult:
    """IK for N independent targets (N, 3) / (N, 3, 3), each from its own seed q0 (N, n).

    The damped least-squares iteration of :func:`solve_ik_batch`, run for every target at once: one
    batched FK/Jacobian and one stacked linear solve per iteration; a target leaves the batch when it stops.
    """
    N = len(p_target)
    if R_target is not None:
        R_target = np.ascontiguousarray(R_target)  # the layout its row copies had: matmul sees the same
    lo, hi = arm.lower_rad, arm.upper_rad
    w = prm.rot_weight_m_per_rad
    full_pose = mode == "pose" and R_target is not None
    q = np.clip(np.asarray(q0, dtype=np.float64), lo, hi)
    pos_err, rot_err = np.full(N, np.nan), np.full(N, np.nan)
    iters = np.zeros(N, dtype=np.int64)
    secondary_done = np.zeros(N, dtype=bool)
    act = np.arange(N)
    for it in range(prm.max_iters + 1):
        if not act.size:
            break
        # While every target iterates (always, for one target), rows are views instead of copies. The
        # values are the same; where a copy fed a matrix product, a contiguous copy still does.
        rows = slice(None) if len(act) == N else act
        qa = q[rows]
        p, R, J = arm.ee_poses_and_jacobians(qa)
        e_p = p_target[rows] - p
        pe = _row_norms(e_p)
        pos_err[rows] = pe
        e_r = None
        if R_target is not None:
            e_r = rotation_log(R_target[rows] @ R.transpose(0, 2, 1))
            re = _row_norms(e_r)
            rot_err[rows] = re
        if it == prm.max_iters:
            iters[rows] = it
            break
        if full_pose:
            assert e_r is not None
            stop = (pe < prm.tol_pos_m) & (re < prm.tol_rot_rad)
            go = ~stop
            Jw = np.concatenate([J[go, :3], w * J[go, 3:]], axis=1)
            dq = _limited_step_batch(Jw, np.concatenate([e_p[go], w * e_r[go]], axis=1), qa[go], lo, hi,
                                     prm.damping)
        else:
            # Position first; the orientation (if given) only in the position task's null space,
            # in short steps; the last iterations polish the position alone.
            dq = np.zeros(qa.shape)
            need = pe >= prm.tol_pos_m
            if need.any():
                nd = slice(None) if need.all() else need  # _limited_step_batch copies its rows itself
                dq[nd] = _limited_step_batch(J[nd, :3], e_p[nd], qa[nd], lo, hi, prm.damping)
            secondary = np.zeros(len(act), dtype=bool)
            if e_r is not None and it < prm.max_iters - _POLISH_ITERS:
                secondary = ~secondary_done[act]
            if secondary.any():
                assert e_r is not None
                s: slice | NDArray[np.intp] = slice(None) if secondary.all() else np.flatnonzero(secondary)
                Jr = np.ascontiguousarray(J[s, 3:])
                e2 = e_r[s] - (Jr @ np.ascontiguousarray(dq[s, :, None]))[:, :, 0]
                dq2 = _secondary_step_batch(np.ascontiguousarray(J[s, :3]), Jr, e2, qa[s] + dq[s], lo, hi)
                size = np.abs(dq2).max(axis=1)
                finished = size < _SECONDARY_STEP_TOL
                secondary_done[act[s][finished]] = True
                big = ~finished
                dq[big if isinstance(s, slice) else s[big]] += (
                    dq2[big] * np.minimum(1.0, _SECONDARY_MAX_STEP_RAD / size[big])[:, None])
            stop = (pe < prm.tol_pos_m) & ~secondary
            go = ~stop
            if not go.all():
                dq = dq[go]
        iters[act[stop]] = it
        step = np.abs(dq).max(axis=1, initial=0.0)
        dq *= np.where(step > prm.max_step_rad, prm.max_step_rad / np.maximum(step, 1e-300), 1.0)[:, None]
        if go.all():
            q[rows] = np.clip(qa + dq, lo, hi)
        else:
            act = act[go]
            q[act] = np.clip(qa[go] + dq, lo, hi)
    if full_pose:
        residual = np.hypot(pos_err, w * rot_err)
        ok = (pos_err < prm.tol_pos_m) & (rot_err < prm.tol_rot_rad)
    else:
        residual = pos_err.copy()
        ok = pos_err < prm.tol_pos_m
    return IkResult(q_rad=q, residual=residual, pos_err_m=pos_err, rot_err_rad=rot_err, success=ok,
                    iterations=iters)


def _ik_inputs(arm: ArmModel, p_world_target: FloatArray, R_world_target: FloatArray | None, mode: str
               ) -> tuple[FloatArray, FloatArray | None]:
    if mode not in IK_MODES:
        raise ValueError(f"unknown IK mode {mode!r}; valid: {', '.join(IK_MODES)}")
    p_t = np.asarray(p_world_target, dtype=np.float64).reshape(-1, 3)
    R_t = None if R_world_target is None else np.asarray(R_world_target, dtype=np.float64).reshape(-1, 3, 3)
    if R_t is not None and len(R_t) != len(p_t):
        raise ValueError(f"{len(p_t)} position targets but {len(R_t)} rotation targets")
    return p_t, R_t


def solve_ik_batch(arm: ArmModel, p_world_target: FloatArray, R_world_target: FloatArray | None,
                   q_seed: FloatArray, *, mode: IkMode = "pose", params: IkParams | None = None) -> IkResult:
    """Damped least-squares IK for N independent EE targets, each from its own seed, solved together.

    Args:
        arm: the arm model.
        p_world_target: (N, 3) target EE positions in the world frame, m.
        R_world_target: (N, 3, 3) target EE orientations in the world frame, or None (position only).
        q_seed: (N, n) rad, the seed of each target.
        mode: one of :data:`flowpro_data.recipe.IK_MODES`. ``"pose"`` minimises position and
            orientation error together (6-D, the rotation weighted by ``params.rot_weight_m_per_rad``);
            use it for 6+ DOF arms (UR5, Panda) or targets known to be reachable. ``"position"`` is for
            5-DOF arms such as the SO-101, which cannot reach every orientation: the position is solved
            exactly (the primary task) and the orientation, if given, is approached as far as the
            remaining freedom allows, through the null space of the position Jacobian, so it never
            costs position accuracy. Success then means the position tolerance is met. A recipe's arm
            names its mode (``ik_mode``, :attr:`ArmModel.ik_mode`).
        params: solver settings.

    Every iterate is clipped into the joint limits, and joints resting on a limit that the step
    pushes further are frozen for that step, so solutions always respect the limits. All targets are
    iterated at once (one batched FK/Jacobian and one stacked solve per iteration), so a batch costs
    little more than one target, and a target's result does not depend on the others in the batch.
    """
    prm = params or IkParams()
    p_t, R_t = _ik_inputs(arm, p_world_target, R_world_target, mode)
    q0 = np.asarray(q_seed, dtype=np.float64).reshape(len(p_t), arm.n_joints)
    return _solve_batch(arm, p_t, R_t, q0, mode, prm)


def solve_ik(arm: ArmModel, p_world_target: FloatArray, R_world_target: FloatArray | None,
             q_seed: FloatArray, *, mode: IkMode = "pose", params: IkParams | None = None) -> IkResult:
    """IK for a sequence of T EE targets, each seeded from the previous solution (a trajectory).

    :func:`solve_ik_batch` on one target at a time: target t starts from the solution of target t - 1,
    the first from ``q_seed`` (n,) rad. ``p_world_target`` (T, 3), ``R_world_target`` (T, 3, 3) or None;
    ``mode`` and ``params`` as there. Seeding from the previous solution is what keeps DLS on one branch
    of the IK along a path (from the neutral pose it converges poorly).
    """
    prm = params or IkParams()
    p_t, R_t = _ik_inputs(arm, p_world_target, R_world_target, mode)
    q_prev = np.asarray(q_seed, dtype=np.float64).reshape(1, arm.n_joints)
    steps: list[IkResult] = []
    for t in range(len(p_t)):
        steps.append(_solve_batch(arm, p_t[t:t + 1], None if R_t is None else R_t[t:t + 1], q_prev, mode, prm))
        q_prev = steps[-1].q_rad
    if not steps:
        return _solve_batch(arm, p_t, R_t, np.zeros((0, arm.n_joints)), mode, prm)
    if len(steps) == 1:  # one target (the simulator's per-step call): nothing to join
        return steps[0]
    return IkResult(*(np.concatenate([getattr(r, f.name) for r in steps]) for f in fields(IkResult)))
