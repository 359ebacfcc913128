"""flowpro_data.kinematics on real URDFs (example-robot-data): SO-101 (5 DOF) and UR5 (6 DOF)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from flowpro_data.errors import RecipeError
from flowpro_data.kinematics import (
    ArmModel,
    IkParams,
    base_pose,
    fk,
    frame_jacobian,
    gripper_q_from_width,
    gripper_width,
    rotation_log,
    solve_ik,
    solve_ik_batch,
)
from flowpro_data.recipe import ArmSpec, load_recipe

UR5_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
              "wrist_3_joint")
FAST = settings(max_examples=20, deadline=None, derandomize=True)


@pytest.fixture(scope="module")
def so101() -> ArmModel:
    """The sim recipe's right arm: SO-101 at (0, -0.25, 0)."""
    return ArmModel(load_recipe().arms[1])


@pytest.fixture(scope="module")
def ur5() -> ArmModel:
    """A UR5 with a rotated, shifted base, so the world-frame handling is exercised."""
    return ArmModel(ArmSpec(name="ur5", robot="ur5", ee_frame="tool0", joints=UR5_JOINTS,
                            base_xyz=(0.1, -0.2, 0.3), base_rpy=(0.1, -0.2, 0.7)))


@pytest.fixture(scope="module", params=["so101", "ur5"])
def arm(request: pytest.FixtureRequest) -> ArmModel:
    return request.getfixturevalue(request.param)


def random_q(arm: ArmModel, seed: int, margin: float = 0.1) -> np.ndarray:
    """A configuration inside the limits (UR5 limits are +-2 pi: keep to +-3 rad)."""
    lo = np.maximum(arm.lower_rad, -3.0) + margin
    hi = np.minimum(arm.upper_rad, 3.0) - margin
    return np.random.default_rng(seed).uniform(lo, hi)


# ---------------------------------------------------------------------------------------- model
def test_so101_neutral_pose_and_base_offset(so101: ArmModel) -> None:
    # At the neutral pose the SO-101 stretches forward: EE 0.391 m ahead, 0.226 m up, in its base frame.
    p, R = fk(so101, so101.neutral_q()[None])
    np.testing.assert_allclose(p[0], [0.39136, -0.25, 0.22647], atol=1e-4)
    np.testing.assert_allclose(R[0] @ R[0].T, np.eye(3), atol=1e-12)


def test_base_pose_moves_and_turns_the_whole_arm(ur5: ArmModel) -> None:
    at_origin = ArmModel(ArmSpec(name="ur5", robot="ur5", ee_frame="tool0", joints=UR5_JOINTS))
    q = np.stack([random_q(ur5, s) for s in range(5)])
    p0, R0 = fk(at_origin, q)
    p1, R1 = fk(ur5, q)
    T = base_pose((0.1, -0.2, 0.3), (0.1, -0.2, 0.7))
    np.testing.assert_allclose(p1, p0 @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(R1, T[:3, :3] @ R0, atol=1e-12)


def test_rpy_convention_is_z_y_x() -> None:
    T = base_pose((0, 0, 0), (0.3, 0.2, 0.1))
    Rz, Ry, Rx = (pin.utils.rotate(a, v) for a, v in (("z", 0.1), ("y", 0.2), ("x", 0.3)))
    np.testing.assert_allclose(T[:3, :3], Rz @ Ry @ Rx, atol=1e-12)


def test_joint_order_follows_the_spec() -> None:
    spec = load_recipe().arms[0]
    swapped = ArmModel(ArmSpec(name="s", robot="so101", ee_frame=spec.ee_frame,
                               joints=("shoulder_lift", "shoulder_pan", "elbow_flex", "wrist_flex", "wrist_roll")))
    normal = ArmModel(ArmSpec(name="n", robot="so101", ee_frame=spec.ee_frame, joints=spec.joints))
    q = np.array([[0.3, -0.5, 0.2, 0.1, 0.4]])
    np.testing.assert_allclose(fk(swapped, q[:, [1, 0, 2, 3, 4]])[0], fk(normal, q)[0], atol=1e-12)
    np.testing.assert_array_equal(swapped.joint_q_index, [1, 0, 2, 3, 4])


def test_unknown_ee_frame_lists_the_frames() -> None:
    with pytest.raises(RecipeError) as err:
        ArmModel(ArmSpec(name="left", robot="so101", ee_frame="tool_tip", joints=("shoulder_pan",)))
    msg = str(err.value)
    assert "end-effector frame 'tool_tip' is not in so101.urdf" in msg
    assert "gripper_frame_link" in msg and "wrist_link" in msg


def test_unknown_joint_lists_the_joints() -> None:
    with pytest.raises(RecipeError, match=r"joint\(s\) elbow not in so101.urdf; the model has joints: "
                                          r"shoulder_pan, shoulder_lift, elbow_flex"):
        ArmModel(ArmSpec(name="left", robot="so101", ee_frame="gripper_frame_link", joints=("elbow",)))


def test_fk_rejects_a_wrong_shape(so101: ArmModel) -> None:
    with pytest.raises(ValueError, match=r"expected q of shape \(T, 5\), found \(3, 6\)"):
        fk(so101, np.zeros((3, 6)))


def test_gripper_width_normalises_and_inverts(so101: ArmModel) -> None:
    closed, opened = so101.spec.gripper_range
    np.testing.assert_allclose(gripper_width(so101, np.array([closed, opened, 2.5, -1.0])), [0, 1, 1, 0])
    g = np.linspace(0, 1, 7)
    np.testing.assert_allclose(gripper_width(so101, gripper_q_from_width(so101, g)), g, atol=1e-12)


# ---------------------------------------------------------------------------------------- Jacobian
@FAST
@given(seed=st.integers(0, 10_000))
def test_jacobian_matches_finite_differences(arm: ArmModel, seed: int) -> None:
    q = random_q(arm, seed)
    J = frame_jacobian(arm, q)
    h = 1e-6
    J_fd = np.empty_like(J)
    for i in range(arm.n_joints):
        dq = np.zeros(arm.n_joints)
        dq[i] = h
        (p1,), (R1,) = fk(arm, (q + dq)[None])
        (p0,), (R0,) = fk(arm, (q - dq)[None])
        J_fd[:3, i] = (p1 - p0) / (2 * h)
        J_fd[3:, i] = pin.log3(R1 @ R0.T) / (2 * h)  # world-frame angular velocity
    np.testing.assert_allclose(J, J_fd, atol=1e-8)


# ---------------------------------------------------------------------------------------- IK
@FAST
@given(seed=st.integers(0, 10_000))
def test_ik_round_trip_full_pose(arm: ArmModel, seed: int) -> None:
    # Away from the limits (a seed near one can leave DLS at a constrained local minimum) and from
    # singularities (where damped steps converge slowly).
    q_true = random_q(arm, seed, margin=0.3)
    assume(np.linalg.svd(frame_jacobian(arm, q_true), compute_uv=False).min() > 0.03)
    p, R = fk(arm, q_true[None])
    seed_q = arm.clip(q_true + np.random.default_rng(seed + 1).uniform(-0.3, 0.3, arm.n_joints))
    sol = solve_ik(arm, p, R, seed_q, mode="pose")
    assert sol.success.all()
    p2, R2 = arm.ee_pose(sol.q_rad[0])  # Pinocchio's FK, not the solver's numpy chain
    np.testing.assert_allclose(p2, p[0], atol=1e-4)
    assert np.linalg.norm(pin.log3(R2 @ R[0].T)) < 1e-3
    assert sol.residual[0] < 2e-4


@FAST
@given(seed=st.integers(0, 10_000))
def test_ik_position_mode_on_so101(so101: ArmModel, seed: int) -> None:
    q_true = random_q(so101, seed)
    p, R = fk(so101, q_true[None])
    R_tilted = R[0] @ pin.utils.rotate("x", 0.4)  # an orientation a 5-DOF arm generally cannot reach as well
    seed_q = so101.clip(q_true + np.random.default_rng(seed + 1).uniform(-0.3, 0.3, so101.n_joints))
    sol = solve_ik(so101, p, R_tilted[None], seed_q, mode="position")
    assert sol.success.all()
    np.testing.assert_allclose(fk(so101, sol.q_rad)[0], p, atol=1e-4)
    np.testing.assert_allclose(sol.residual, sol.pos_err_m)
    # the orientation is pulled toward the target in the position task's null space:
    # never worse than solving for the position alone from the same seed
    position_only = solve_ik(so101, p, None, seed_q, mode="position")
    R_only = fk(so101, position_only.q_rad)[1][0]
    assert sol.rot_err_rad[0] <= np.linalg.norm(pin.log3(R_tilted @ R_only.T)) + 1e-3


def test_ik_position_mode_reaches_a_reachable_orientation(so101: ArmModel) -> None:
    # Straight down over the table in front of the right arm: reachable by a 5-DOF SO-101.
    z, x = np.array([0.0, 0.0, -1.0]), np.array([-1.0, 0.0, 0.0])
    R_down = np.stack([x, np.cross(z, x), z], axis=1)
    sol = solve_ik(so101, np.array([[0.20, -0.25, 0.05]]), R_down[None], so101.neutral_q(), mode="position")
    assert sol.success[0] and sol.pos_err_m[0] < 1e-4
    assert sol.rot_err_rad[0] < 2e-2


def test_ik_tracks_a_trajectory_seeded_from_the_previous_solution(arm: ArmModel) -> None:
    q0, q1 = random_q(arm, 1, margin=0.4), random_q(arm, 2, margin=0.4)
    q_path = q0 + np.linspace(0, 1, 40)[:, None] * (q1 - q0) * 0.3
    p, R = fk(arm, q_path)
    sol = solve_ik(arm, p, R, q_path[0], mode="pose")
    assert sol.success.all()
    assert sol.q_rad.shape == (40, arm.n_joints) and sol.residual.shape == (40,)
    assert np.abs(np.diff(sol.q_rad, axis=0)).max() < 0.2  # continuous: no jumps between branches
    assert sol.iterations[1:].mean() < 6


@FAST
@given(x=st.floats(-1.5, 1.5), y=st.floats(-1.5, 1.5), z=st.floats(-0.5, 1.5))
def test_ik_solutions_respect_the_joint_limits(arm: ArmModel, x: float, y: float, z: float) -> None:
    target = np.array([[x, y, z]])
    sol = solve_ik(arm, target, None, arm.neutral_q(), mode="position", params=IkParams(max_iters=40))
    assert np.all(sol.q_rad >= arm.lower_rad) and np.all(sol.q_rad <= arm.upper_rad)
    if not sol.success[0]:
        assert sol.pos_err_m[0] >= IkParams().tol_pos_m


def test_ik_reports_unreachable_targets(so101: ArmModel) -> None:
    far = np.array([[2.0, 0.0, 0.5]])  # 2 m away: beyond the SO-101's ~0.4 m reach
    sol = solve_ik(so101, far, None, so101.neutral_q(), mode="position")
    assert not sol.success[0]
    assert sol.pos_err_m[0] > 1.4
    assert np.isnan(sol.rot_err_rad[0])
    assert np.all(sol.q_rad >= so101.lower_rad) and np.all(sol.q_rad <= so101.upper_rad)


def test_ik_rejects_bad_arguments(so101: ArmModel) -> None:
    with pytest.raises(ValueError, match="unknown IK mode"):
        solve_ik(so101, np.zeros((1, 3)), None, so101.neutral_q(), mode="orientation")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="2 position targets but 1 rotation targets"):
        solve_ik(so101, np.zeros((2, 3)), np.eye(3)[None], so101.neutral_q())


# ---------------------------------------------------------------------------------------- batches
def test_batched_fk_and_jacobians_match_pinocchio(arm: ArmModel) -> None:
    q = np.stack([random_q(arm, s, margin=0.0) for s in range(40)])
    p, R, J = arm.ee_poses_and_jacobians(q)
    for t in range(len(q)):
        p_ref, R_ref, J_ref = arm.ee_pose_and_jacobian(q[t])
        np.testing.assert_allclose(p[t], p_ref, atol=1e-12)
        np.testing.assert_allclose(R[t], R_ref, atol=1e-12)
        np.testing.assert_allclose(J[t], J_ref, atol=1e-12)
    np.testing.assert_array_equal(arm.ee_poses(q)[0], p)


def test_batched_fk_with_held_and_prismatic_joints_on_the_chain() -> None:
    # A finger frame of the Panda: joints 4-7 are held at neutral between the arm joints, and the
    # prismatic finger joint is one of the "arm" joints, listed out of chain order.
    arm = ArmModel(ArmSpec(name="p", robot="panda", ee_frame="panda_leftfinger",
                           joints=("panda_joint1", "panda_joint3", "panda_finger_joint1", "panda_joint2")))
    q = np.stack([random_q(arm, s, margin=0.0) for s in range(10)])
    p, R, J = arm.ee_poses_and_jacobians(q)
    for t in range(len(q)):
        p_ref, R_ref, J_ref = arm.ee_pose_and_jacobian(q[t])
        np.testing.assert_allclose(p[t], p_ref, atol=1e-12)
        np.testing.assert_allclose(R[t], R_ref, atol=1e-12)
        np.testing.assert_allclose(J[t], J_ref, atol=1e-12)


def test_rotation_log_matches_pinocchio_at_every_angle() -> None:
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(60, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-7, 1e-4], rng.uniform(0, np.pi, 40),
                             np.pi - np.array([1e-2, 1.1e-3, 9e-4, 1e-5, 1e-9, 1e-12, 0.0]),
                             rng.uniform(0.5, 3.0, 9)])
    Rs = np.stack([pin.exp3(a * th) for a, th in zip(axes, angles, strict=True)])
    w = rotation_log(Rs)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), angles, atol=1e-12)
    for R, wi in zip(Rs, w, strict=True):
        np.testing.assert_allclose(pin.exp3(wi), R, atol=1e-12)  # +-pi axes are both right
        if np.linalg.norm(wi) < np.pi - 1e-6:
            np.testing.assert_allclose(wi, pin.log3(R), atol=1e-12)


def _ik_problems(arm: ArmModel, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n reachable targets with perturbed orientations, seeds 0.3 rad off, a few seeds on a limit."""
    rng = np.random.default_rng(seed)
    q_true = np.stack([random_q(arm, seed * 1000 + i, margin=0.3) for i in range(n)])
    p, R = fk(arm, q_true)
    R = R @ np.stack([pin.exp3(rng.normal(size=3) * 0.2) for _ in range(n)])
    q_seed = arm.clip(q_true + rng.uniform(-0.3, 0.3, q_true.shape))
    q_seed[: n // 10] = arm.lower_rad
    return p, R, q_seed


@pytest.mark.parametrize("mode", ["position", "pose"])
def test_ik_solutions_reach_the_targets_by_pinocchios_own_fk(so101: ArmModel, ur5: ArmModel, mode: str) -> None:
    # The solver iterates on the numpy chain; Pinocchio's forward kinematics checks what it found.
    arm = so101 if mode == "position" else ur5
    p, R, q_seed = _ik_problems(arm, 60, seed=1)
    sol = solve_ik_batch(arm, p, R, q_seed, mode=mode)  # type: ignore[arg-type]
    assert sol.success[len(p) // 10:].mean() > 0.9  # the problems are meaningful (seeds on a limit may fail)
    for t in np.flatnonzero(sol.success):
        p_pin, R_pin = arm.ee_pose(sol.q_rad[t])
        assert np.linalg.norm(p_pin - p[t]) < IkParams().tol_pos_m
        np.testing.assert_allclose(np.linalg.norm(p_pin - p[t]), sol.pos_err_m[t], atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(pin.log3(R[t] @ R_pin.T)), sol.rot_err_rad[t], atol=1e-9)
        if mode == "pose":
            assert sol.rot_err_rad[t] < IkParams().tol_rot_rad
    assert np.all(sol.q_rad >= arm.lower_rad) and np.all(sol.q_rad <= arm.upper_rad)


@pytest.mark.parametrize("mode", ["position", "pose"])
def test_solve_ik_seeds_each_target_from_the_previous_solution(arm: ArmModel, mode: str) -> None:
    # A trajectory solve is the batch solver run on one target at a time, target t seeded from solution t - 1.
    q0, q1 = random_q(arm, 3, margin=0.4), random_q(arm, 4, margin=0.4)
    q_path = q0 + np.linspace(0, 1, 25)[:, None] * (q1 - q0) * 0.5
    p, R = fk(arm, q_path)
    seq = solve_ik(arm, p, R, q_path[0] + 0.05, mode=mode)  # type: ignore[arg-type]
    seeds = np.vstack([(q_path[0] + 0.05)[None], seq.q_rad[:-1]])
    each = solve_ik_batch(arm, p, R, seeds, mode=mode)  # type: ignore[arg-type]
    for f in ("q_rad", "residual", "pos_err_m", "rot_err_rad", "success", "iterations"):
        np.testing.assert_array_equal(getattr(seq, f), getattr(each, f))
    empty = solve_ik(arm, np.zeros((0, 3)), None, q0, mode=mode)  # type: ignore[arg-type]
    assert empty.q_rad.shape == (0, arm.n_joints) and empty.success.shape == (0,)


def test_batched_fk_result_does_not_depend_on_the_batch(arm: ArmModel) -> None:
    # Bitwise: a configuration rounds the same alone and among thousands (no size-dependent BLAS kernels).
    q = np.random.default_rng(5).uniform(np.maximum(arm.lower_rad, -3.0), np.minimum(arm.upper_rad, 3.0),
                                         (3000, arm.n_joints))
    whole = arm.ee_poses_and_jacobians(q)
    for part in (slice(0, 1), slice(1, 2), slice(17, 60), slice(2040, 2060), slice(100, 3000)):
        for x, y in zip(whole, arm.ee_poses_and_jacobians(q[part]), strict=True):
            np.testing.assert_array_equal(x[part], y)


def test_batched_ik_result_does_not_depend_on_the_batch(so101: ArmModel) -> None:
    # What lets build_pairs batch chunks freely and give the same table with any number of workers.
    p, R, q_seed = _ik_problems(so101, 300, seed=2)
    whole = solve_ik_batch(so101, p, R, q_seed, mode="position", params=IkParams(max_iters=30))
    for part in (slice(0, 1), slice(7, 8), slice(3, 20), slice(20, 300)):
        alone = solve_ik_batch(so101, p[part], R[part], q_seed[part], mode="position", params=IkParams(max_iters=30))
        np.testing.assert_array_equal(alone.q_rad, whole.q_rad[part])
        np.testing.assert_array_equal(alone.iterations, whole.iterations[part])


def test_batched_ik_position_only_and_empty_batches(so101: ArmModel) -> None:
    p, _, q_seed = _ik_problems(so101, 12, seed=3)
    sol = solve_ik_batch(so101, p, None, q_seed, mode="position")
    assert sol.success.all() and np.isnan(sol.rot_err_rad).all()
    np.testing.assert_allclose(fk(so101, sol.q_rad)[0], p, atol=1e-4)
    empty = solve_ik_batch(so101, np.zeros((0, 3)), None, np.zeros((0, 5)), mode="position")
    assert empty.q_rad.shape == (0, 5)
    with pytest.raises(ValueError, match="unknown IK mode"):
        solve_ik_batch(so101, p, None, q_seed, mode="orientation")  # type: ignore[arg-type]
