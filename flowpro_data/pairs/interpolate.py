"""Smooth Interpolation: the synthetic preferred chunk from a failed state M to the correction tau_w.

The source (RESEARCH.md) fixes the shape (cubic Bezier for position, Slerp for orientation, linear for
the gripper, then tau_w onward) but not the transition point J nor the control points. Our choices:

- Control points from the local velocities, so the path is C1 at both ends:
  P0 = p_M, P3 = p_J, P1 = P0 + v_M * T / 3, P2 = P3 - v_J * T / 3, where T is the bridge duration in s
  and v the end-effector velocities (m/s) of tau_l at M and of tau_w at J. B'(0) / T = v_M and B'(1) / T = v_J.
- J is a look-ahead from M' (M's nearest state on tau_w) bounded by the correction's own speed: the
  bridge must cover ||p_M - p_M'|| at no more than the operator's speed near M', so it lasts
  n_b = clip(ceil(fps * gap_m / max(v_corr, v_floor)), min_bridge, max_bridge) frames and J = M' + n_b
  (clamped to the end of tau_w). Going no faster than the correction keeps the chunk dynamically like
  the demonstrations, and looking ahead (rather than jumping to M') avoids a backwards kink when M lags
  behind the correction. Since J moves ahead as the bridge lengthens, n_b is increased until it also
  covers ||p_M - p_J|| at that speed (a few fixed-point steps, capped at max_bridge). ``BridgeRule`` holds
  the knobs.
- After J the chunk follows tau_w; when tau_w runs out it holds tau_w's last pose (the operator's final
  state), so every chunk has exactly H steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BridgeRule:
    """How the transition point J and the bridge length are chosen (see module docstring)."""

    min_bridge: int = 3
    max_bridge: int = 30
    v_floor_m_s: float = 0.02

    def __post_init__(self) -> None:
        if not 1 <= self.min_bridge <= self.max_bridge:
            raise ValueError(f"need 1 <= min_bridge <= max_bridge, got {self.min_bridge}, {self.max_bridge}")
        if self.v_floor_m_s <= 0:
            raise ValueError(f"v_floor_m_s must be > 0, got {self.v_floor_m_s}")

    def bridge_frames(self, gap_m: float, v_corr_m_s: float, fps: int) -> int:
        n = math.ceil(fps * gap_m / max(v_corr_m_s, self.v_floor_m_s))
        return int(min(max(n, self.min_bridge), self.max_bridge))


def cubic_bezier(P0: np.ndarray, P1: np.ndarray, P2: np.ndarray, P3: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points of the cubic Bezier curve at parameters s in [0, 1]: (len(s), dim)."""
    s = s[:, None]
    return ((1 - s) ** 3) * P0 + 3 * ((1 - s) ** 2) * s * P1 + 3 * (1 - s) * s**2 * P2 + s**3 * P3


def cubic_bezier_derivative(P0: np.ndarray, P1: np.ndarray, P2: np.ndarray, P3: np.ndarray, s: np.ndarray
                            ) -> np.ndarray:
    """dB/ds at s: (len(s), dim)."""
    s = s[:, None]
    return 3 * (1 - s) ** 2 * (P1 - P0) + 6 * (1 - s) * s * (P2 - P1) + 3 * s**2 * (P3 - P2)


def c1_control_points(p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray, duration_s: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bezier control points whose end tangents match the velocities v0, v1 (m/s) over duration_s."""
    return p0, p0 + v0 * duration_s / 3.0, p1 - v1 * duration_s / 3.0, p1


def _log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of R, accurate near 0 and pi."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return w / 2.0
    if math.pi - angle < 1e-6:
        # axis from the symmetric part: R = 2 a a^T - I
        M = (R + np.eye(3)) / 2.0
        axis = M[np.argmax(np.diag(M))]
        axis = axis / np.linalg.norm(axis)
        return axis * angle
    return w * (angle / (2.0 * math.sin(angle)))


def _exp_so3(w: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if angle < 1e-12:
        return np.eye(3) + K
    K = K / angle
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def slerp(R0: np.ndarray, R1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Geodesic interpolation R0 exp(s log(R0^T R1)) on SO(3): (len(s), 3, 3)."""
    w = _log_so3(R0.T @ R1)
    return np.stack([R0 @ _exp_so3(si * w) for si in s])


@dataclass(frozen=True)
class CartesianChunk:
    """A chunk of H end-effector targets for every arm: p (H, arms, 3) m, R (H, arms, 3, 3), g (H, arms)."""

    p_world_ee: np.ndarray
    R_world_ee: np.ndarray
    g: np.ndarray
    transition_index: int
    bridge_frames: int


def ee_velocity(p: np.ndarray, i: int, fps: int) -> np.ndarray:
    """Central-difference velocity (m/s) of positions p (T, ...) at index i (one-sided at the ends)."""
    lo, hi = max(i - 1, 0), min(i + 1, len(p) - 1)
    if hi == lo:
        return np.zeros_like(p[i])
    return (p[hi] - p[lo]) * fps / (hi - lo)


def preferred_chunk(p_l: np.ndarray, R_l: np.ndarray, g_l: np.ndarray, m: int, p_w: np.ndarray, R_w: np.ndarray,
                    g_w: np.ndarray, m_prime: int, horizon: int, fps: int, rule: BridgeRule) -> CartesianChunk:
    """The synthetic preferred chunk for state m of tau_l, aligned to m_prime on tau_w.

    Arrays are (T, arms, ...) as in ``ArmPoses``. Step k of the chunk is the target for the frame after
    M (k = 1 .. H); the bridge reaches J at step n_b and then follows tau_w[J + 1 ...].
    """
    n_arms = p_l.shape[1]
    speeds = np.linalg.norm(np.diff(p_w, axis=0), axis=-1).max(axis=-1) * fps if len(p_w) > 1 else np.zeros(1)
    lo, hi = max(m_prime - 15, 0), min(m_prime + 16, len(speeds))  # the operator's pace over about 1 s
    v_corr = float(np.median(speeds[lo:hi])) if hi > lo else 0.0
    n_b = rule.bridge_frames(float(np.linalg.norm(p_l[m] - p_w[m_prime], axis=-1).max()), v_corr, fps)
    for _ in range(8):  # J moves ahead as the bridge lengthens: lengthen until it covers M -> J itself
        j = min(m_prime + n_b, len(p_w) - 1)
        needed = rule.bridge_frames(float(np.linalg.norm(p_l[m] - p_w[j], axis=-1).max()), v_corr, fps)
        if needed <= n_b:
            break
        n_b = needed
    j = min(m_prime + n_b, len(p_w) - 1)
    s = np.arange(1, n_b + 1) / n_b
    T = n_b / fps
    p = np.empty((horizon, n_arms, 3))
    R = np.empty((horizon, n_arms, 3, 3))
    g = np.empty((horizon, n_arms))
    n_bridge = min(n_b, horizon)
    for a in range(n_arms):
        P = c1_control_points(p_l[m, a], ee_velocity(p_l[:, a], m, fps), p_w[j, a], ee_velocity(p_w[:, a], j, fps), T)
        p[:n_bridge, a] = cubic_bezier(*P, s)[:n_bridge]
        R[:n_bridge, a] = slerp(R_l[m, a], R_w[j, a], s)[:n_bridge]
        g[:n_bridge, a] = ((1 - s) * g_l[m, a] + s * g_w[j, a])[:n_bridge]
    rest = horizon - n_bridge
    if rest > 0:
        follow = np.minimum(np.arange(j + 1, j + 1 + rest), len(p_w) - 1)  # hold the last pose past the end
        p[n_bridge:] = p_w[follow]
        R[n_bridge:] = R_w[follow]
        g[n_bridge:] = g_w[follow]
    return CartesianChunk(p, R, g, j, n_b)
