"""A log unlike the simulator's: a static textured scene, one moving object and per-frame sensor noise.

The simulator's cameras move over a full-frame wood texture all the time, so every frame is hard to
predict. Many real rigs are the opposite: fixed cameras looking at a still table (texture), with one thing
moving (the arm or the object) and sensor noise on every pixel. The encoder then finds most blocks in
the previous frame, so the decode, the colour conversion and everything else around the encoder weigh
much more in the total; this is the content on which ingest once ran at 62 % of its ceiling.

Written with flowpro's own Recorder: 3 cameras of 480x640 JPEG at 30 Hz, joint states at 100 Hz and
actions at 30 Hz, one episode (episode_start / episode_end events). Deterministic for a given seed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from flowpro_data.recorder import Recorder

CAMERAS = ("top", "left_wrist", "right_wrist")
JOINTS = tuple(f"joint_{i}" for i in range(6))
CAMERA_HZ = 30
JOINT_HZ = 100
NOISE_SIGMA = 3.0
"""Sensor noise, standard deviation in 8-bit grey levels (per pixel, per channel, new every frame)."""
JPEG_QUALITY = 90
T0_NS = 1_700_000_000_000_000_000


def scene_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A fixed BGR texture: a colour gradient plus random blobs at a few scales (no flat areas, no motion)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    base = np.stack([60 + 80 * xx / width, 90 + 60 * yy / height, 140 - 50 * xx / width], axis=-1)
    for cells, amp in ((8, 40.0), (32, 25.0), (128, 15.0)):
        small = rng.uniform(-amp, amp, size=(max(2, cells * height // width), cells, 3)).astype(np.float32)
        base += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.clip(base, 0, 255).astype(np.uint8)


def object_centre(t_s: float, height: int, width: int, phase: float) -> tuple[int, int]:
    """Where the moving object is at time t_s (a Lissajous path, about one loop every 6 s)."""
    x = width * (0.5 + 0.35 * np.sin(2 * np.pi * t_s / 6.0 + phase))
    y = height * (0.5 + 0.30 * np.sin(2 * np.pi * t_s / 4.0 + 2 * phase))
    return int(x), int(y)


def write_textured_log(path: Path, seconds: float, seed: int = 0, height: int = 480, width: int = 640) -> int:
    """Write the log to ``path`` (atomically); returns the number of camera messages per camera."""
    rng = np.random.default_rng(seed)
    textures = [scene_texture(rng, height, width) for _ in CAMERAS]
    n_cam = round(seconds * CAMERA_HZ)
    n_joint = round(seconds * JOINT_HZ)
    end_ns = T0_NS + int(seconds * 1e9)
    noise = np.empty((height, width, 3), np.float32)
    with Recorder(path, atomic=True, metadata={"task": "move the object", "source": "bench textured"}) as rec:
        rec.episode_start(T0_NS, episode="textured-0", task="move the object")
        j = 0
        for k in range(n_cam):
            t_ns = T0_NS + k * 1_000_000_000 // CAMERA_HZ
            while j < n_joint and T0_NS + j * 1_000_000_000 // JOINT_HZ <= t_ns:
                tj = T0_NS + j * 1_000_000_000 // JOINT_HZ
                q = 0.5 * np.sin(2 * np.pi * (tj - T0_NS) / 1e9 / 6.0 + np.arange(len(JOINTS)))
                rec.joint_state(tj, JOINTS, q)
                if j % (JOINT_HZ // CAMERA_HZ) == 0:
                    rec.action(tj, JOINTS, q + 0.01)
                j += 1
            for c, (name, tex) in enumerate(zip(CAMERAS, textures, strict=True)):
                img = tex.copy()
                cx, cy = object_centre(k / CAMERA_HZ, height, width, phase=c)
                cv2.circle(img, (cx, cy), height // 8, (40, 40 + 60 * c, 220), thickness=-1, lineType=cv2.LINE_AA)
                rng.standard_normal(out=noise, dtype=np.float32)
                noisy = cv2.addWeighted(img.astype(np.float32), 1.0, noise, NOISE_SIGMA, 0.0)
                ok, jpeg = cv2.imencode(".jpg", np.clip(noisy, 0, 255).astype(np.uint8),
                                        [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                assert ok
                rec.image(name, t_ns + 2_000_000 * c, jpeg.tobytes())
        rec.episode_end(end_ns, success=True)
    return n_cam
