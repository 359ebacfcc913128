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

Speed: the IK of the bridges is the cost. Chunks are built in batches (``synthetic_chunks``, many
interventions at once) and every IK step runs over the whole batch (kinematics.solve_ik_batch); each
chunk comes out exactly as if it had been solved alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flowpro_data.kinematics import ArmModel, IkParams, solve_ik_batch
from flowpro_data.pairs.align import ArmPoses
from flowpro_data.pairs.interpolate import BridgeRule, pchip_interpolate, preferred_chunk_arrays
from flowpro_data.pairs.robot import RobotKinematics

GATE_REASONS = ("ik_residual", "joint_limit", "joint_speed")


@dataclass(frozen=True)
class ChunkGates:
    """Limits a synthetic chunk must meet; each failure has its reason (GATE_REASONS)."""

    max_ik_error_m: float = 0.005
    max_joint_speed_rad_s: float = 4.0


@dataclass(frozen=True)
class ChosenChunk:
    actions: np.ndarray  # (H, D) float64
    transition_frame: int  # index of J within tau_w
    bridge_frames: int
    max_ik_error_m: float
    reason: str | None  # None when every gate passed


@dataclass(frozen=True)
class RollbackStates:
    """States m of one intervention's tau_l whose chosen chunks are wanted, aligned to m_prime on tau_w.

    ``q_state_l`` (T_l, D) are tau_l's measured joint vectors and ``poses_l`` their EE poses;
    ``command_poses_w`` are the EE poses of tau_w's recorded actions ``actions_w`` (T_w, D);
    ``m`` and ``m_prime`` (K,) int are frame offsets within tau_l and tau_w.
    """

    q_state_l: np.ndarray
    poses_l: ArmPoses
    command_poses_w: ArmPoses
    actions_w: np.ndarray
    m: np.ndarray
    m_prime: np.ndarray


def held_slice(actions: np.ndarray, start: int, stop: int, horizon: int) -> np.ndarray:
    """actions[start:start + horizon] restricted to [start, stop], the last row held past ``stop``."""
    idx = np.minimum(np.arange(start, start + horizon), stop)
    return actions[idx]


def synthetic_chunk(robot: RobotKinematics, q_state_l: np.ndarray, poses_l: ArmPoses, m: int,
                    command_poses_w: ArmPoses, actions_w: np.ndarray, m_prime: int, horizon: int, fps: int,
                    rule: BridgeRule, gates: ChunkGates) -> ChosenChunk:
    """The chosen chunk for state m of tau_l aligned to m_prime of tau_w (see module docstring).

    ``command_poses_w`` are the EE poses of tau_w's recorded actions (FK of ``actions_w``). One state
    of :func:`synthetic_chunks`, which costs far less per chunk for many chunks.
    """
    states = RollbackStates(q_state_l, poses_l, command_poses_w, actions_w, np.array([m]), np.array([m_prime]))
    return synthetic_chunks(robot, [states], horizon, fps, rule, gates)[0][0]


def synthetic_chunks(robot: RobotKinematics, interventions: Sequence[RollbackStates], horizon: int, fps: int,
                     rule: BridgeRule, gates: ChunkGates) -> list[list[ChosenChunk]]:
    """The chosen chunks of the given states of many interventions: one list per intervention, in order.

    Each chunk is what :func:`synthetic_chunk` defines. The Cartesian bridges of an intervention are
    built together (:func:`preferred_chunk_arrays`), and the IK of all bridges of all interventions
    runs as one batch per arm (:func:`bridge_joints_padded`), which is where the time goes. All B
    chunks are held as arrays (B, H, ...) padded past each bridge.
    """
    step = np.arange(horizon)
    carts, follows, starts = [], [], []
    for iv in interventions:
        pl, pw = iv.poses_l, iv.command_poses_w
        c = preferred_chunk_arrays(pl.p_world_ee, pl.R_world_ee, pl.g, iv.m, pw.p_world_ee, pw.R_world_ee, pw.g,
                                   iv.m_prime, horizon, fps, rule)
        n_bridge = np.minimum(c.bridge_frames, horizon)
        # after the bridge: the operator's commands from J + 1 on, the last one held (held_slice)
        follow = np.clip(c.transition_index[:, None] + 1 + step[None] - n_bridge[:, None], 0, len(iv.actions_w) - 1)
        carts.append(c)
        follows.append(iv.actions_w[follow])
        starts.append(iv.q_state_l[np.asarray(iv.m, dtype=np.int64)])
    if not carts:
        return []
    p = np.concatenate([c.p_world_ee for c in carts])
    R = np.concatenate([c.R_world_ee for c in carts])
    g = np.concatenate([c.g for c in carts])
    transition = np.concatenate([c.transition_index for c in carts])
    bridge_frames = np.concatenate([c.bridge_frames for c in carts])
    n_bridge = np.minimum(bridge_frames, horizon)
    out = np.concatenate(follows)  # (B, H, D)
    q_start = np.concatenate(starts)  # (B, D)
    in_bridge = step[None] < n_bridge[:, None]  # (B, H)
    max_err = np.zeros(len(out))
    for a, arm in enumerate(robot.arms):
        cols = robot.joint_cols[a]
        q_bridge, err = bridge_joints_padded(arm, p[:, :, a], R[:, :, a], n_bridge, q_start[:, cols], gates)
        out[:, :, cols] = np.where(in_bridge[:, :, None], q_bridge, out[:, :, cols])
        max_err = np.maximum(max_err, np.where(in_bridge, err, 0.0).max(axis=1, initial=0.0))
        gcol = robot.gripper_cols[a]
        if gcol is not None:
            out[:, :, gcol] = np.where(in_bridge, robot.gripper_joint_values(a, g[:, :, a]), out[:, :, gcol])
    reasons = gate_reasons(robot, q_start, out, max_err, fps, gates)
    chosen: list[list[ChosenChunk]] = []
    b = 0
    for iv in interventions:
        chosen.append([ChosenChunk(out[i], int(transition[i]), int(bridge_frames[i]), float(max_err[i]), reasons[i])
                       for i in range(b, b + len(iv.m))])
        b += len(iv.m)
    return chosen


KNOT_EVERY = 4
"""IK is solved at every KNOT_EVERY-th bridge waypoint (and the last); joints in between are interpolated."""

BRIDGE_IK = IkParams(max_iters=30)


def bridge_knots(n: int) -> list[int]:
    """Waypoints of an n-step bridge solved by IK: every KNOT_EVERY-th and the last."""
    return sorted(set(range(KNOT_EVERY - 1, n, KNOT_EVERY)) | {n - 1}) if n else []


def bridge_joints(arm: ArmModel, p_target: np.ndarray, R_target: np.ndarray, q_start: np.ndarray,
                  gates: ChunkGates) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions (n, J) for bridge targets (n, 3)/(n, 3, 3), and the position error of each (m).

    Solving IK at every waypoint is what costs (orientation is tracked in the null space of a 5-DOF
    arm). The bridge is smooth, so IK runs at knots only and the joints between them follow a
    shape-preserving (PCHIP) interpolation from the start state; FK then checks every waypoint and the
    few that stray more than half the IK gate are solved exactly, seeded from the interpolation.
    One bridge of :func:`bridge_joints_padded`.
    """
    n = len(p_target)
    q, err = bridge_joints_padded(arm, np.asarray(p_target)[None], np.asarray(R_target)[None], np.array([n]),
                                  np.asarray(q_start)[None], gates)
    return q[0], err[0]


def bridge_joints_padded(arm: ArmModel, p_target: np.ndarray, R_target: np.ndarray, lengths: np.ndarray,
                         q_start: np.ndarray, gates: ChunkGates) -> tuple[np.ndarray, np.ndarray]:
    """:func:`bridge_joints` for B bridges of one arm at once: joints (B, H, J) and position errors (B, H) m.

    Bridge b's targets are the first lengths[b] steps of p_target (B, H, 3) and R_target (B, H, 3, 3)
    (the rest is padding, and so is the output there); it starts at q_start[b] (J,). The k-th knots of
    all bridges are solved as one IK batch, each seeded from its own bridge's previous knot (the
    first from the start state), as a per-bridge sequence would be; the strays of all bridges are
    then solved as one more batch. Bridges of equal length share one PCHIP evaluation.
    """
    mode = arm.ik_mode  # the recipe's arm names it (position-first under 6 DOF, full pose from 6)
    B, H = p_target.shape[:2]
    J = arm.n_joints
    lengths = np.asarray(lengths, dtype=np.int64)
    q_start = np.asarray(q_start, dtype=np.float64).reshape(B, J)
    # knot k of bridge b: KNOT_EVERY * k + KNOT_EVERY - 1 for the first n // KNOT_EVERY, then n - 1 unless it is one
    n_regular = lengths // KNOT_EVERY
    extra = (lengths % KNOT_EVERY != 0) & (lengths > 0)
    k_idx = np.arange(H // KNOT_EVERY + 1)[None]
    knot_pos = np.where(k_idx == n_regular[:, None], lengths[:, None] - 1, KNOT_EVERY * k_idx + KNOT_EVERY - 1)
    knot_ok = (k_idx < n_regular[:, None]) | ((k_idx == n_regular[:, None]) & extra[:, None])
    q_knots = np.zeros((B, k_idx.shape[1], J))
    seed = q_start.copy()
    for k in range(k_idx.shape[1]):
        live = np.flatnonzero(knot_ok[:, k])
        if not live.size:
            break
        pos = knot_pos[live, k]
        res = solve_ik_batch(arm, p_target[live, pos], R_target[live, pos], seed[live], mode=mode,
                             params=BRIDGE_IK)
        q_knots[live, k] = res.q_rad
        seed[live] = res.q_rad
    q = np.zeros((B, H, J))
    for n in np.unique(lengths[lengths > 0]).tolist():
        group = np.flatnonzero(lengths == n)
        n_knots = int(n_regular[group[0]] + extra[group[0]])
        xs = np.concatenate([[-1.0], knot_pos[group[0], :n_knots]])
        ys = np.concatenate([q_start[group][None], q_knots[group, :n_knots].transpose(1, 0, 2)])  # (K + 1, G, J)
        q[group, :n] = pchip_interpolate(xs, ys, np.arange(n, dtype=np.float64)).transpose(1, 0, 2)
    q = np.clip(q, arm.lower_rad, arm.upper_rad)
    valid = np.arange(H)[None] < lengths[:, None]
    q_all, p_all = q[valid], p_target[valid]
    err_all = np.linalg.norm(arm.ee_poses(q_all)[0] - p_all, axis=-1)
    stray = np.flatnonzero(err_all > gates.max_ik_error_m / 2)
    if stray.size:
        fix = solve_ik_batch(arm, p_all[stray], R_target[valid][stray], q_all[stray], mode=mode,
                             params=BRIDGE_IK)
        q_all[stray] = fix.q_rad
        err_all[stray] = fix.pos_err_m
    q[valid] = q_all
    err = np.zeros((B, H))
    err[valid] = err_all
    return q, err


def gate_reason(robot: RobotKinematics, q_start: np.ndarray, chunk: np.ndarray, ik_error_m: float, fps: int,
                gates: ChunkGates) -> str | None:
    """The first gate a chunk fails, or None."""
    return gate_reasons(robot, np.asarray(q_start)[None], np.asarray(chunk)[None], np.array([ik_error_m]), fps,
                        gates)[0]


def gate_reasons(robot: RobotKinematics, q_start: np.ndarray, chunks: np.ndarray, ik_error_m: np.ndarray, fps: int,
                 gates: ChunkGates) -> list[str | None]:
    """The first gate each chunk fails (GATE_REASONS order), or None: chunks (B, H, D) from states q_start (B, D).

    ik_residual: the bridge's worst IK position error (m) is over the gate; joint_limit: a joint is out of
    its URDF limits (1e-6 rad slack); joint_speed: a step, the first one from the state included, moves a
    joint faster than the gate (rad/s).
    """
    ik = np.asarray(ik_error_m) > gates.max_ik_error_m
    limit = np.zeros(len(chunks), dtype=bool)
    for a, arm in enumerate(robot.arms):
        q = chunks[:, :, robot.joint_cols[a]]
        limit |= ((q < arm.lower_rad - 1e-6) | (q > arm.upper_rad + 1e-6)).any(axis=(1, 2))
    arm_cols = np.concatenate(robot.joint_cols)
    path = np.concatenate([q_start[:, None, arm_cols], chunks[:, :, arm_cols]], axis=1)
    speed = np.abs(np.diff(path, axis=1)).max(axis=(1, 2)) * fps > gates.max_joint_speed_rad_s
    return [GATE_REASONS[0] if i else GATE_REASONS[1] if lim else GATE_REASONS[2] if s else None
            for i, lim, s in zip(ik.tolist(), limit.tolist(), speed.tolist(), strict=True)]
