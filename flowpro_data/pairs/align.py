"""Weighted pose alignment of the failed states tau_l to the correction tau_w (FlowPRO, arXiv 2606.05468).

d(s, s') = sum over arms [ w_p ||p - p'||_2 + w_q d_geo(R, R') + w_g |g - g'| ]
with p the end-effector position in m, d_geo the SO(3) geodesic angle in rad, g the gripper width
normalised to [0, 1]. Defaults w_p = 1.0, w_q = 0.5, w_g = 0.2 (recipe [alignment]).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from flowpro_data.recipe import AlignmentWeights


@dataclass(frozen=True)
class ArmPoses:
    """End-effector poses of every arm along a trajectory, in the world frame.

    p_world_ee: (T, n_arms, 3) m; R_world_ee: (T, n_arms, 3, 3); g: (T, n_arms) normalised gripper width.
    """

    p_world_ee: np.ndarray
    R_world_ee: np.ndarray
    g: np.ndarray

    def __post_init__(self) -> None:
        T, n_arms = self.p_world_ee.shape[:2]
        if self.R_world_ee.shape != (T, n_arms, 3, 3) or self.g.shape != (T, n_arms):
            raise ValueError(f"inconsistent shapes: p {self.p_world_ee.shape}, R {self.R_world_ee.shape}, "
                             f"g {self.g.shape}")

    def __len__(self) -> int:
        return int(self.p_world_ee.shape[0])

    def at(self, idx: np.ndarray | slice | int) -> ArmPoses:
        sel = np.atleast_1d(np.arange(len(self))[idx])
        return ArmPoses(self.p_world_ee[sel], self.R_world_ee[sel], self.g[sel])


def geodesic_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """SO(3) geodesic angle in rad between rotation stacks (..., 3, 3), robust near 0 and pi."""
    R_rel = np.einsum("...ji,...jk->...ik", R_a, R_b)
    cos = (np.trace(R_rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([R_rel[..., 2, 1] - R_rel[..., 1, 2], R_rel[..., 0, 2] - R_rel[..., 2, 0],
                     R_rel[..., 1, 0] - R_rel[..., 0, 1]], axis=-1)
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.arctan2(sin, np.clip(cos, -1.0, 1.0))


def unit_quaternions(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of rotation matrices (..., 3, 3); sign is irrelevant below (|q . q'|)."""
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(*R.shape[:-2], 4)


def _distance_terms(p_a: np.ndarray, q_a: np.ndarray, g_a: np.ndarray, p_b: np.ndarray, q_b: np.ndarray,
                    g_b: np.ndarray, w: AlignmentWeights) -> np.ndarray:
    """d for one arm over all (a, b) pairs, through matrix products (BLAS) rather than per-pair math.

    ||p - p'||^2 = |p|^2 + |p'|^2 - 2 p.p'; the geodesic angle is 4 atan2(|q - q'|, |q + q'|) with
    |q -+ q'|^2 = 2 -+ 2 |q.q'| for unit quaternions. Both lose only ~1e-8 (m or rad) to cancellation.
    """
    d2 = (p_a**2).sum(1)[:, None] + (p_b**2).sum(1)[None, :] - 2.0 * (p_a @ p_b.T)
    dp = np.sqrt(np.maximum(d2, 0.0))
    dot = np.minimum(np.abs(q_a @ q_b.T), 1.0)
    dq = 4.0 * np.arctan2(np.sqrt(2.0 - 2.0 * dot), np.sqrt(2.0 + 2.0 * dot))
    return w.w_p * dp + w.w_q * dq + w.w_g * np.abs(g_a[:, None] - g_b[None, :])


def pairwise_distance(a: ArmPoses, b: ArmPoses, w: AlignmentWeights) -> np.ndarray:
    """The (len(a), len(b)) matrix of weighted distances d, summed over arms."""
    qa, qb = unit_quaternions(a.R_world_ee), unit_quaternions(b.R_world_ee)
    return sum(_distance_terms(a.p_world_ee[:, k], qa[:, k], a.g[:, k], b.p_world_ee[:, k], qb[:, k], b.g[:, k], w)
               for k in range(a.p_world_ee.shape[1]))


def nearest_on(a: ArmPoses, b: ArmPoses, w: AlignmentWeights, block: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """For every state of ``a`` the index of its nearest state on ``b`` and that distance.

    Vectorised in blocks of ``block`` rows of ``a`` so memory stays O(block * len(b)); ties go to the
    earliest state of ``b``.
    """
    idx = np.empty(len(a), dtype=np.int64)
    dist = np.empty(len(a), dtype=np.float64)
    for start in range(0, len(a), block):
        sl = slice(start, start + block)
        d = pairwise_distance(a.at(sl), b, w)
        idx[sl] = np.argmin(d, axis=1)
        dist[sl] = d[np.arange(d.shape[0]), idx[sl]]
    return idx, dist
