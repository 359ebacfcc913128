"""Alignment and Smooth Interpolation: properties of the distance, the Bezier bridge and Slerp (float64)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flowpro_data.pairs.align import ArmPoses, geodesic_angle, nearest_on, pairwise_distance
from flowpro_data.pairs.interpolate import (
    BridgeRule,
    c1_control_points,
    cubic_bezier,
    cubic_bezier_derivative,
    ee_velocity,
    preferred_chunk,
    slerp,
)
from flowpro_data.recipe import AlignmentWeights

W = AlignmentWeights()
vec3 = st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3).map(np.array)
rotations = st.integers(0, 2**31 - 1).map(lambda s: Rotation.random(random_state=s).as_matrix())


def random_poses(rng: np.random.Generator, T: int, arms: int = 2) -> ArmPoses:
    return ArmPoses(rng.normal(size=(T, arms, 3)), Rotation.random(T * arms, random_state=rng).as_matrix()
                    .reshape(T, arms, 3, 3), rng.uniform(size=(T, arms)))


def test_distance_is_zero_for_identical_states() -> None:
    a = random_poses(np.random.default_rng(0), 20)
    d = pairwise_distance(a, a, W)
    np.testing.assert_allclose(np.diag(d), 0.0, atol=1e-7)
    assert (d >= -1e-12).all()


def test_distance_weights_each_term() -> None:
    R = np.eye(3)[None, None]
    a = ArmPoses(np.zeros((1, 1, 3)), R, np.zeros((1, 1)))
    Rz = Rotation.from_rotvec([0, 0, 0.3]).as_matrix()[None, None]
    b = ArmPoses(np.array([[[0.1, 0, 0]]]), Rz, np.array([[0.5]]))
    np.testing.assert_allclose(pairwise_distance(a, b, W), [[1.0 * 0.1 + 0.5 * 0.3 + 0.2 * 0.5]])


def test_vectorised_nearest_equals_a_brute_force_loop() -> None:
    rng = np.random.default_rng(1)
    a, b = random_poses(rng, 57), random_poses(rng, 43)
    idx, dist = nearest_on(a, b, W, block=16)
    for i in range(len(a)):
        best, best_j = np.inf, -1
        for j in range(len(b)):
            d = 0.0
            for arm in range(2):
                d += W.w_p * np.linalg.norm(a.p_world_ee[i, arm] - b.p_world_ee[j, arm])
                rel = a.R_world_ee[i, arm].T @ b.R_world_ee[j, arm]
                d += W.w_q * np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))
                d += W.w_g * abs(a.g[i, arm] - b.g[j, arm])
            if d < best - 1e-12:
                best, best_j = d, j
        assert idx[i] == best_j
        np.testing.assert_allclose(dist[i], best, atol=1e-6)


@given(rotations, rotations)
def test_geodesic_angle_matches_scipy(Ra: np.ndarray, Rb: np.ndarray) -> None:
    expected = (Rotation.from_matrix(Ra).inv() * Rotation.from_matrix(Rb)).magnitude()
    np.testing.assert_allclose(geodesic_angle(Ra, Rb), expected, atol=1e-6)


@settings(max_examples=100)
@given(vec3, vec3, vec3, vec3, st.floats(0.05, 3.0))
def test_bezier_endpoints_and_end_tangents(p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray,
                                           T: float) -> None:
    P = c1_control_points(p0, v0, p1, v1, T)
    ends = cubic_bezier(*P, np.array([0.0, 1.0]))
    np.testing.assert_allclose(ends, [p0, p1], atol=1e-9)
    tangents = cubic_bezier_derivative(*P, np.array([0.0, 1.0])) / T  # d/dt = d/ds / T
    np.testing.assert_allclose(tangents, [v0, v1], atol=1e-9)


@settings(max_examples=100)
@given(rotations, rotations, st.lists(st.floats(0, 1), min_size=1, max_size=10))
def test_slerp_stays_on_so3_and_on_the_geodesic(R0: np.ndarray, R1: np.ndarray, s: list[float]) -> None:
    s_arr = np.array(s)
    R = slerp(R0, R1, s_arr)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    total = geodesic_angle(R0, R1)
    # on the geodesic: angle(R0, R(s)) + angle(R(s), R1) == angle(R0, R1), and angle(R0, R(s)) = s * total
    np.testing.assert_allclose(geodesic_angle(R0[None], R) + geodesic_angle(R, R1[None]), total, atol=1e-6)
    np.testing.assert_allclose(geodesic_angle(R0[None], R), s_arr * total, atol=1e-6)
    np.testing.assert_allclose(slerp(R0, R1, np.array([0.0, 1.0])), [R0, R1], atol=1e-9)


def _line(T: int, start: np.ndarray, step: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = (start + np.arange(T)[:, None] * step)[:, None]
    R = np.broadcast_to(np.eye(3), (T, 1, 3, 3)).copy()
    g = np.linspace(0.2, 0.8, T)[:, None]
    return p, R, g


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 20), st.integers(0, 30), st.integers(5, 60))
def test_bridge_is_continuous_with_tau_w_at_J(m: int, m_prime: int, H: int) -> None:
    p_l, R_l, g_l = _line(25, np.array([0.0, 0.05, 0.2]), np.array([0.002, 0, 0]))
    p_w, R_w, g_w = _line(40, np.array([0.0, 0.0, 0.2]), np.array([0.004, 0, 0]))
    rule = BridgeRule()
    chunk = preferred_chunk(p_l, R_l, g_l, m, p_w, R_w, g_w, m_prime, H, fps=30, rule=rule)
    assert chunk.p_world_ee.shape == (H, 1, 3) and chunk.R_world_ee.shape == (H, 1, 3, 3)
    j, n_b = chunk.transition_index, chunk.bridge_frames
    assert j == min(m_prime + n_b, 39) and rule.min_bridge <= n_b <= rule.max_bridge
    np.testing.assert_allclose(chunk.p_world_ee[0], p_l[m], atol=1e-12)  # starts on tau_l's pose at M
    np.testing.assert_allclose(chunk.g[0], g_l[m], atol=1e-12)
    if n_b < H:
        np.testing.assert_allclose(chunk.p_world_ee[n_b], p_w[j], atol=1e-12)  # reaches J exactly at step n_b
        np.testing.assert_allclose(chunk.g[n_b], g_w[j], atol=1e-12)
        after = chunk.p_world_ee[n_b + 1:]
        expected = p_w[np.minimum(np.arange(j + 1, j + 1 + len(after)), 39)]
        np.testing.assert_allclose(after, expected, atol=1e-12)  # then follows tau_w, holding its end
    # No jump anywhere, by a bound from the data's own speeds. On the Bezier bridge (duration T = n_b / fps,
    # chord D = |p_J - p_M|, end velocities v_M and v_J): |B'(s)| / T <= |v_M| + |v_J| + 1.5 D / T, so one
    # frame moves at most (|v_M| + |v_J|) / fps + 1.5 D / n_b; after J, at most tau_w's largest step.
    fps = 30
    steps = np.linalg.norm(np.diff(chunk.p_world_ee[:, 0], axis=0), axis=-1)
    v_M = np.linalg.norm(ee_velocity(p_l[:, 0], m, fps))
    v_J = np.linalg.norm(ee_velocity(p_w[:, 0], j, fps))
    D = np.linalg.norm(p_w[j, 0] - p_l[m, 0])
    bridge_bound = (v_M + v_J) / fps + 1.5 * D / n_b
    tau_w_step = np.linalg.norm(np.diff(p_w[:, 0], axis=0), axis=-1).max()
    in_bridge = min(n_b, H - 1)  # steps 0 .. n_b are the bridge (s = k / n_b): steps[:n_b] join two of them
    assert steps[:in_bridge].max(initial=0.0) <= bridge_bound + 1e-12
    assert steps[in_bridge:].max(initial=0.0) <= tau_w_step + 1e-12


def test_bridge_no_faster_than_the_correction() -> None:
    rule = BridgeRule(min_bridge=1, max_bridge=100, v_floor_m_s=0.01)
    assert rule.bridge_frames(gap_m=0.1, v_corr_m_s=0.1, fps=30) == 30  # 0.1 m at 0.1 m/s = 1 s
    assert rule.bridge_frames(gap_m=0.0, v_corr_m_s=0.1, fps=30) == 1
