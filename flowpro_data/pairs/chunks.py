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

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator

from flowpro_data.kinematics import ArmModel, IkParams, solve_ik_batch
from flowpro_data.pairs.align import ArmPoses
from flowpro_data.pairs.interpolate import BridgeRule, CartesianChunk, preferred_chunks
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
    built together (:func:`preferred_chunks`), and the IK of all bridges of all interventions runs as
    one batch per arm (:func:`bridge_joints_batch`), which is where the time goes.
    """
    carts: list[CartesianChunk] = []
    owner: list[tuple[int, RollbackStates, int]] = []  # (position in interventions, it, state index) of each chunk
    for i_iv, iv in enumerate(interventions):
        pl, pw = iv.poses_l, iv.command_poses_w
        carts += preferred_chunks(pl.p_world_ee, pl.R_world_ee, pl.g, iv.m, pw.p_world_ee, pw.R_world_ee, pw.g,
                                  iv.m_prime, horizon, fps, rule)
        owner += [(i_iv, iv, k) for k in range(len(iv.m))]
    n_bridge = [min(c.bridge_frames, horizon) for c in carts]
    q_m = [iv.q_state_l[int(iv.m[k])] for _, iv, k in owner]
    outs = []
    for (_, iv, _), c, nb in zip(owner, carts, n_bridge, strict=True):
        out = np.empty((horizon, robot.dim))
        out[nb:] = held_slice(iv.actions_w, c.transition_index + 1, len(iv.actions_w) - 1, horizon - nb)
        outs.append(out)
    max_err = np.zeros(len(carts))
    for a, arm in enumerate(robot.arms):
        cols = robot.joint_cols[a]
        q_start = np.stack([q[cols] for q in q_m]) if q_m else np.empty((0, len(cols)))
        bridges = list(zip(carts, n_bridge, strict=True))
        q_bridges, errs = bridge_joints_batch(arm, [c.p_world_ee[:nb, a] for c, nb in bridges],
                                              [c.R_world_ee[:nb, a] for c, nb in bridges], q_start, gates)
        gcol = robot.gripper_cols[a]
        for i, (out, c, nb) in enumerate(zip(outs, carts, n_bridge, strict=True)):
            out[:nb, cols] = q_bridges[i]
            if nb:
                max_err[i] = max(max_err[i], float(errs[i].max()))
            if gcol is not None:
                out[:nb, gcol] = robot.gripper_joint_values(a, c.g[:nb, a])
    chosen: list[list[ChosenChunk]] = [[] for _ in interventions]
    for i, ((i_iv, _, _), c, out) in enumerate(zip(owner, carts, outs, strict=True)):
        reason = gate_reason(robot, q_m[i], out, float(max_err[i]), fps, gates)
        chosen[i_iv].append(ChosenChunk(out, c.transition_index, c.bridge_frames, float(max_err[i]), reason))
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
    One bridge of :func:`bridge_joints_batch`.
    """
    q, err = bridge_joints_batch(arm, [p_target], [R_target], np.asarray(q_start)[None], gates)
    return q[0], err[0]


def bridge_joints_batch(arm: ArmModel, p_targets: Sequence[np.ndarray], R_targets: Sequence[np.ndarray],
                        q_start: np.ndarray, gates: ChunkGates) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """:func:`bridge_joints` for B bridges of one arm at once: joints (n_b, J) and errors (n_b,) per bridge.

    Bridge b has targets p_targets[b] (n_b, 3), R_targets[b] (n_b, 3, 3) and starts at q_start[b] (J,).
    The k-th knots of all bridges are solved as one IK batch, each seeded from its own bridge's
    previous knot (the first from the start state), exactly as a per-bridge sequence would be; the
    strays of all bridges are then solved as one more batch. Bridges of equal length share one PCHIP.
    """
    mode = gates.ik_mode
    B = len(p_targets)
    lengths = [len(p) for p in p_targets]
    knots = [bridge_knots(n) for n in lengths]
    q_knots = [np.empty((len(k), arm.n_joints)) for k in knots]
    seed = np.asarray(q_start, dtype=np.float64).reshape(B, arm.n_joints).copy()
    for k in range(max((len(kn) for kn in knots), default=0)):
        live = [b for b in range(B) if len(knots[b]) > k]
        p = np.stack([p_targets[b][knots[b][k]] for b in live])
        R = np.stack([R_targets[b][knots[b][k]] for b in live])
        res = solve_ik_batch(arm, p, R, seed[live], mode=mode, params=BRIDGE_IK)  # type: ignore[arg-type]
        for i, b in enumerate(live):
            q_knots[b][k] = res.q_rad[i]
        seed[live] = res.q_rad
    q_out: list[np.ndarray] = [np.empty((n, arm.n_joints)) for n in lengths]
    for n in sorted(set(lengths)):
        group = [b for b in range(B) if lengths[b] == n]
        if not n:
            continue
        xs = np.array([-1, *knots[group[0]]], dtype=np.float64)
        ys = np.stack([np.vstack([q_start[b][None], q_knots[b]]) for b in group], axis=1)  # (K + 1, G, J)
        q = PchipInterpolator(xs, ys, axis=0)(np.arange(n, dtype=np.float64))  # (n, G, J)
        for i, b in enumerate(group):
            q_out[b] = np.clip(q[:, i], arm.lower_rad, arm.upper_rad)
    q_all = np.concatenate(q_out) if B else np.empty((0, arm.n_joints))
    p_all = np.concatenate(p_targets) if B else np.empty((0, 3))
    R_all = np.concatenate(R_targets) if B else np.empty((0, 3, 3))
    p_fk, _ = arm.ee_poses(q_all)
    err_all = np.linalg.norm(p_fk - p_all, axis=-1)
    stray = np.flatnonzero(err_all > gates.max_ik_error_m / 2)
    if stray.size:
        fix = solve_ik_batch(arm, p_all[stray], R_all[stray], q_all[stray], mode=mode,  # type: ignore[arg-type]
                             params=BRIDGE_IK)
        q_all[stray] = fix.q_rad
        err_all[stray] = fix.pos_err_m
    bounds = np.cumsum([0, *lengths])
    return ([q_all[bounds[b]:bounds[b + 1]] for b in range(B)], [err_all[bounds[b]:bounds[b + 1]] for b in range(B)])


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
