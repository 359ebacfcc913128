"""Factories for tiny flowpro-log/1 MCAP files with a known ground truth (tests only).

A session episode with one intervention follows this timeline (seconds from the episode start):
policy 0 .. 1.5, intervention at 1.5, rollback to 0.8, rewind 1.5 .. 2.0, scene reset 2.0 .. 2.3,
teleop_start 2.3, teleop_end 3.3, policy again until episode_end at 4.0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from flowpro_data.recipe import load_recipe
from flowpro_data.recorder import Recorder

T0_NS = 1_700_000_000_000_000_000
JOINTS = load_recipe("sim_bimanual").joint_names
S = 1_000_000_000


@dataclass
class LogSpec:
    encoding: str = "cdr"
    cameras: tuple[str, ...] = ("top",)
    size: tuple[int, int] = (48, 64)
    episodes: int = 1
    interventions: bool = True
    with_events: bool = True
    task: str = "pick up the cube and place it in the bin"
    joint_names: tuple[str, ...] = JOINTS
    action_names: tuple[str, ...] | None = None
    state_rate: float = 200.0
    jitter_ns: int = 300_000
    events: list[tuple[float, dict[str, Any]]] | None = None  # override: (t_s from log start, payload)
    state_hook: Callable[[int, np.ndarray], np.ndarray | None] | None = None  # (t_ns, q) -> q or None to drop
    stamp_hook: Callable[[int, int], int] | None = None  # (message number, stamp_ns) -> stamp_ns for /joint_states
    camera_hook: Callable[[str, int, bytes], bytes | None] | None = None
    stop_at_s: float | None = None  # stop writing there (events included) and leave the file unfinished
    metadata: dict[str, str] | None = None


@dataclass
class LogTruth:
    episode_windows: list[tuple[int, int]] = field(default_factory=list)
    interventions: list[dict[str, int]] = field(default_factory=list)


EPISODE_S = 4.0
GAP_S = 0.5


def default_events(spec: LogSpec) -> list[tuple[float, dict[str, Any]]]:
    events = []
    for e in range(spec.episodes):
        base = e * (EPISODE_S + GAP_S)
        events.append((base, {"type": "episode_start", "episode": f"ep-{e}", "task": spec.task}))
        if spec.interventions:
            events += [
                (base + 1.5, {"type": "intervention", "id": 0}),
                (base + 2.0, {"type": "rollback", "id": 0, "to_ns": T0_NS + int((base + 0.8) * S)}),
                (base + 2.3, {"type": "teleop_start", "id": 0}),
                (base + 3.3, {"type": "teleop_end", "id": 0}),
            ]
        events.append((base + EPISODE_S, {"type": "episode_end", "success": True}))
    return events


def joint_positions(t_s: float, n: int) -> np.ndarray:
    return 0.3 * np.sin(2 * np.pi * 0.25 * t_s + np.arange(n) * 0.4)


def textured_frame(h: int, w: int, k: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(xx * 4 + k * 3) % 256, (yy * 4) % 256, ((xx + yy) * 2 + k) % 256], axis=-1)
    return img.astype(np.uint8)


def write_log(path: Path, spec: LogSpec | None = None, seed: int = 0) -> LogTruth:
    """Write one log following ``spec``; returns the ground truth of its episodes and interventions."""
    spec = spec or LogSpec()
    rng = np.random.default_rng(seed)
    events = spec.events if spec.events is not None else (default_events(spec) if spec.with_events else [])
    total_s = spec.episodes * (EPISODE_S + GAP_S) if spec.with_events or spec.events else EPISODE_S
    stop_ns = T0_NS + int(spec.stop_at_s * S) if spec.stop_at_s is not None else None
    truth = LogTruth()
    for e in range(spec.episodes):
        base = e * (EPISODE_S + GAP_S)
        truth.episode_windows.append((T0_NS + int(base * S), T0_NS + int((base + EPISODE_S) * S)))
    rec = Recorder(path, encoding=spec.encoding, metadata=spec.metadata, chunk_size=256 * 1024)
    items: list[tuple[int, int, str, Any]] = []
    n = len(spec.joint_names)
    action_names = spec.action_names or spec.joint_names
    for k in range(int(total_s * spec.state_rate) + 1):
        t = T0_NS + int(k * S / spec.state_rate)
        stamp = t + int(rng.normal(0, spec.jitter_ns)) if spec.jitter_ns else t
        if spec.stamp_hook is not None:
            stamp = spec.stamp_hook(k, stamp)
        items.append((t + 500_000, 0, "js", stamp))
    for k in range(int(total_s * 50) + 1):
        items.append((T0_NS + k * 20_000_000 + 100_000, 1, "act", None))
    for ci, cam in enumerate(spec.cameras):
        for k in range(int(total_s * 30) + 1):
            items.append((T0_NS + int(k * S / 30) + 1_000_000 + ci * 1000, 2, cam, k))
    for t_s, payload in events:
        items.append((T0_NS + int(t_s * S), 3, "event", payload))
    items.sort(key=lambda it: (it[0], it[1]))
    for t, _, kind, extra in items:
        if stop_ns is not None and t > stop_ns:
            rec.abort()
            return truth
        if kind == "js":
            q = joint_positions((extra - T0_NS) / S, n)
            if spec.state_hook is not None:
                q = spec.state_hook(t, q)
                if q is None:
                    continue
            rec.joint_state(t, spec.joint_names, q, stamp_ns=extra)
        elif kind == "act":
            rec.action(t, action_names, joint_positions((t - T0_NS) / S + 0.05, len(action_names)))
        elif kind == "event":
            rec.raw_event(t, extra)
        else:
            _, jpg = cv2.imencode(".jpg", textured_frame(*spec.size, extra))
            data = jpg.tobytes()
            if spec.camera_hook is not None:
                data = spec.camera_hook(kind, extra, data)
                if data is None:
                    continue
            rec.image(kind, t, data, stamp_ns=t - 1_000_000)
    rec.close()
    return truth


def cut_payload(data: bytes) -> bytes:
    """A message payload that no decoder reads: its first 12 bytes (CDR: the encapsulation header and the
    header stamp; ROS 1: seq and stamp; JSON: text cut short), so the next field's length is missing."""
    return data[:12]


def garble_messages(src: Path, out: Path, garbled: set[tuple[str, int]]) -> Path:
    """A copy of the MCAP log ``src`` whose messages (topic, log time) in ``garbled`` carry ``cut_payload`` of
    their data; channels, schemas, metadata and every other message are copied as they are."""
    with open(src, "rb") as f, open(out, "wb") as g:
        reader = make_reader(f)
        header = reader.get_header()
        writer = Writer(g)
        writer.start(profile=header.profile, library=header.library)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schema_ids[schema.id] if schema is not None else 0,
                    dict(channel.metadata))
            data = cut_payload(message.data) if (channel.topic, message.log_time) in garbled else message.data
            writer.add_message(channel_ids[channel.id], log_time=message.log_time, data=data,
                               publish_time=message.publish_time, sequence=message.sequence)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, dict(record.metadata))
        writer.finish()
    return out


def message_log_times(log: Path, topic: str) -> list[int]:
    """The log times of the MCAP log's messages on ``topic``, in file order."""
    with open(log, "rb") as f:
        return [m.log_time for _s, _c, m in make_reader(f).iter_messages(topics=[topic], log_time_order=False)]
