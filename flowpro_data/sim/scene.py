"""The simulated table scene: layout constants, the cube's state, and initial placements.

World frame: the table surface is z = 0, x points away from the arms' bases (which sit at the
recipe's ``base_xyz``, for sim_bimanual (0, +-0.25, 0)), y to the left arm, z up; metres, radians.
The bin stands between the two arms, so each arm has to carry the cube sideways to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

CUBE_SIZE_M: Final = 0.03
"""Edge length of the cube (m)."""
TABLE_X_M: Final = (-0.12, 0.52)
"""Table extent along x (m)."""
TABLE_Y_M: Final = (-0.52, 0.52)
"""Table extent along y (m)."""
BIN_CENTER_XY_M: Final = (0.20, 0.0)
BIN_HALF_SIZE_M: Final = 0.055
"""Half the bin's inner footprint (a square), m; the success test uses this footprint."""
BIN_WALL_HEIGHT_M: Final = 0.04
BIN_FLOOR_Z_M: Final = 0.004
GRAVITY_M_S2: Final = 9.81


@dataclass(frozen=True)
class PlacementRange:
    """Where initial cube placements are drawn: x (m), |y| (m, mirrored to either arm's side), yaw (rad)."""

    x_m: tuple[float, float]
    abs_y_m: tuple[float, float]
    yaw_rad: tuple[float, float] = (-np.pi / 4, np.pi / 4)


IN_DISTRIBUTION: Final = PlacementRange(x_m=(0.14, 0.28), abs_y_m=(0.12, 0.32))
"""The placements the base policy was (notionally) trained on."""
OUT_OF_DISTRIBUTION: Final = PlacementRange(x_m=(0.08, 0.34), abs_y_m=(0.085, 0.38))
"""A wider range around it, still reachable by the SO-101 and clear of the bin."""


@dataclass(frozen=True)
class Placement:
    """An initial cube pose on the table: centre x, y (m) and yaw about z (rad)."""

    x_m: float
    y_m: float
    yaw_rad: float

    @property
    def xyz_m(self) -> FloatArray:
        return np.array([self.x_m, self.y_m, CUBE_SIZE_M / 2])


def sample_placement(rng: np.random.Generator, ood: bool = False) -> Placement:
    """A uniform draw from the in-distribution (or, with ``ood``, the wider) placement range."""
    rng_range = OUT_OF_DISTRIBUTION if ood else IN_DISTRIBUTION
    x = rng.uniform(*rng_range.x_m)
    abs_y = rng.uniform(*rng_range.abs_y_m)
    side = 1.0 if rng.random() < 0.5 else -1.0
    yaw = rng.uniform(*rng_range.yaw_rad)
    return Placement(x_m=float(x), y_m=float(side * abs_y), yaw_rad=float(yaw))


def in_bin_footprint(xy_m: FloatArray | tuple[float, float]) -> bool:
    """True when a point (the cube centre) lies inside the bin's inner footprint."""
    dx = abs(float(xy_m[0]) - BIN_CENTER_XY_M[0])
    dy = abs(float(xy_m[1]) - BIN_CENTER_XY_M[1])
    return dx <= BIN_HALF_SIZE_M and dy <= BIN_HALF_SIZE_M


def support_height_m(xy_m: FloatArray) -> float:
    """Height of the cube centre when it rests at ``xy_m``: on the bin floor or on the table."""
    floor = BIN_FLOOR_Z_M if in_bin_footprint(xy_m) else 0.0
    return floor + CUBE_SIZE_M / 2


def yaw_rotation(yaw_rad: float) -> FloatArray:
    """(3, 3) rotation about world z."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(R: FloatArray) -> float:
    """Yaw (rad) of a rotation's x axis projected onto the table."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


CUBE_FEATURE_NAMES: tuple[str, ...] = ("cube_x_m", "cube_y_m", "cube_z_m", "cube_cos4yaw", "cube_sin4yaw")
"""The simulator's environment state (observation.environment_state): the cube centre in the world frame
and its yaw as (cos 4 psi, sin 4 psi), which is smooth and the same for the four yaws a cube looks alike at,
so linear resampling and a policy's input never see a wrap-around."""


def cube_features(xyz_m: FloatArray, yaw_rad: float) -> FloatArray:
    """(5,) environment-state vector of a cube pose (CUBE_FEATURE_NAMES)."""
    return np.array([*np.asarray(xyz_m, dtype=np.float64)[:3], np.cos(4 * yaw_rad), np.sin(4 * yaw_rad)])


@dataclass(frozen=True)
class CubeState:
    """The cube: pose in the world, which arm holds it, its pose in that arm's EE frame, fall speed.

    Attributes:
        T_world_cube: (4, 4) pose of the cube centre.
        held_by: index of the arm holding it (0 left, 1 right) or -1.
        T_ee_cube: (4, 4) the cube in the holding arm's EE frame (identity when not held).
        vz_m_s: vertical speed while falling (m/s, negative downward).
    """

    T_world_cube: FloatArray
    held_by: int = -1
    T_ee_cube: FloatArray = field(default_factory=lambda: np.eye(4))
    vz_m_s: float = 0.0

    @property
    def xyz_m(self) -> FloatArray:
        return self.T_world_cube[:3, 3]

    @property
    def yaw_rad(self) -> float:
        return yaw_of(self.T_world_cube[:3, :3])

    @staticmethod
    def resting(placement: Placement) -> CubeState:
        T = np.eye(4)
        T[:3, :3] = yaw_rotation(placement.yaw_rad)
        T[:3, 3] = placement.xyz_m
        return CubeState(T_world_cube=T)

    def resting_on_support(self) -> bool:
        """Not held, not falling, and at its support height."""
        return (self.held_by < 0 and self.vz_m_s == 0.0
                and abs(self.xyz_m[2] - support_height_m(self.xyz_m[:2])) < 1e-6)
