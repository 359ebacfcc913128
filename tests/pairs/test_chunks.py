"""Synthetic chunks computed in batches against straightforward per-state references (float64).

The batched path (all bridges of many interventions solved together) must give what solving each
bridge on its own gives: IK at the knots in sequence, PCHIP in between, an FK check of every waypoint
and an exact solve of the strays.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from flowpro_data.kinematics import ArmModel, IkParams, fk, rotation_log, solve_ik
from flowpro_data.pairs.chunks import (
    BRIDGE_IK,
    ChunkGates,
    RollbackStates,
    bridge_joints,
    bridge_knots,
    closed_on_air,
    command_lead_s,
    command_trajectory,
    gate_reason,
    state_velocity,
    synthetic_chunk,
    synthetic_chunks,
)
from flowpro_data.pairs.interpolate import (
    BridgeRule,
    bridge_plan,
    c1_control_points,
    cubic_bezier,
    ee_velocity,
    pchip_interpolate,
    preferred_chunks,
    slerp,
)
from flowpro_data.pairs.robot import RobotKinematics
from flowpro_data.recipe import ArmSpec, IkMode, load_recipe

RECIPE = load_recipe("sim_bimanual")
H, FPS = RECIPE.chunk_horizon, 30
GATES, RULE = ChunkGates(), BridgeRule()


@pytest.fixture(scope="module")
def robot() -> RobotKinematics:
    return RobotKinematics.from_recipe(RECIPE, list(RECIPE.joint_names or ()), "test")


def _intervention(robot: RobotKinematics, seed: int) -> RollbackStates:
    """A rolled-back policy segment and an operator correction that leaves from its first state.

    Smooth joint paths of both SO-101s around a bent pose; the commands lead the states by two frames.
    """
    rng = np.random.default_rng(seed)
    bent = np.array([0.0, -0.8, 0.9, 0.6, 0.0, 0.5])
    q0 = np.concatenate([bent, bent]) + rng.uniform(-0.2, 0.2, 12)
    t_l, t_w = np.linspace(0, 1, 25)[:, None], np.linspace(0, 1, 40)[:, None]
    q_l = q0 + t_l * rng.uniform(-0.4, 0.4, 12) + 0.05 * np.sin(6 * t_l + rng.uniform(0, 6, 12))
    q_w = q0 + t_w * rng.uniform(-0.6, 0.6, 12)
    a_w = q_w[np.minimum(np.arange(len(q_w)) + 2, len(q_w) - 1)]
    a_l = q_l[np.minimum(np.arange(len(q_l)) + 2, len(q_l) - 1)]
    poses_l, poses_w = robot.poses(q_l), robot.poses(q_w)
    m = np.arange(0, len(q_l), 2)
    m_prime = np.array([int(np.argmin(np.linalg.norm(poses_w.p_world_ee - poses_l.p_world_ee[k], axis=-1).sum(-1)))
                        for k in m])
    return RollbackStates(q_state_l=q_l, poses_l=poses_l, command_poses_w=robot.poses(a_w), actions_w=a_w, m=m,
                          m_prime=m_prime, commands_l=a_l, command_poses_l=robot.poses(a_l), poses_w=poses_w)


def _bridge_reference(arm: ArmModel, p: np.ndarray, R: np.ndarray, q_start: np.ndarray, mode: IkMode
                      ) -> tuple[np.ndarray, np.ndarray]:
    """One bridge the straightforward way: sequential per-knot IK, SciPy's PCHIP, per-waypoint fixes."""
    n = len(p)
    knots = bridge_knots(n)
    q_k = solve_ik(arm, p[knots], R[knots], q_start, mode=mode, params=BRIDGE_IK).q_rad
    q = PchipInterpolator(np.array([-1, *knots], dtype=float), np.vstack([q_start[None], q_k]), axis=0)(np.arange(n))
    q = np.clip(q, arm.lower_rad, arm.upper_rad)
    err = np.linalg.norm(fk(arm, q)[0] - p, axis=-1)
    for k in np.flatnonzero(err > GATES.max_ik_error_m / 2):
        fix = solve_ik(arm, p[k:k + 1], R[k:k + 1], q[k], mode=mode, params=BRIDGE_IK)
        q[k], err[k] = fix.q_rad[0], fix.pos_err_m[0]
    return q, err


def test_pchip_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    for trial in range(300):
        K = int(rng.integers(2, 9))
        x = np.cumsum(rng.uniform(0.2, 3.0, K))
        y = rng.normal(size=(K, 2, 3))
        if trial % 3 == 0:
            y = np.round(y)  # equal neighbours: zero secants and slopes
        x_new = np.linspace(x[0] - 0.5, x[-1] + 0.5, 23)
        np.testing.assert_allclose(pchip_interpolate(x, y, x_new), PchipInterpolator(x, y, axis=0)(x_new),
                                   atol=1e-10)


def test_pchip_keeps_monotone_data_monotone() -> None:
    x = np.array([-1.0, 3.0, 7.0, 9.0])
    y = np.array([0.0, 0.1, 1.0, 1.0])
    v = pchip_interpolate(x, y, np.linspace(-1, 9, 101))
    assert np.all(np.diff(v) >= -1e-12) and v.min() >= 0.0 and v.max() <= 1.0 + 1e-12


def test_batched_cartesian_chunks_match_the_per_state_construction(robot: RobotKinematics) -> None:
    iv = _intervention(robot, 1)
    pl, pw = iv.command_poses_l, iv.command_poses_w
    chunks = preferred_chunks(pl.p_world_ee, pl.R_world_ee, pl.g, iv.m, pw.p_world_ee, pw.R_world_ee, pw.g,
                              iv.m_prime, H, FPS, RULE)
    n_b, j = bridge_plan(pl.p_world_ee, iv.m, pw.p_world_ee, iv.m_prime, FPS, RULE)
    assert len(chunks) == len(iv.m)
    for k, (m, c) in enumerate(zip(iv.m, chunks, strict=True)):
        assert (c.bridge_frames, c.transition_index) == (n_b[k], j[k])
        s = np.arange(0, n_b[k] + 1) / n_b[k]  # step 0 is the start (s = 0), step n_b is J (s = 1)
        nb = min(n_b[k] + 1, H)
        for a in range(2):
            P = c1_control_points(pl.p_world_ee[m, a], ee_velocity(pl.p_world_ee[:, a], m, FPS), pw.p_world_ee[j[k], a],
                                  ee_velocity(pw.p_world_ee[:, a], j[k], FPS), n_b[k] / FPS)
            np.testing.assert_allclose(c.p_world_ee[:nb, a], cubic_bezier(*P, s)[:nb], atol=1e-12)
            np.testing.assert_allclose(c.R_world_ee[:nb, a], slerp(pl.R_world_ee[m, a], pw.R_world_ee[j[k], a], s)[:nb],
                                       atol=1e-12)
        np.testing.assert_allclose(c.p_world_ee[0], pl.p_world_ee[m], atol=1e-12)
        follow = np.minimum(np.arange(j[k] + 1, j[k] + 1 + H - nb), len(pw) - 1)
        np.testing.assert_array_equal(c.p_world_ee[nb:], pw.p_world_ee[follow])


def test_batched_bridges_match_solving_each_bridge_alone(robot: RobotKinematics) -> None:
    ivs = [_intervention(robot, seed) for seed in (2, 3)]
    batched = synthetic_chunks(robot, ivs, H, FPS, RULE, GATES)
    assert [len(c) for c in batched] == [len(iv.m) for iv in ivs]
    checked = 0
    for iv, chunks in zip(ivs, batched, strict=True):
        pl, pw = iv.command_poses_l, iv.command_poses_w
        carts = preferred_chunks(pl.p_world_ee, pl.R_world_ee, pl.g, iv.m, pw.p_world_ee, pw.R_world_ee, pw.g,
                                 iv.m_prime, H, FPS, RULE, p_l_velocity=iv.poses_l.p_world_ee)
        for k, (chosen, cart) in enumerate(zip(chunks, carts, strict=True)):
            nb = min(cart.bridge_frames, H - 1)  # IK'd steps 1 .. n_b
            q_cmd = iv.commands_l[iv.m[k]]
            np.testing.assert_array_equal(chosen.actions[0], q_cmd)  # step 0: the command in force at M
            worst = 0.0
            for a in range(2):
                cols = robot.joint_cols[a]
                p_t, R_t = cart.p_world_ee[1:nb + 1, a], cart.R_world_ee[1:nb + 1, a]
                assert robot.arms[a].ik_mode == "position"  # the SO-101 has 5 DOF and no ik_mode in the recipe
                q_ref, err_ref = _bridge_reference(robot.arms[a], p_t, R_t, q_cmd[cols], "position")
                np.testing.assert_allclose(chosen.actions[1:nb + 1, cols], q_ref, atol=1e-9)
                q_one, err_one = bridge_joints(robot.arms[a], p_t, R_t, q_cmd[cols], GATES)
                np.testing.assert_array_equal(chosen.actions[1:nb + 1, cols], q_one)
                np.testing.assert_allclose(err_one, err_ref, atol=1e-12)
                worst = max(worst, float(err_ref.max()))
                checked += 1
            np.testing.assert_allclose(chosen.max_ik_error_m, worst, atol=1e-12)
            follow = np.minimum(np.arange(cart.transition_index + 1, cart.transition_index + H - nb),
                                len(iv.actions_w) - 1)
            np.testing.assert_array_equal(chosen.actions[nb + 1:], iv.actions_w[follow])
            assert chosen.valid == min(H, cart.bridge_frames + len(iv.actions_w) - cart.transition_index)
            assert chosen.reason == gate_reason(robot, q_cmd, chosen.actions, chosen.max_ik_error_m, FPS, GATES)
            single = synthetic_chunk(robot, iv, k, H, FPS, RULE, GATES)
            np.testing.assert_array_equal(single.actions, chosen.actions)  # batching changes nothing
    assert checked > 40
    assert sum(c.reason is None for cs in batched for c in cs) > 0.5 * sum(len(cs) for cs in batched)


UR5_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
              "wrist_3_joint")


def test_a_six_dof_arm_solves_its_bridges_in_full_pose() -> None:
    # A UR5 with no ik_mode in its spec gets "pose" (6 DOF): its bridge is the full-pose reference, not the
    # position-first one, and every knot meets the orientation tolerance too.
    arm = ArmModel(ArmSpec(name="ur5", robot="ur5", ee_frame="tool0", joints=UR5_JOINTS))
    assert arm.ik_mode == "pose"
    q0 = np.array([0.3, -1.2, 1.4, -1.0, -1.3, 0.2])
    path = q0 + np.linspace(0, 1, H + 1)[1:, None] * np.array([0.4, 0.3, -0.3, 0.8, 0.6, 1.0])
    p, R = fk(arm, path)
    q, err = bridge_joints(arm, p, R, q0, GATES)
    q_pose, err_pose = _bridge_reference(arm, p, R, q0, "pose")
    q_position, _ = _bridge_reference(arm, p, R, q0, "position")
    np.testing.assert_allclose(q, q_pose, atol=1e-9)
    np.testing.assert_allclose(err, err_pose, atol=1e-12)
    assert np.abs(q_position - q_pose).max() > 1e-5  # the two modes give different joints: the test can tell
    knots = bridge_knots(H)
    rot_err = np.linalg.norm(rotation_log(R[knots] @ fk(arm, q[knots])[1].transpose(0, 2, 1)), axis=1)
    assert rot_err.max() < IkParams().tol_rot_rad and err.max() < GATES.max_ik_error_m
    position_first = ArmModel(ArmSpec(name="ur5", robot="ur5", ee_frame="tool0", joints=UR5_JOINTS,
                                      ik_mode="position"))
    np.testing.assert_allclose(bridge_joints(position_first, p, R, q0, GATES)[0], q_position, atol=1e-9)


def test_gate_reasons_in_order(robot: RobotKinematics) -> None:
    q0 = np.tile(np.array([0.0, -0.8, 0.9, 0.6, 0.0, 0.5]), 2)
    calm = np.repeat(q0[None], H, axis=0)
    assert gate_reason(robot, q0, calm, 0.001, FPS, GATES) is None
    assert gate_reason(robot, q0, calm, 0.006, FPS, GATES) == "ik_residual"
    beyond = calm.copy()
    beyond[5:, 1] = robot.arms[0].upper_rad[1] + 0.01
    assert gate_reason(robot, q0, beyond, 0.001, FPS, GATES) == "joint_limit"
    jump = calm.copy()
    jump[0, 2] += 4.5 / FPS  # the first step from the state, at 4.5 rad/s
    assert gate_reason(robot, q0, jump, 0.001, FPS, GATES) == "joint_speed"
    both = jump.copy()
    both[3:, 1] = robot.arms[0].lower_rad[1] - 0.01
    assert gate_reason(robot, q0, both, 0.009, FPS, GATES) == "ik_residual"
    assert gate_reason(robot, q0, both, 0.001, FPS, GATES) == "joint_limit"


def _gripper_widths(robot: RobotKinematics, q: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """q (T, D) with arm 0's gripper set to the normalised widths (T,)."""
    q = q.copy()
    q[:, robot.gripper_cols[0]] = robot.gripper_joint_values(0, widths)
    return q


def test_closed_on_air_chunks_are_gated(robot: RobotKinematics) -> None:
    """The policy's gripper closed on nothing at M (measured width ~0) while the operator holds the object
    all through tau_w (commanded closed, measured stopped at the object's 0.22): following the operator keeps
    the jaws shut on air. The same states with the policy holding too (measured 0.22), or with the operator's
    jaws free (measured = commanded), pass."""
    base = _intervention(robot, 4)
    T_l, T_w = len(base.q_state_l), len(base.actions_w)

    def variant(g_state_l: float, g_state_w: float) -> RollbackStates:
        q_l = _gripper_widths(robot, base.q_state_l, np.full(T_l, g_state_l))
        a_l = _gripper_widths(robot, base.commands_l, np.zeros(T_l))
        q_w = _gripper_widths(robot, base.actions_w, np.full(T_w, g_state_w))  # tau_w's states
        a_w = _gripper_widths(robot, base.actions_w, np.zeros(T_w))
        return RollbackStates(q_state_l=q_l, poses_l=robot.poses(q_l), command_poses_w=robot.poses(a_w), actions_w=a_w,
                              m=base.m, m_prime=base.m_prime, commands_l=a_l, command_poses_l=robot.poses(a_l),
                              poses_w=robot.poses(q_w))

    on_air, holding, free = (synthetic_chunks(robot, [variant(*g)], H, FPS, RULE, GATES)[0]
                             for g in ((0.0, 0.22), (0.22, 0.22), (0.0, 0.0)))
    assert all(c.reason == "closed_on_air" for c in on_air)
    assert not any(c.reason == "closed_on_air" for c in holding + free)
    assert sum(c.reason is None for c in holding) > 0.5 * len(holding)
    # a chunk that opens the jaws past the object's width (a re-grasp) is not closed on air
    widths_m, widths_j, command_j = np.zeros((1, 2)), np.array([[0.22, 0.6]]), np.array([[0.0, 0.6]])
    shut, opens = np.zeros((1, H, 2)), np.zeros((1, H, 2))
    opens[0, 5:15, 0] = 0.9
    assert closed_on_air(widths_m, widths_j, command_j, shut, GATES).tolist() == [True]
    assert closed_on_air(widths_m, widths_j, command_j, opens, GATES).tolist() == [False]
    q0 = np.tile(np.array([0.0, -0.8, 0.9, 0.6, 0.0, 0.5]), 2)
    calm = np.repeat(q0[None], H, axis=0)
    assert gate_reason(robot, q0, calm, 0.001, FPS, GATES, on_air=True) == "closed_on_air"
    assert gate_reason(robot, q0, calm, 0.006, FPS, GATES, on_air=True) == "ik_residual"


def test_command_lead_of_a_first_order_servo_is_its_time_constant(robot: RobotKinematics) -> None:
    """A first-order servo (qdot = (a - q) / T_c, simulated at 1 kHz) tracking smooth commands: the commands
    lead its states by T_c, and the command trajectory rebuilt from the states alone lies on the commands."""
    T_c, fps, sub = 0.065, 30, 1000 // 30
    t = np.arange(0, 4, 1 / (fps * sub))
    a = np.tile(np.array([0.0, -0.8, 0.9, 0.6, 0.0, 0.5]), 2) + 0.3 * np.sin(2 * t[:, None] + np.arange(12))
    q = np.empty_like(a)
    q[0] = a[0]
    for i in range(1, len(t)):
        q[i] = q[i - 1] + (a[i - 1] - q[i - 1]) * (t[1] - t[0]) / T_c
    q, a = q[::sub], a[::sub]
    episode = np.zeros(len(q), dtype=np.int64)
    episode[len(q) // 2:] = 1  # two episodes: no difference across their border
    v = state_velocity(q, episode, fps)
    np.testing.assert_allclose(v[len(q) // 2], (q[len(q) // 2 + 1] - q[len(q) // 2]) * fps)
    lead = command_lead_s(robot, q, a, v)
    assert lead == pytest.approx(T_c, rel=0.1)
    cmd = command_trajectory(robot, q, v, a, lead)
    cols = np.concatenate(robot.joint_cols)
    assert np.abs(cmd[10:-10, cols] - a[10:-10, cols]).max() < 0.25 * np.abs(q[10:-10, cols] - a[10:-10, cols]).max()
    np.testing.assert_array_equal(cmd[:, [c for c in robot.gripper_cols if c is not None]],
                                  np.clip(a[:, [5, 11]], *robot.arms[0].gripper_limits_rad))
