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
    gate_reason,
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
    poses_l, poses_w = robot.poses(q_l), robot.poses(q_w)
    m = np.arange(0, len(q_l), 2)
    m_prime = np.array([int(np.argmin(np.linalg.norm(poses_w.p_world_ee - poses_l.p_world_ee[k], axis=-1).sum(-1)))
                        for k in m])
    return RollbackStates(q_l, poses_l, robot.poses(a_w), a_w, m, m_prime)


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
    pl, pw = iv.poses_l, iv.command_poses_w
    chunks = preferred_chunks(pl.p_world_ee, pl.R_world_ee, pl.g, iv.m, pw.p_world_ee, pw.R_world_ee, pw.g,
                              iv.m_prime, H, FPS, RULE)
    n_b, j = bridge_plan(pl.p_world_ee, iv.m, pw.p_world_ee, iv.m_prime, FPS, RULE)
    assert len(chunks) == len(iv.m)
    for k, (m, c) in enumerate(zip(iv.m, chunks, strict=True)):
        assert (c.bridge_frames, c.transition_index) == (n_b[k], j[k])
        s = np.arange(1, n_b[k] + 1) / n_b[k]
        nb = min(n_b[k], H)
        for a in range(2):
            P = c1_control_points(pl.p_world_ee[m, a], ee_velocity(pl.p_world_ee[:, a], m, FPS), pw.p_world_ee[j[k], a],
                                  ee_velocity(pw.p_world_ee[:, a], j[k], FPS), n_b[k] / FPS)
            np.testing.assert_allclose(c.p_world_ee[:nb, a], cubic_bezier(*P, s)[:nb], atol=1e-12)
            np.testing.assert_allclose(c.R_world_ee[:nb, a], slerp(pl.R_world_ee[m, a], pw.R_world_ee[j[k], a], s)[:nb],
                                       atol=1e-12)
        follow = np.minimum(np.arange(j[k] + 1, j[k] + 1 + H - nb), len(pw) - 1)
        np.testing.assert_array_equal(c.p_world_ee[nb:], pw.p_world_ee[follow])


def test_batched_bridges_match_solving_each_bridge_alone(robot: RobotKinematics) -> None:
    ivs = [_intervention(robot, seed) for seed in (2, 3)]
    batched = synthetic_chunks(robot, ivs, H, FPS, RULE, GATES)
    assert [len(c) for c in batched] == [len(iv.m) for iv in ivs]
    checked = 0
    for iv, chunks in zip(ivs, batched, strict=True):
        pl, pw = iv.poses_l, iv.command_poses_w
        carts = preferred_chunks(pl.p_world_ee, pl.R_world_ee, pl.g, iv.m, pw.p_world_ee, pw.R_world_ee, pw.g,
                                 iv.m_prime, H, FPS, RULE)
        for k, (chosen, cart) in enumerate(zip(chunks, carts, strict=True)):
            nb = min(cart.bridge_frames, H)
            q_m = iv.q_state_l[iv.m[k]]
            worst = 0.0
            for a in range(2):
                cols = robot.joint_cols[a]
                p_t, R_t = cart.p_world_ee[:nb, a], cart.R_world_ee[:nb, a]
                assert robot.arms[a].ik_mode == "position"  # the SO-101 has 5 DOF and no ik_mode in the recipe
                q_ref, err_ref = _bridge_reference(robot.arms[a], p_t, R_t, q_m[cols], "position")
                np.testing.assert_allclose(chosen.actions[:nb, cols], q_ref, atol=1e-9)
                q_one, err_one = bridge_joints(robot.arms[a], p_t, R_t, q_m[cols], GATES)
                np.testing.assert_array_equal(chosen.actions[:nb, cols], q_one)
                np.testing.assert_allclose(err_one, err_ref, atol=1e-12)
                worst = max(worst, float(err_ref.max()))
                checked += 1
            np.testing.assert_allclose(chosen.max_ik_error_m, worst, atol=1e-12)
            follow = np.minimum(np.arange(cart.transition_index + 1, cart.transition_index + 1 + H - nb),
                                len(iv.actions_w) - 1)
            np.testing.assert_array_equal(chosen.actions[nb:], iv.actions_w[follow])
            assert chosen.reason == gate_reason(robot, q_m, chosen.actions, chosen.max_ik_error_m, FPS, GATES)
            single = synthetic_chunk(robot, iv.q_state_l, pl, int(iv.m[k]), pw, iv.actions_w, int(iv.m_prime[k]),
                                     H, FPS, RULE, GATES)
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
