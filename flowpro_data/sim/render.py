"""Camera images of the simulated scene, drawn with OpenCV (no GPU, no 3-D engine).

The table is a procedural wood texture mapped onto the image by the homography of the plane
z = 0 for each camera pose; the bin, the shaded cube and the arms (thick projected link segments,
two gripper jaws) are painted back to front. The static parts are precomputed: the texture once,
the fixed top camera's table image once per renderer. Cameras use the OpenCV convention
(x right, y down, z forward), pinhole intrinsics, and world-frame poses ``T_world_cam``.
Images are BGR uint8, (H, W, 3).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Final

import cv2
import numpy as np

from flowpro_data.sim import scene
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.sim.scene import FloatArray

CAMERAS: Final = ("top", "left_wrist", "right_wrist")
"""The cameras the simulator can render."""
MAX_RESOLUTION: Final = (480, 640)
TEXTURE_M_PER_PX: Final = 0.001
NEAR_M: Final = 0.01
LIGHT_DIR_WORLD: Final = np.array([-0.35, 0.45, 0.82]) / np.linalg.norm([-0.35, 0.45, 0.82])
FLOOR_BGR: Final = (58, 62, 66)
WALL_BGR: Final = (200, 196, 190)
CUBE_BGR: Final = np.array([40.0, 40.0, 205.0])
BIN_BGR: Final = np.array([150.0, 110.0, 60.0])
ARM_BGR: Final = (np.array([60.0, 200.0, 240.0]), np.array([235.0, 235.0, 235.0]))
"""Left arm yellow, right arm white (printed SO-101 parts)."""
JAW_HALF_OPENING_M: Final = (0.004, 0.05)
"""Drawn half-distance between the jaw tips: a + b * g for opening g (0.015 m, the cube, at contact)."""
JAW_RADIUS_M: Final = 0.004
_SHIFT: Final = 4
_SCALE: Final = float(1 << _SHIFT)
_MAX_FIXED: Final = 1 << 24
"""Projected points farther out than this (fixed point) are not drawn (OpenCV would overflow)."""

_LINK_FRAMES: Final = ("base_link", "shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")
_LINK_RADII_M: Final = (0.028, 0.022, 0.018, 0.016, 0.015)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: intrinsics K (3, 3) for an (h, w) image and its pose ``T_world_cam`` (4, 4)."""

    K: FloatArray
    T_world_cam: FloatArray
    height: int
    width: int


def intrinsics(height: int, width: int, hfov_deg: float) -> FloatArray:
    """(3, 3) K with square pixels and the principal point at the image centre."""
    f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye: FloatArray, target: FloatArray, up: FloatArray) -> FloatArray:
    """(4, 4) T_world_cam of a camera at ``eye`` looking at ``target``, image up toward ``up``."""
    z = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


TOP_CAMERA_POSE: Final = look_at(np.array([-0.17, 0.0, 0.60]), np.array([0.20, 0.0, 0.0]),
                                 np.array([0.0, 0.0, 1.0]))
TOP_HFOV_DEG: Final = 76.0
WRIST_HFOV_DEG: Final = 80.0
T_EE_WRIST_CAM: Final = look_at(np.array([0.0, 0.055, -0.105]), np.array([0.0, -0.01, 0.08]),
                                np.array([0.0, 1.0, 0.0]))
"""The wrist camera in the EE frame: 10.5 cm behind the jaw centre and 5.5 cm to the side (EE y),
looking past the jaw tips; the jaws show at the bottom of its image."""


@cache
def wood_texture(seed: int = 7) -> np.ndarray:
    """The table's texture, BGR uint8, rows along world x, columns along world y, 1 mm per pixel.

    Boards 12 cm wide with wavy grain, long streaks along the boards, per-board tint and dark
    seams; generated from a fixed seed so every run draws the same table.
    """
    h = round((scene.TABLE_X_M[1] - scene.TABLE_X_M[0]) / TEXTURE_M_PER_PX)
    w = round((scene.TABLE_Y_M[1] - scene.TABLE_Y_M[0]) / TEXTURE_M_PER_PX)
    rng = np.random.default_rng(seed)

    def smooth_noise(cells_v: int, cells_u: int) -> np.ndarray:
        small = rng.random((cells_v, cells_u)).astype(np.float32)
        return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)

    low = smooth_noise(5, 9)
    mid = smooth_noise(24, 40)
    streak = smooth_noise(max(h // 60, 2), w // 2)  # long along the boards (rows), thin across
    fine = smooth_noise(h // 3, w // 3)
    u = np.arange(w, dtype=np.float32)[None, :]
    board_px = 120
    board = (u // board_px).astype(np.int32)
    offset = rng.uniform(0, 50, size=int(board.max()) + 1).astype(np.float32)[board]
    phase = 2 * np.pi * ((u + offset) / 23.0 + 1.6 * low + 0.35 * mid)
    grain = (0.5 + 0.5 * np.sin(phase)) ** 4
    tint = rng.uniform(0.82, 1.12, size=int(board.max()) + 1).astype(np.float32)[board]
    shade = (0.80 + 0.16 * grain - 0.18 * (streak - 0.5) + 0.08 * (fine - 0.5)) * tint
    seam = (u % board_px) < 2
    shade = np.where(seam, 0.45, shade)
    base = np.array([88.0, 136.0, 182.0], dtype=np.float32)  # BGR light oak
    img = np.clip(shade[..., None] * base[None, None, :], 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def _texture_to_world() -> FloatArray:
    """(3, 3) A with (x, y, 1) = A (col, row, 1) for the texture of :func:`wood_texture`."""
    s = TEXTURE_M_PER_PX
    return np.array([[0.0, s, scene.TABLE_X_M[0]], [s, 0.0, scene.TABLE_Y_M[0]], [0.0, 0.0, 1.0]])


def table_homography(cam: Camera) -> FloatArray:
    """(3, 3) H mapping texture pixels to image pixels for the table plane z = 0."""
    T_cam_world = np.linalg.inv(cam.T_world_cam)
    P = np.column_stack([T_cam_world[:3, 0], T_cam_world[:3, 1], T_cam_world[:3, 3]])
    return cam.K @ P @ _texture_to_world()


def _clip_halfplane(poly: list[tuple[float, float]], a: float, b: float, c: float) -> list[tuple[float, float]]:
    """Sutherland-Hodgman: the part of a 2-D polygon where a u + b v + c >= 0."""
    out: list[tuple[float, float]] = []
    for k in range(len(poly)):
        p, q = poly[k], poly[(k + 1) % len(poly)]
        fp, fq = a * p[0] + b * p[1] + c, a * q[0] + b * q[1] + c
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            s = fp / (fp - fq)
            out.append((p[0] + s * (q[0] - p[0]), p[1] + s * (q[1] - p[1])))
    return out


def draw_table(cam: Camera) -> np.ndarray:
    """The table (and the floor around it) as seen by ``cam``; pixels above the horizon get the wall colour."""
    img = cv2.warpPerspective(wood_texture(), table_homography(cam), (cam.width, cam.height),
                              flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=FLOOR_BGR)
    # Rays with a non-negative world z component never reach the table: a half-plane of the image.
    row = cam.T_world_cam[2, :3] @ np.linalg.inv(cam.K)
    rect = [(0.0, 0.0), (cam.width, 0.0), (cam.width, cam.height), (0.0, cam.height)]
    sky = _clip_halfplane(rect, float(row[0]), float(row[1]), float(row[2]) + 1e-3)
    if len(sky) >= 3:
        cv2.fillPoly(img, [np.round(np.array(sky) * _SCALE).astype(np.int32)], WALL_BGR, cv2.LINE_AA, _SHIFT)
    return img


# ------------------------------------------------------------------------------------- geometry
def _box_local() -> tuple[FloatArray, FloatArray]:
    """A unit box's 6 faces as corners (6, 4, 3) in [-1, 1]^3 and outward normals (6, 3)."""
    corners, normals = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            a1, a2 = [k for k in range(3) if k != axis]
            face = []
            for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = n.copy()
                p[a1], p[a2] = s1, s2
                face.append(p)
            corners.append(face)
            normals.append(n)
    return np.array(corners), np.array(normals)


_BOX_CORNERS, _BOX_NORMALS = _box_local()


def _bin_quads() -> tuple[FloatArray, FloatArray]:
    """The bin as quads (5, 4, 3): the floor, then 4 walls; normals (5, 3) pointing out of the bin."""
    cx, cy = scene.BIN_CENTER_XY_M
    h = scene.BIN_HALF_SIZE_M
    zf, z1 = scene.BIN_FLOOR_Z_M, scene.BIN_WALL_HEIGHT_M
    quads = [[[cx - h, cy - h, zf], [cx + h, cy - h, zf], [cx + h, cy + h, zf], [cx - h, cy + h, zf]]]
    normals = [[0.0, 0.0, 1.0]]
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        px, py = cx + dx * h, cy + dy * h
        tx, ty = -dy * h, dx * h
        quads.append([[px - tx, py - ty, 0.0], [px + tx, py + ty, 0.0], [px + tx, py + ty, z1],
                      [px - tx, py - ty, z1]])
        normals.append([float(dx), float(dy), 0.0])
    return np.array(quads), np.array(normals)


def _shade(color: FloatArray, normal_world: FloatArray) -> tuple[float, float, float]:
    """Lambert shading with an ambient floor, as a BGR tuple for OpenCV."""
    lam = max(0.0, float(normal_world @ LIGHT_DIR_WORLD))
    c = np.clip(color * (0.38 + 0.62 * lam), 0, 255)
    return float(c[0]), float(c[1]), float(c[2])


class SceneRenderer:
    """Renders the simulator's cameras; build once per session (it precomputes the static parts).

    Wrist images of more than 320 pixels across warp the table at half resolution and upscale it
    (the wrist cameras see the table magnified, so nothing visible is lost; it halves the cost).
    """

    def __init__(self, sim: BimanualSim, cameras: tuple[str, ...], resolution: tuple[int, int],
                 jpeg_quality: int = 85) -> None:
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"unknown camera(s) {', '.join(unknown)}; valid: {', '.join(CAMERAS)}")
        self.sim = sim
        self.cameras = cameras
        self.height, self.width = resolution
        self.jpeg_quality = jpeg_quality
        self._K_top = intrinsics(self.height, self.width, TOP_HFOV_DEG)
        self._K_wrist = intrinsics(self.height, self.width, WRIST_HFOV_DEG)
        self._top_table = draw_table(self.camera("top")) if "top" in cameras else None
        self._frame_ids = [tuple(arm.frame_id(f) for f in _LINK_FRAMES) for arm in sim.arms]
        self._bin_quads, self._bin_normals = _bin_quads()
        self._bin_centres = self._bin_quads.mean(axis=1)
        self._bin_colors = [(_shade(BIN_BGR * (0.8 if k == 0 else 1.0), n), _shade(BIN_BGR, -n))
                            for k, n in enumerate(self._bin_normals)]
        """Per bin quad: its colour seen from outside and from inside the bin."""
        self._arm_state: tuple[int, list[FloatArray]] | None = None

    def camera(self, name: str) -> Camera:
        """The camera ``name`` at the simulator's current state (wrist cameras ride on the EEs)."""
        if name == "top":
            return Camera(self._K_top, TOP_CAMERA_POSE, self.height, self.width)
        if name in ("left_wrist", "right_wrist"):
            i = 0 if name == "left_wrist" else 1
            return Camera(self._K_wrist, self.sim.T_world_ee(i) @ T_EE_WRIST_CAM, self.height, self.width)
        raise ValueError(f"unknown camera {name!r}; valid: {', '.join(CAMERAS)}")

    def _arm_points(self) -> list[FloatArray]:
        """Per arm: the link chain (K, 3) in the world, cached per simulator state."""
        version = self.sim.state_version
        if self._arm_state is None or self._arm_state[0] != version:
            pts = [arm.frame_poses(self.sim.q_rad[sl], ids)[:, :3, 3]
                   for arm, sl, ids in zip(self.sim.arms, self.sim.arm_slices, self._frame_ids, strict=True)]
            self._arm_state = (version, pts)
        return self._arm_state[1]

    def _table(self, name: str, cam: Camera) -> np.ndarray:
        if name == "top" and self._top_table is not None:
            return self._top_table.copy()
        if cam.width > 320:
            small = Camera(cam.K * np.array([[0.5], [0.5], [1.0]]), cam.T_world_cam, cam.height // 2, cam.width // 2)
            return cv2.resize(draw_table(small), (cam.width, cam.height), interpolation=cv2.INTER_LINEAR)
        return draw_table(cam)

    def render(self, name: str) -> np.ndarray:
        """(H, W, 3) uint8 BGR image of camera ``name`` now."""
        cam = self.camera(name)
        img = self._table(name, cam)
        eye = cam.T_world_cam[:3, 3]
        quads: list[FloatArray] = []  # (4, 3) world corners each
        quad_colors: list[tuple[float, float, float]] = []
        # the bin (the floor is drawn first: it lies on the table)
        for k in range(len(self._bin_quads)):
            outside = k == 0 or float(self._bin_normals[k] @ (eye - self._bin_centres[k])) > 0
            quads.append(self._bin_quads[k])
            quad_colors.append(self._bin_colors[k][0 if outside else 1])
        # the cube: faces turned toward the camera
        T_cube = self.sim.cube.T_world_cube
        half = scene.CUBE_SIZE_M / 2
        cube_corners = (_BOX_CORNERS * half) @ T_cube[:3, :3].T + T_cube[:3, 3]
        cube_normals = _BOX_NORMALS @ T_cube[:3, :3].T
        for k in range(6):
            if float(cube_normals[k] @ (eye - cube_corners[k].mean(axis=0))) > 0:
                quads.append(cube_corners[k])
                quad_colors.append(_shade(CUBE_BGR, cube_normals[k]))
        # the arms: link segments and two jaws each
        seg_a: list[FloatArray] = []
        seg_b: list[FloatArray] = []
        seg_style: list[tuple[float, FloatArray]] = []
        p_ee, R_ee = self.sim.ee_poses()
        widths = self.sim.gripper_widths()
        own_arm = {"left_wrist": 0, "right_wrist": 1}.get(name, -1)
        for i, pts in enumerate(self._arm_points()):
            color = ARM_BGR[i % len(ARM_BGR)]
            palm = p_ee[i] - 0.07 * R_ee[i][:, 2]
            chain = [*list(pts), palm] if i != own_arm else []  # a wrist camera sees only its own jaws
            for k in range(len(chain) - 1):
                seg_a.append(chain[k])
                seg_b.append(chain[k + 1])
                seg_style.append((_LINK_RADII_M[k] if k < len(_LINK_RADII_M) else 0.017, color))
            half_open = JAW_HALF_OPENING_M[0] + JAW_HALF_OPENING_M[1] * float(widths[i])
            x_jaw = R_ee[i][:, 0]
            for sgn in (-1.0, 1.0):
                seg_a.append(palm + sgn * 0.018 * x_jaw)
                seg_b.append(p_ee[i] + sgn * half_open * x_jaw + 0.012 * R_ee[i][:, 2])
                seg_style.append((JAW_RADIUS_M, color * 0.75))
        # one transform for every point, then paint back to front
        T_cam_world = np.linalg.inv(cam.T_world_cam)
        n_q, n_s = len(quads), len(seg_a)
        P = np.concatenate([np.reshape(quads, (-1, 3)), np.array(seg_a), np.array(seg_b)])
        Pc = P @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        Qc = Pc[: 4 * n_q].reshape(n_q, 4, 3)
        Ac, Bc = Pc[4 * n_q: 4 * n_q + n_s], Pc[4 * n_q + n_s:]
        depth = np.concatenate([Qc[:, :, 2].mean(axis=1), (Ac[:, 2] + Bc[:, 2]) / 2])
        depth[0] = np.inf  # the bin floor
        K = cam.K
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([K[0, 0] * Pc[:, 0] / Pc[:, 2] + K[0, 2], K[1, 1] * Pc[:, 1] / Pc[:, 2] + K[1, 2]], axis=1)
        in_front = Pc[:, 2] >= NEAR_M
        uv_fixed = np.round(np.where(in_front[:, None], uv, 0.0) * _SCALE).astype(np.int64)
        quad_ok = in_front[: 4 * n_q].reshape(n_q, 4).all(axis=1)
        seg_ok = in_front[4 * n_q: 4 * n_q + n_s] & in_front[4 * n_q + n_s:]
        z_near = np.maximum(np.minimum(Ac[:, 2], Bc[:, 2]), NEAR_M)
        radii = np.array([s[0] for s in seg_style])
        thick = np.clip(2.0 * radii * float(K[0, 0]) / z_near, 1.0, 400.0).astype(np.int64)
        for idx in np.argsort(-depth, kind="stable").tolist():
            if idx < n_q:
                if quad_ok[idx]:
                    pts = uv_fixed[4 * idx: 4 * idx + 4].astype(np.int32)
                    if np.abs(pts).max() < _MAX_FIXED:
                        cv2.fillConvexPoly(img, pts, quad_colors[idx], cv2.LINE_AA, _SHIFT)
                else:
                    self._fill_clipped(img, cam, Qc[idx], quad_colors[idx])
                continue
            s = idx - n_q
            color = seg_style[s][1]
            if seg_ok[s]:
                a_i, b_i = 4 * n_q + s, 4 * n_q + n_s + s
                p0, p1 = uv_fixed[a_i], uv_fixed[b_i]
                if max(abs(p0[0]), abs(p0[1]), abs(p1[0]), abs(p1[1])) < _MAX_FIXED:
                    _thick_line(img, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), int(thick[s]), color)
            else:
                self._segment_clipped(img, cam, Ac[s], Bc[s], float(radii[s]), color)
        return img

    def render_jpeg(self, name: str) -> bytes:
        """The image of :meth:`render` as JPEG bytes."""
        ok, buf = cv2.imencode(".jpg", self.render(name), [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise RuntimeError("OpenCV failed to encode a JPEG")
        return buf.tobytes()

    # ---------------------------------------------------------------------------------- clipping
    @staticmethod
    def _project(cam: Camera, Pc: FloatArray) -> FloatArray:
        K = cam.K
        return np.column_stack([K[0, 0] * Pc[:, 0] / Pc[:, 2] + K[0, 2], K[1, 1] * Pc[:, 1] / Pc[:, 2] + K[1, 2]])

    def _fill_clipped(self, img: np.ndarray, cam: Camera, Pc: FloatArray, color: tuple[float, float, float]) -> None:
        """A convex polygon (corners in camera coordinates) crossing the near plane: clip, then fill."""
        poly = [tuple(p) for p in Pc]
        out: list[tuple[float, ...]] = []
        for k in range(len(poly)):
            p, q = poly[k], poly[(k + 1) % len(poly)]
            if p[2] >= NEAR_M:
                out.append(p)
            if (p[2] >= NEAR_M) != (q[2] >= NEAR_M):
                s = (NEAR_M - p[2]) / (q[2] - p[2])
                out.append(tuple(p[j] + s * (q[j] - p[j]) for j in range(3)))
        if len(out) < 3:
            return
        pts = np.round(self._project(cam, np.array(out)) * _SCALE)
        if np.abs(pts).max() < _MAX_FIXED:
            cv2.fillConvexPoly(img, pts.astype(np.int32), color, cv2.LINE_AA, _SHIFT)

    def _segment_clipped(self, img: np.ndarray, cam: Camera, a: FloatArray, b: FloatArray, radius_m: float,
                         color: FloatArray) -> None:
        """A thick segment with at least one end behind the near plane: clip, then draw."""
        if a[2] < NEAR_M and b[2] < NEAR_M:
            return
        if a[2] < NEAR_M:
            a, b = b, a
        b = a + (a[2] - NEAR_M) / (a[2] - b[2]) * (b - a)
        uv = np.round(self._project(cam, np.stack([a, b])) * _SCALE)
        if np.abs(uv).max() >= _MAX_FIXED:
            return
        thick = int(min(max(2.0 * radius_m * float(cam.K[0, 0]) / NEAR_M, 1.0), 400.0))
        _thick_line(img, (int(uv[0, 0]), int(uv[0, 1])), (int(uv[1, 0]), int(uv[1, 1])), thick, color)


def _thick_line(img: np.ndarray, p0: tuple[int, int], p1: tuple[int, int], thick: int, color: FloatArray) -> None:
    """A link as a dark outline with a lighter core (fixed-point coordinates, ``_SHIFT`` bits)."""
    c0, c1, c2 = float(color[0]), float(color[1]), float(color[2])
    cv2.line(img, p0, p1, (c0 * 0.55, c1 * 0.55, c2 * 0.55), thick, cv2.LINE_AA, _SHIFT)
    if thick >= 4:
        cv2.line(img, p0, p1, (c0, c1, c2), max(1, int(thick * 0.72)), cv2.LINE_AA, _SHIFT)
