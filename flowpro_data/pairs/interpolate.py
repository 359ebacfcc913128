"""Smooth Interpolation: the synthetic preferred chunk from a failed state M to the correction tau_w.

FlowPRO (arXiv 2606.05468; docs/method.md) fixes the shape (cubic Bezier for position, Slerp for orientation, linear for
the gripper, then tau_w onward) but not the transition point J nor the control points. Our choices:

- Control points from the local velocities, so the path is C1 at both ends:
  P0 = p_M, P3 = p_J, P1 = P0 + v_M * T / 3, P2 = P3 - v_J * T / 3, where T is the bridge duration in s
  and v the end-effector velocities (m/s) of tau_l at M (measured) and of tau_w's commands at J.
  B'(0) / T = v_M and B'(1) / T = v_J.
- J is a look-ahead from M' (M's nearest state on tau_w) bounded by the correction's own speed: the
  bridge must cover ||p_M - p_M'|| at no more than the operator's speed near M', so it lasts
  n_b = clip(ceil(fps * gap_m / max(v_corr, v_floor)), min_bridge, max_bridge) frames and J = M' + n_b
  (clamped to the end of tau_w). Going no faster than the correction keeps the chunk dynamically like
  the demonstrations, and looking ahead (rather than jumping to M') avoids a backwards kink when M lags
  behind the correction. Since J moves ahead as the bridge lengthens, n_b is increased until it also
  covers ||p_M - p_J|| at that speed (a few fixed-point steps, capped at max_bridge). ``BridgeRule`` holds
  the knobs.
- The bridge lives on the *command* trajectory, as every recorded chunk does: a joint-position command
  leads the measured state by about one servo time constant, so the chunk for state M starts with the
  command in force at M (step 0, s = 0) and reaches the operator's command at J at step n_b (s = 1).
  The poses passed in for tau_l are those of its recorded commands (FK of the actions), and so are tau_w's.
- After J the chunk follows tau_w; when tau_w runs out it holds tau_w's last pose (the operator's final
  state), so every chunk has exactly H steps; ``valid_steps`` says how many of them are real.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flowpro_data.kinematics import rotation_log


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


def _exp_so3(w: np.ndarray, s: np.ndarray) -> np.ndarray:
    """exp([s_k w]) for every s_k: (len(s), 3, 3), by Rodrigues' formula about the fixed axis of w."""
    angle = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    s = np.asarray(s, dtype=np.float64)[:, None, None]
    if angle < 1e-12:
        return np.eye(3) + s * K
    K = K / angle
    return np.eye(3) + np.sin(s * angle) * K + (1 - np.cos(s * angle)) * (K @ K)


def slerp(R0: np.ndarray, R1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Geodesic interpolation R0 exp(s log(R0^T R1)) on SO(3): (len(s), 3, 3)."""
    return R0 @ _exp_so3(_log_so3(R0.T @ R1), s)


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

    Arrays are (T, arms, ...) as in ``ArmPoses`` (command poses, see the module docstring). Step k of the
    chunk is the target in force at frame M + k (k = 0 .. H - 1): step 0 is tau_l's pose at M, the bridge
    reaches J at step n_b and then follows tau_w[J + 1 ...]. One state of :func:`preferred_chunks`.
    """
    return preferred_chunks(p_l, R_l, g_l, np.array([m]), p_w, R_w, g_w, np.array([m_prime]), horizon, fps,
                            rule)[0]


def bridge_plan(p_l: np.ndarray, m: np.ndarray, p_w: np.ndarray, m_prime: np.ndarray, fps: int, rule: BridgeRule
                ) -> tuple[np.ndarray, np.ndarray]:
    """(n_b (K,), J (K,)): the bridge length in frames and the transition index on tau_w of each state m[k].

    See the module docstring: the operator's pace is the median EE speed of tau_w over about 1 s
    around M', and n_b grows until the bridge covers M -> J at that pace.
    """
    speeds = np.linalg.norm(np.diff(p_w, axis=0), axis=-1).max(axis=-1) * fps if len(p_w) > 1 else np.zeros(1)
    last = len(p_w) - 1
    n_b = np.empty(len(m), dtype=np.int64)
    j_out = np.empty(len(m), dtype=np.int64)
    pace: dict[int, float] = {}
    block = max(1, 2**16 // max(p_w[:, :, 0].size, 1))  # states per distance block: a few MB at most
    for k0 in range(0, len(m), block):
        gaps_block = np.linalg.norm(p_l[m[k0:k0 + block], None] - p_w[None], axis=-1).max(axis=-1)  # (k, T_w) m
        for k in range(k0, min(k0 + block, len(m))):
            mp = int(m_prime[k])
            if mp not in pace:
                lo, hi = max(mp - 15, 0), min(mp + 16, len(speeds))  # the operator's pace over about 1 s
                pace[mp] = float(np.median(speeds[lo:hi])) if hi > lo else 0.0
            v_corr = pace[mp]
            gaps = gaps_block[k - k0].tolist()  # M to every state of tau_w, worst arm
            n = rule.bridge_frames(gaps[mp], v_corr, fps)
            for _ in range(8):  # J moves ahead as the bridge lengthens: lengthen until it covers M -> J itself
                needed = rule.bridge_frames(gaps[min(mp + n, last)], v_corr, fps)
                if needed <= n:
                    break
                n = needed
            n_b[k], j_out[k] = n, min(mp + n, last)
    return n_b, j_out


def _central_velocity(p: np.ndarray, i: np.ndarray, fps: int) -> np.ndarray:
    """:func:`ee_velocity` at every index of i: (len(i), ...)."""
    lo, hi = np.maximum(i - 1, 0), np.minimum(i + 1, len(p) - 1)
    span = np.maximum(hi - lo, 1).reshape((-1,) + (1,) * (p.ndim - 1))  # hi == lo only for T = 1: p[hi] - p[lo] = 0
    return (p[hi] - p[lo]) * fps / span


def preferred_chunks(p_l: np.ndarray, R_l: np.ndarray, g_l: np.ndarray, m: np.ndarray, p_w: np.ndarray,
                     R_w: np.ndarray, g_w: np.ndarray, m_prime: np.ndarray, horizon: int, fps: int,
                     rule: BridgeRule, p_l_velocity: np.ndarray | None = None) -> list[CartesianChunk]:
    """:func:`preferred_chunk` for the states m (K,) of one tau_l, aligned to m_prime (K,), computed together
    (``p_l_velocity`` as in :func:`preferred_chunk_arrays`)."""
    c = preferred_chunk_arrays(p_l, R_l, g_l, m, p_w, R_w, g_w, m_prime, horizon, fps, rule, p_l_velocity)
    return [CartesianChunk(c.p_world_ee[k], c.R_world_ee[k], c.g[k], int(c.transition_index[k]),
                           int(c.bridge_frames[k])) for k in range(len(c.bridge_frames))]


@dataclass(frozen=True)
class CartesianChunks:
    """K chunks as arrays: p (K, H, arms, 3) m, R (K, H, arms, 3, 3), g (K, H, arms); J and n_b (K,) int."""

    p_world_ee: np.ndarray
    R_world_ee: np.ndarray
    g: np.ndarray
    transition_index: np.ndarray
    bridge_frames: np.ndarray


def preferred_chunk_arrays(p_l: np.ndarray, R_l: np.ndarray, g_l: np.ndarray, m: np.ndarray, p_w: np.ndarray,
                           R_w: np.ndarray, g_w: np.ndarray, m_prime: np.ndarray, horizon: int, fps: int,
                           rule: BridgeRule, p_l_velocity: np.ndarray | None = None) -> CartesianChunks:
    """The chunks of :func:`preferred_chunks` as arrays (K, H, arms, ...); J and n_b (K,).

    The start tangent is the velocity of ``p_l_velocity`` at m (default ``p_l``): pass the measured poses
    when p_l is an estimated command trajectory, whose own differences amplify the policy's jerk.

    The Bezier bridges, Slerps and gripper ramps of all K chunks and all arms are evaluated at once;
    steps past a bridge take tau_w's poses after J, holding its last one.
    """
    m = np.asarray(m, dtype=np.int64)
    m_prime = np.asarray(m_prime, dtype=np.int64)
    n_b, j = bridge_plan(p_l, m, p_w, m_prime, fps, rule)
    step = np.arange(horizon)
    in_bridge = step[None] <= n_b[:, None]  # (K, H): steps 0 .. n_b, the start and J included
    s = step[None] / n_b[:, None]  # (K, H): bridge parameter of step k (> 1 past the bridge)
    T = (n_b / fps)[:, None, None]
    P0, P3 = p_l[m], p_w[j]  # (K, arms, 3)
    P1 = P0 + _central_velocity(p_l if p_l_velocity is None else p_l_velocity, m, fps) * T / 3.0
    P2 = P3 - _central_velocity(p_w, j, fps) * T / 3.0
    s4 = s[:, :, None, None]
    bezier = (((1 - s4) ** 3) * P0[:, None] + 3 * ((1 - s4) ** 2) * s4 * P1[:, None]
              + 3 * (1 - s4) * s4**2 * P2[:, None] + s4**3 * P3[:, None])
    w = rotation_log((R_l[m].transpose(0, 1, 3, 2) @ R_w[j]).reshape(-1, 3, 3)).reshape(len(m), -1, 3)
    angle = np.linalg.norm(w, axis=-1)  # (K, arms)
    tiny = angle < 1e-12
    K = _skew(w / np.where(tiny, 1.0, angle)[..., None])[:, None]  # (K, 1, arms, 3, 3)
    th = s[:, :, None] * angle[:, None]  # (K, H, arms)
    c1 = np.where(tiny[:, None], s[:, :, None], np.sin(th))[..., None, None]
    c2 = np.where(tiny[:, None], 0.0, 1 - np.cos(th))[..., None, None]
    R_bridge = R_l[m][:, None] @ (np.eye(3) + c1 * K + c2 * (K @ K))
    g_bridge = (1 - s[:, :, None]) * g_l[m][:, None] + s[:, :, None] * g_w[j][:, None]
    follow = np.clip(j[:, None] + step[None] - n_b[:, None], 0, len(p_w) - 1)  # (K, H): J + 1 ... after step n_b
    p = np.where(in_bridge[:, :, None, None], bezier, p_w[follow])
    R = np.where(in_bridge[:, :, None, None, None], R_bridge, R_w[follow])
    g = np.where(in_bridge[:, :, None], g_bridge, g_w[follow])
    return CartesianChunks(p, R, g, j, n_b)


def valid_steps(bridge_frames: np.ndarray, transition_index: np.ndarray, n_w: int, horizon: int) -> np.ndarray:
    """How many leading steps of each chunk are real (K,) int: the bridge's n_b steps before J, then tau_w from J
    to its last state (n_w states); the rest of the H steps holds tau_w's last pose and carries no loss."""
    return np.minimum(np.asarray(bridge_frames) + n_w - np.asarray(transition_index), horizon).astype(np.int32)


def pchip_interpolate(x: np.ndarray, y: np.ndarray, x_new: np.ndarray) -> np.ndarray:
    """Shape-preserving piecewise cubic Hermite interpolation (PCHIP) of y (K, ...) at x (K,), evaluated at x_new.

    Fritsch-Carlson slopes: at an interior point the weighted harmonic mean of the neighbouring secant
    slopes (weights 2 h_right + h_left and h_right + 2 h_left), 0 where they differ in sign or one is 0;
    at the ends the three-point one-sided estimate, set to 0 if its sign differs from the end secant's
    and limited to 3x the end secant where the secants change sign; two points give the straight line.
    This is SciPy's PchipInterpolator, vectorised over any trailing axes of y (one cubic per column)
    without building an interpolator object per call. x must increase strictly; x_new beyond it
    extrapolates the end cubics. Returns (len(x_new), ...).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    h = np.diff(x).reshape((-1,) + (1,) * (y.ndim - 1))  # (K - 1, 1, ...)
    secant = np.diff(y, axis=0) / h
    slope = np.empty_like(y)
    if len(x) == 2:
        slope[:] = secant[0]
    else:
        hl, hr, sl, sr = h[:-1], h[1:], secant[:-1], secant[1:]
        w1, w2 = 2 * hr + hl, hr + 2 * hl
        same = np.sign(sl) * np.sign(sr) > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            slope[1:-1] = np.where(same, (w1 + w2) / (w1 / sl + w2 / sr), 0.0)
        slope[0] = _pchip_end_slope(h[0], h[1], secant[0], secant[1])
        slope[-1] = _pchip_end_slope(h[-1], h[-2], secant[-1], secant[-2])
    x_new = np.asarray(x_new, dtype=np.float64)
    k = np.clip(np.searchsorted(x, x_new, side="right") - 1, 0, len(x) - 2)
    hk = h[k]
    t = (x_new - x[k]).reshape(hk.shape) / hk
    t2, t3 = t * t, t * t * t
    return ((2 * t3 - 3 * t2 + 1) * y[k] + (t3 - 2 * t2 + t) * hk * slope[k] + (-2 * t3 + 3 * t2) * y[k + 1]
            + (t3 - t2) * hk * slope[k + 1])


def _pchip_end_slope(h0: np.ndarray, h1: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """PCHIP's one-sided slope at an end point from the two nearest intervals (widths h, secants s)."""
    d = ((2 * h0 + h1) * s0 - h0 * s1) / (h0 + h1)
    d = np.where(np.sign(d) != np.sign(s0), 0.0, d)
    return np.where((np.sign(s0) != np.sign(s1)) & (np.abs(d) > 3 * np.abs(s0)), 3 * s0, d)


def _skew(v: np.ndarray) -> np.ndarray:
    """Skew matrices [v]x (..., 3, 3) of vectors v (..., 3)."""
    K = np.zeros((*v.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K
