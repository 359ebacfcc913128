"""End-effector motion for the scripted agents: waypoint plans, min-jerk timing, IK tracking, noise.

Both the scripted base policy and the scripted operator move an arm by planning a short list of
EE waypoints (position in the world frame, m; yaw of a downward-pointing gripper, rad; gripper
opening g in [0, 1]) and tracking them with position-priority IK at the control rate. They differ
only in where they aim, how fast they go and whether their hand shakes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from flowpro_data.kinematics import ArmModel, IkParams, solve_ik
from flowpro_data.sim import scene
from flowpro_data.sim.physics import down_rotation
from flowpro_data.sim.scene import FloatArray

HOVER_Z_M: Final = 0.085
"""EE height above the cube before descending (m)."""
GRASP_Z_M: Final = scene.CUBE_SIZE_M / 2
"""EE (jaw centre) height at the grasp: the cube's centre (m)."""
LIFT_Z_M: Final = 0.10
CARRY_Z_M: Final = 0.12
RELEASE_Z_M: Final = 0.09
RETREAT_Z_M: Final = 0.15
CRUISE_SPEED_M_S: Final = 0.25
"""Mean EE speed of the gross moves; durations are distance / speed, at least ``MIN_MOVE_S``."""
MIN_MOVE_S: Final = 0.6
GRIP_OPEN: Final = 1.0
GRIP_CLOSED: Final = 0.0

TRACKING_IK: Final = IkParams(max_iters=30, tol_pos_m=2e-4)
"""IK settings per control step: seeded from the previous step, a few iterations suffice."""


@dataclass(frozen=True)
class Waypoint:
    """Where the EE should be ``duration_s`` after the previous waypoint."""

    p_world_m: FloatArray
    yaw_rad: float
    grip: float
    duration_s: float
    label: str


def min_jerk(s: float) -> float:
    """The minimum-jerk time scaling 10 s^3 - 15 s^4 + 6 s^5 on [0, 1]."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def wrap_angle(a: float) -> float:
    """An angle in (-pi, pi]."""
    return float(np.arctan2(np.sin(a), np.cos(a)))


class EeTrajectory:
    """Waypoints in time from a start pose; ``sample(t)`` gives the EE target ``t`` s after the start."""

    def __init__(self, p_start: FloatArray, yaw_start: float, grip_start: float,
                 waypoints: list[Waypoint]) -> None:
        self.waypoints = waypoints
        self._starts: list[tuple[FloatArray, float, float]] = []
        p, yaw, g = np.asarray(p_start, dtype=np.float64), yaw_start, grip_start
        for w in waypoints:
            self._starts.append((p, yaw, g))
            p, yaw, g = w.p_world_m, yaw + wrap_angle(w.yaw_rad - yaw), w.grip
        self._yaw_end = [s[1] for s in self._starts[1:]] + [yaw]
        self.duration_s = float(sum(w.duration_s for w in waypoints))

    def sample(self, t_s: float) -> tuple[FloatArray, float, float, str]:
        """(p_world (3,) m, yaw rad, grip in [0, 1], label of the current waypoint) at time ``t_s``."""
        t = max(t_s, 0.0)
        for k, w in enumerate(self.waypoints):
            if t <= w.duration_s or k == len(self.waypoints) - 1:
                p0, yaw0, g0 = self._starts[k]
                s = min_jerk(t / w.duration_s if w.duration_s > 0 else 1.0)
                p = p0 + s * (w.p_world_m - p0)
                return p, yaw0 + s * (self._yaw_end[k] - yaw0), g0 + s * (w.grip - g0), w.label
            t -= w.duration_s
        raise AssertionError("unreachable: a trajectory has at least one waypoint")

    def done(self, t_s: float) -> bool:
        return t_s >= self.duration_s


def move_duration_s(p_from: FloatArray, p_to: FloatArray, speed_scale: float = 1.0) -> float:
    """Time for a gross move: distance / cruise speed, never below ``MIN_MOVE_S``; slower if speed_scale < 1."""
    d = float(np.linalg.norm(np.asarray(p_to) - np.asarray(p_from)))
    return max(MIN_MOVE_S, d / CRUISE_SPEED_M_S) / speed_scale


MIN_STEP_S: Final = 0.02
"""The shortest waypoint of proportional timing: one control step (50 Hz)."""


@dataclass(frozen=True)
class Timing:
    """How long a plan's waypoints take.

    ``nominal`` (the default) is the scripted agents' pace: each fine move (rise, descend, lift, lower,
    retreat) and each gripper action has a fixed duration, each gross move at least ``MIN_MOVE_S``, and a
    grasp always starts from the hover pose. The base policy, the operator and the demonstrations use it.
    Its completion time is quantised by stage: a chunk that brought the arm halfway down to the cube
    leaves the expert as long a plan as one that did not move.

    ``proportional`` gives every move the share of its nominal duration that is left of its nominal travel
    (distance to go over the nominal distance; gross moves distance / cruise speed), never under one
    control step, and descends straight from where the arm is when it is already above the aim (the cube,
    the bin) below the approach height. Gripper actions keep their nominal durations (a plan always opens
    or closes fully). A plan from a state nearer the goal is then shorter in proportion, so the time to
    finish resolves progress within a stage: the chunk-quality replay audit (``sim.replay``) uses it for its expert.
    """

    proportional: bool = False

    def fine_s(self, nominal_s: float, p_from: FloatArray, p_to: FloatArray, nominal_m: float,
               speed_scale: float) -> float:
        """A fine move's duration (s): ``nominal_s``, or its share ``distance / nominal_m`` of it."""
        if not self.proportional:
            return nominal_s / speed_scale
        d = float(np.linalg.norm(np.asarray(p_to, dtype=np.float64) - np.asarray(p_from, dtype=np.float64)))
        return max(MIN_STEP_S, nominal_s * min(1.0, d / nominal_m)) / speed_scale

    def gross_s(self, p_from: FloatArray, p_to: FloatArray, speed_scale: float) -> float:
        """A gross move's duration (s): :func:`move_duration_s`, or distance / cruise speed."""
        if not self.proportional:
            return move_duration_s(p_from, p_to, speed_scale)
        d = float(np.linalg.norm(np.asarray(p_to) - np.asarray(p_from)))
        return max(MIN_STEP_S, d / CRUISE_SPEED_M_S) / speed_scale


NOMINAL: Final = Timing()
PROPORTIONAL: Final = Timing(proportional=True)


def natural_yaw(base_xy: FloatArray, p_xy: FloatArray) -> float:
    """The downward gripper's yaw with the wrist unrolled at a table point: its azimuth from the base."""
    d = np.asarray(p_xy[:2]) - np.asarray(base_xy[:2])
    return float(np.arctan2(d[1], d[0]))


def grasp_yaw(base_xy: FloatArray, cube_xy: FloatArray, cube_yaw_rad: float) -> float:
    """A gripper yaw aligned with the cube's faces (cube yaw + k * 90 deg), nearest the natural yaw."""
    nat = natural_yaw(base_xy, cube_xy)
    k = round((nat - cube_yaw_rad) / (np.pi / 2))
    return float(cube_yaw_rad + k * np.pi / 2)


def plan_grasp(p_ee: FloatArray, yaw_ee: float, grip: float, base_xy: FloatArray, cube_xyz: FloatArray,
               cube_yaw_rad: float, aim_offset_xy_m: FloatArray, speed_scale: float = 1.0,
               timing: Timing = NOMINAL) -> EeTrajectory:
    """Rise if low, hover above the (aimed) cube, descend, close, lift."""
    aim = np.asarray(cube_xyz[:2], dtype=np.float64) + np.asarray(aim_offset_xy_m, dtype=np.float64)
    yaw = grasp_yaw(base_xy, cube_xyz[:2], cube_yaw_rad)
    wps: list[Waypoint] = []
    p = np.asarray(p_ee, dtype=np.float64)
    hover = np.array([aim[0], aim[1], HOVER_Z_M])
    low = np.array([aim[0], aim[1], GRASP_Z_M])
    above_aim = float(np.hypot(*(p[:2] - aim))) <= 0.01
    descend_m = HOVER_Z_M - GRASP_Z_M
    if timing.proportional and above_aim and p[2] < HOVER_Z_M:
        start = p  # already over the aim and lower than hover: straight down from here
    else:
        if p[2] < HOVER_Z_M - 0.01 and not above_aim:
            up = np.array([p[0], p[1], HOVER_Z_M])
            wps.append(Waypoint(up, yaw_ee, GRIP_OPEN, timing.fine_s(0.45, p, up, descend_m, speed_scale), "rise"))
            p = up
        wps.append(Waypoint(hover, yaw, GRIP_OPEN, timing.gross_s(p, hover, speed_scale), "approach"))
        start = hover
    wps.append(Waypoint(low, yaw, GRIP_OPEN, timing.fine_s(0.7, start, low, descend_m, speed_scale), "descend"))
    wps.append(Waypoint(low, yaw, GRIP_CLOSED, 0.45 / speed_scale, "close"))
    lift = np.array([aim[0], aim[1], LIFT_Z_M])
    wps.append(Waypoint(lift, yaw, GRIP_CLOSED, timing.fine_s(0.6, low, lift, LIFT_Z_M - GRASP_Z_M, speed_scale),
                        "lift"))
    return EeTrajectory(p_ee, yaw_ee, grip, wps)


def plan_place(p_ee: FloatArray, yaw_ee: float, base_xy: FloatArray, aim_offset_xy_m: FloatArray,
               speed_scale: float = 1.0, timing: Timing = NOMINAL) -> EeTrajectory:
    """Lift, carry over the (aimed) bin centre, lower, open, retreat upward."""
    target = np.asarray(scene.BIN_CENTER_XY_M, dtype=np.float64) + np.asarray(aim_offset_xy_m, dtype=np.float64)
    yaw = yaw_ee + wrap_angle(natural_yaw(base_xy, target) - natural_yaw(base_xy, p_ee[:2]))
    p = np.asarray(p_ee, dtype=np.float64)
    wps: list[Waypoint] = []
    over = np.array([target[0], target[1], CARRY_Z_M])
    low = np.array([target[0], target[1], RELEASE_Z_M])
    if timing.proportional and float(np.hypot(*(p[:2] - target))) <= 0.01 and p[2] < CARRY_Z_M:
        start = p  # already over the bin and lower than the carry height: straight down from here
    else:
        if p[2] < LIFT_Z_M - 0.01:
            up = np.array([p[0], p[1], LIFT_Z_M])
            wps.append(Waypoint(up, yaw_ee, GRIP_CLOSED,
                                timing.fine_s(0.45, p, up, LIFT_Z_M - GRASP_Z_M, speed_scale), "lift"))
            p = up
        wps.append(Waypoint(over, yaw, GRIP_CLOSED, timing.gross_s(p, over, speed_scale), "carry"))
        start = over
    wps.append(Waypoint(low, yaw, GRIP_CLOSED,
                        timing.fine_s(0.4, start, low, CARRY_Z_M - RELEASE_Z_M, speed_scale), "lower"))
    wps.append(Waypoint(low, yaw, GRIP_OPEN, 0.4 / speed_scale, "open"))
    retreat = np.array([target[0], target[1], RETREAT_Z_M])
    wps.append(Waypoint(retreat, yaw, GRIP_OPEN,
                        timing.fine_s(0.5, low, retreat, RETREAT_Z_M - RELEASE_Z_M, speed_scale), "retreat"))
    return EeTrajectory(p_ee, yaw_ee, GRIP_CLOSED, wps)


def plan_home(p_ee: FloatArray, yaw_ee: float, grip: float, p_home: FloatArray, yaw_home: float,
              grip_home: float, speed_scale: float = 1.0) -> EeTrajectory:
    """Back to the home pose."""
    wp = Waypoint(np.asarray(p_home, dtype=np.float64), yaw_home, grip_home,
                  move_duration_s(p_ee, p_home, speed_scale), "home")
    return EeTrajectory(p_ee, yaw_ee, grip, [wp])


def ee_yaw(R_world_ee: FloatArray) -> float:
    """The yaw convention of :func:`down_rotation` read back from an EE orientation."""
    x = R_world_ee[:, 0]
    return float(np.arctan2(-x[1], -x[0]))


def track(arm: ArmModel, p_world_m: FloatArray, yaw_rad: float, q_seed: FloatArray) -> FloatArray:
    """Joint targets (n,) rad for an EE target: IK in the arm's recipe mode, seeded from ``q_seed``.

    The simulator's SO-101 arms are ``position`` (position first, the orientation in its null space).
    """
    sol = solve_ik(arm, np.asarray(p_world_m)[None], down_rotation(yaw_rad)[None], q_seed, mode=arm.ik_mode,
                   params=TRACKING_IK)
    return sol.q_rad[0]


class SmoothNoise:
    """Low-pass filtered gaussian noise in 3-D: two cascaded first-order filters of white noise.

    The output's stationary standard deviation per axis is ``sigma_m`` (the gain is normalised
    analytically: for pole p = 1 - a the cascade's variance is a^4 (1 + p^2) / (1 - p^2)^3).
    """

    def __init__(self, rng: np.random.Generator, cutoff_hz: float, rate_hz: float) -> None:
        self._rng = rng
        self._a = 1.0 - float(np.exp(-2 * np.pi * cutoff_hz / rate_hz))
        p2 = (1.0 - self._a) ** 2
        self._gain = 1.0 / (self._a**2 * np.sqrt((1.0 + p2) / (1.0 - p2) ** 3))
        self._y1 = np.zeros(3)
        self._y2 = np.zeros(3)
        for _ in range(int(3 * rate_hz / cutoff_hz)):  # start in the stationary regime
            self._advance()

    def _advance(self) -> None:
        self._y1 = self._y1 + self._a * (self._rng.standard_normal(3) - self._y1)
        self._y2 = self._y2 + self._a * (self._y1 - self._y2)

    def sample(self, sigma_m: float) -> FloatArray:
        """The next value (3,) with standard deviation ``sigma_m`` per axis."""
        self._advance()
        return sigma_m * self._gain * self._y2
