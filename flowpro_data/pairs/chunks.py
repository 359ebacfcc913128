"""Action chunks in the dataset's units (joint-position commands), with quality gates.

Conventions (H = chunk horizon in frames):
- the chunk for the state at frame m holds the commands issued at frames m, m+1, ..., m+H-1;
- rejected (tau_l): the policy's recorded actions from m on; the policy was stopped at the intervention,
  so past the end of tau_l the last command is held;
- identical (tau_w states, SFT frames): the recorded actions from m on, held at the end of the
  correction (or of the SFT episode), so a correction chunk never includes the resumed policy;
- chosen (synthetic, for tau_l states): the Cartesian bridge from M to J (interpolate.preferred_chunk)
  solved to joints by IK seeded from M's joints, then the operator's recorded actions after J (exact, no
  IK), held at the end of tau_w.
The bridge starts at M's measured pose (where the robot is) and ends on the pose of the operator's
*command* at J, with the command trajectory's velocity there, so it joins the recorded commands that
follow without a seam. (Ending on the measured state at J instead leaves a jump of the actuator lag,
50-80 ms of motion, which the joint-speed gate rejects.) M' and J are found on measured states.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator

from flowpro_data.kinematics import ArmModel, IkParams, fk, solve_ik
from flowpro_data.pairs.align import ArmPoses
from flowpro_data.pairs.interpolate import BridgeRule, preferred_chunk
from flowpro_data.pairs.robot import RobotKinematics

GATE_REASONS = ("ik_residual", "joint_limit", "joint_speed")


@dataclass(frozen=True)
class ChunkGates:
    """Limits a synthetic chunk must meet; each failure has its reason (GATE_REASONS)."""

    max_ik_error_m: float = 0.005
    max_joint_speed_rad_s: float = 4.0
    ik_mode: str = "position"
    """``position`` for 5-DOF arms like the SO-101 (orientation via the null space); ``pose`` for 6+ DOF."""


@dataclass(frozen=True)
class ChosenChunk:
    actions: np.ndarray  # (H, D) float64
    transition_frame: int  # index of J within tau_w
    bridge_frames: int
    max_ik_error_m: float
    reason: str | None  # None when every gate passed


def held_slice(actions: np.ndarray, start: int, stop: int, horizon: int) -> np.ndarray:
    """actions[start:start + horizon] restricted to [start, stop], the last row held past ``stop``."""
    idx = np.minimum(np.arange(start, start + horizon), stop)
    return actions[idx]


def synthetic_chunk(robot: RobotKinematics, q_state_l: np.ndarray, poses_l: ArmPoses, m: int,
                    command_poses_w: ArmPoses, actions_w: np.ndarray, m_prime: int, horizon: int, fps: int,
                    rule: BridgeRule, gates: ChunkGates) -> ChosenChunk:
    """The chosen chunk for state m of tau_l aligned to m_prime of tau_w (see module docstring).

    ``command_poses_w`` are the EE poses of tau_w's recorded actions (FK of ``actions_w``).
    """
    cart = preferred_chunk(poses_l.p_world_ee, poses_l.R_world_ee, poses_l.g, m, command_poses_w.p_world_ee,
                           command_poses_w.R_world_ee, command_poses_w.g, m_prime, horizon, fps, rule)
    n_bridge = min(cart.bridge_frames, horizon)
    j = cart.transition_index
    out = np.empty((horizon, robot.dim))
    out[n_bridge:] = held_slice(actions_w, j + 1, len(actions_w) - 1, horizon - n_bridge)
    max_err = 0.0
    q_m = q_state_l[m]
    for a, arm in enumerate(robot.arms):
        cols = robot.joint_cols[a]
        q_bridge, err = bridge_joints(arm, cart.p_world_ee[:n_bridge, a], cart.R_world_ee[:n_bridge, a], q_m[cols],
                                      gates)
        out[:n_bridge, cols] = q_bridge
        max_err = max(max_err, float(err.max()) if n_bridge else 0.0)
        gcol = robot.gripper_cols[a]
        if gcol is not None:
            out[:n_bridge, gcol] = robot.gripper_joint_values(a, cart.g[:n_bridge, a])
    reason = gate_reason(robot, q_m, out, max_err, fps, gates)
    return ChosenChunk(out, j, cart.bridge_frames, max_err, reason)


KNOT_EVERY = 4
"""IK is solved at every KNOT_EVERY-th bridge waypoint (and the last); joints in between are interpolated."""


def bridge_joints(arm: ArmModel, p_target: np.ndarray, R_target: np.ndarray, q_start: np.ndarray,
                  gates: ChunkGates) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions (n, J) for bridge targets (n, 3)/(n, 3, 3), and the position error of each (m).

    Solving IK at every waypoint is what costs (orientation is tracked in the null space of a 5-DOF
    arm). The bridge is smooth, so IK runs at knots only and the joints between them follow a
    shape-preserving (PCHIP) interpolation from the start state; FK then checks every waypoint and the
    few that stray more than half the IK gate are solved exactly, seeded from the interpolation.
    """
    n = len(p_target)
    params = IkParams(max_iters=30)
    mode = gates.ik_mode
    knots = sorted(set(range(KNOT_EVERY - 1, n, KNOT_EVERY)) | {n - 1})
    res = solve_ik(arm, p_target[knots], R_target[knots], q_start, mode=mode, params=params)  # type: ignore[arg-type]
    xs = np.array([-1, *knots], dtype=np.float64)
    q = PchipInterpolator(xs, np.vstack([q_start[None], res.q_rad]), axis=0)(np.arange(n, dtype=np.float64))
    q = np.clip(q, arm.lower_rad, arm.upper_rad)
    p_fk, _ = fk(arm, q)
    err = np.linalg.norm(p_fk - p_target, axis=-1)
    for k in np.flatnonzero(err > gates.max_ik_error_m / 2):
        fix = solve_ik(arm, p_target[k:k + 1], R_target[k:k + 1], q[k], mode=mode, params=params)  # type: ignore[arg-type]
        q[k] = fix.q_rad[0]
        err[k] = fix.pos_err_m[0]
    return q, err


def gate_reason(robot: RobotKinematics, q_start: np.ndarray, chunk: np.ndarray, ik_error_m: float, fps: int,
                gates: ChunkGates) -> str | None:
    """The first gate a chunk fails, or None."""
    if ik_error_m > gates.max_ik_error_m:
        return "ik_residual"
    for a, arm in enumerate(robot.arms):
        q = chunk[:, robot.joint_cols[a]]
        if (q < arm.lower_rad - 1e-6).any() or (q > arm.upper_rad + 1e-6).any():
            return "joint_limit"
    path = np.vstack([q_start[None], chunk])
    arm_cols = np.concatenate(robot.joint_cols)
    if np.abs(np.diff(path[:, arm_cols], axis=0)).max() * fps > gates.max_joint_speed_rad_s:
        return "joint_speed"
    return None
