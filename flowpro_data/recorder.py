"""Write flowpro-log/1 MCAP files (contract 1) from a robot's control loop.

A real robot's loop and the built-in simulator both call this one API, so every log the toolkit
reads was written the same way::

    with Recorder("session.mcap", encoding="cdr") as rec:
        rec.episode_start(t_ns, episode="ep-0", task="pick the cube")
        rec.joint_state(t_ns, names, q_rad)          # measured, any rate
        rec.action(t_ns, names, q_target_rad)        # commanded, control rate
        rec.image("top", t_ns, jpeg_bytes)           # /camera/top/compressed
        rec.intervention(t_ns, 0); rec.rollback(t_ns, 0, to_ns=...)
        rec.teleop_start(t_ns, 0); ...; rec.teleop_end(t_ns, 0)
        rec.episode_end(t_ns, success=True)

Times are integer nanoseconds. ``t_ns`` is the log (receive) time; ``stamp_ns`` is the sensor time
written into the message header (defaults to ``t_ns``).
"""

from __future__ import annotations

import base64
import json
import os
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic

from flowpro_data import __version__, profile
from flowpro_data.errors import UsageError

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class Recorder:
    """An open flowpro-log/1 MCAP file.

    Args:
        path: the .mcap file to write.
        encoding: "cdr" (ROS 2 sensor_msgs, the default) or "json" (the JSON variant of every channel).
        compression: MCAP chunk compression, one of zstd, lz4, none.
        atomic: write to ``<path>.partial`` and rename on close, so an interrupted recording never
            looks complete. Off by default: like rosbag2, a crashed recording keeps what it wrote.
        metadata: key/value strings stored in the "flowpro" MCAP metadata record (task, recipe...).
    """

    def __init__(self, path: str | os.PathLike[str], *, encoding: str = "cdr", compression: str = "zstd",
                 atomic: bool = False, metadata: dict[str, str] | None = None,
                 chunk_size: int = 4 * 1024 * 1024) -> None:
        if encoding not in profile.ENCODINGS:
            raise UsageError(f"unknown encoding {encoding!r}; valid: {', '.join(profile.ENCODINGS)}")
        if compression not in _COMPRESSION:
            raise UsageError(f"unknown compression {compression!r}; valid: {', '.join(_COMPRESSION)}")
        self.path = Path(path)
        self.encoding = encoding
        self._write_path = self.path.with_name(self.path.name + ".partial") if atomic else self.path
        self._stream = open(self._write_path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = McapWriter(self._stream, chunk_size=chunk_size, compression=_COMPRESSION[compression],
                                  index_types=IndexType.ALL)
        self._writer.start(profile=profile.PROFILE, library=f"flowpro-data {__version__}")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._encoders: dict[str, Any] = {}
        self._seq: dict[str, int] = {}
        self._closed = False
        if metadata:
            self._writer.add_metadata(profile.METADATA_NAME, {str(k): str(v) for k, v in metadata.items()})

    # ----------------------------------------------------------------------------------- channels
    def _schema_id(self, name: str) -> int:
        if name not in self._schemas:
            if self.encoding == "cdr" and name in (profile.SCHEMA_JOINT_STATE, profile.SCHEMA_COMPRESSED_IMAGE):
                text = (profile.MSGDEF_JOINT_STATE if name == profile.SCHEMA_JOINT_STATE
                        else profile.MSGDEF_COMPRESSED_IMAGE)
                self._schemas[name] = self._writer.register_schema(name, SchemaEncoding.ROS2, text.encode())
                self._encoders[name] = serialize_dynamic(name, text)[name]
            else:
                schema = {
                    profile.SCHEMA_JSON_JOINT_STATE: profile.JSON_SCHEMA_JOINT_STATE,
                    profile.SCHEMA_JSON_COMPRESSED_IMAGE: profile.JSON_SCHEMA_COMPRESSED_IMAGE,
                }.get(name)
                if schema is None:
                    from flowpro_data.resources import load_schema

                    schema = load_schema("events.schema.json")
                self._schemas[name] = self._writer.register_schema(
                    name, SchemaEncoding.JSONSchema, json.dumps(schema).encode())
        return self._schemas[name]

    def _channel_id(self, topic: str, schema_name: str, message_encoding: str) -> int:
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=message_encoding, schema_id=self._schema_id(schema_name))
            self._seq[topic] = 0
        return self._channels[topic]

    def _add(self, topic: str, channel: int, t_ns: int, stamp_ns: int, data: bytes) -> None:
        if self._closed:
            raise UsageError(f"recorder for {self.path} is closed")
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        self._writer.add_message(channel_id=channel, log_time=int(t_ns), publish_time=int(stamp_ns),
                                 sequence=seq, data=data)

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """One more MCAP metadata record (other stacks keep e.g. their task in a record of their own)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    # ----------------------------------------------------------------------------------- streams
    def joint_state(self, t_ns: int, names: Sequence[str], position: Sequence[float] | np.ndarray,
                    velocity: Sequence[float] | np.ndarray | None = None, *, stamp_ns: int | None = None,
                    topic: str = profile.TOPIC_JOINT_STATES) -> None:
        """A measured joint state (rad or m, gripper joints included)."""
        self._joint_state(topic, t_ns, names, position, velocity, stamp_ns)

    def action(self, t_ns: int, names: Sequence[str], position: Sequence[float] | np.ndarray, *,
               stamp_ns: int | None = None, topic: str = profile.TOPIC_ACTION) -> None:
        """The joint-position command sent to the robot at one control step."""
        self._joint_state(topic, t_ns, names, position, None, stamp_ns)

    def _joint_state(self, topic: str, t_ns: int, names: Sequence[str], position: Any, velocity: Any,
                     stamp_ns: int | None) -> None:
        stamp = int(t_ns if stamp_ns is None else stamp_ns)
        sec, nanosec = profile.ns_to_stamp(stamp)
        pos = [float(x) for x in np.asarray(position, dtype=np.float64).ravel()]
        vel = [] if velocity is None else [float(x) for x in np.asarray(velocity, dtype=np.float64).ravel()]
        if len(pos) != len(names):
            raise UsageError(f"{topic}: {len(names)} joint names but {len(pos)} positions")
        msg = {"header": {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": ""},
               "name": list(names), "position": pos, "velocity": vel, "effort": []}
        if self.encoding == "cdr":
            channel = self._channel_id(topic, profile.SCHEMA_JOINT_STATE, MessageEncoding.CDR)
            data = self._encoders[profile.SCHEMA_JOINT_STATE](msg)
        else:
            channel = self._channel_id(topic, profile.SCHEMA_JSON_JOINT_STATE, MessageEncoding.JSON)
            data = json.dumps(msg).encode()
        self._add(topic, channel, t_ns, stamp, data)

    def image(self, camera: str, t_ns: int, data: bytes, *, fmt: str = "jpeg", stamp_ns: int | None = None,
              topic: str | None = None) -> None:
        """One compressed camera frame (JPEG or PNG bytes) on /camera/NAME/compressed."""
        topic = topic or profile.camera_topic(camera)
        stamp = int(t_ns if stamp_ns is None else stamp_ns)
        sec, nanosec = profile.ns_to_stamp(stamp)
        if self.encoding == "cdr":
            channel = self._channel_id(topic, profile.SCHEMA_COMPRESSED_IMAGE, MessageEncoding.CDR)
            msg = {"header": {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": camera},
                   "format": fmt, "data": bytes(data)}
            payload = self._encoders[profile.SCHEMA_COMPRESSED_IMAGE](msg)
        else:
            channel = self._channel_id(topic, profile.SCHEMA_JSON_COMPRESSED_IMAGE, MessageEncoding.JSON)
            payload = json.dumps({"timestamp": {"sec": sec, "nsec": nanosec}, "frame_id": camera,
                                  "format": fmt, "data": base64.b64encode(bytes(data)).decode()}).encode()
        self._add(topic, channel, t_ns, stamp, payload)

    # ----------------------------------------------------------------------------------- events
    def event(self, t_ns: int, type: str, **fields: Any) -> None:
        """A /flowpro/events message; validated against schemas/events.schema.json before writing."""
        payload = {"type": type, **fields}
        problem = profile.event_problem(payload)
        if problem is not None:
            raise UsageError(f"{profile.TOPIC_EVENTS}: {problem}")
        self.raw_event(t_ns, payload)

    def raw_event(self, t_ns: int, payload: Any) -> None:
        """Write an event payload without validation (tests use it to write broken logs)."""
        channel = self._channel_id(profile.TOPIC_EVENTS, profile.SCHEMA_EVENT, MessageEncoding.JSON)
        self._add(profile.TOPIC_EVENTS, channel, t_ns, t_ns, json.dumps(payload).encode())

    def episode_start(self, t_ns: int, episode: str, task: str) -> None:
        self.event(t_ns, "episode_start", episode=episode, task=task)

    def episode_end(self, t_ns: int, success: bool) -> None:
        self.event(t_ns, "episode_end", success=bool(success))

    def intervention(self, t_ns: int, id: int) -> None:
        self.event(t_ns, "intervention", id=int(id))

    def rollback(self, t_ns: int, id: int, to_ns: int) -> None:
        self.event(t_ns, "rollback", id=int(id), to_ns=int(to_ns))

    def teleop_start(self, t_ns: int, id: int) -> None:
        self.event(t_ns, "teleop_start", id=int(id))

    def teleop_end(self, t_ns: int, id: int) -> None:
        self.event(t_ns, "teleop_end", id=int(id))

    # ----------------------------------------------------------------------------------- lifecycle
    def close(self) -> None:
        """Write the MCAP summary and footer; with ``atomic`` rename into place."""
        if self._closed:
            return
        self._writer.finish()
        self._stream.close()
        self._closed = True
        if self._write_path != self.path:
            os.replace(self._write_path, self.path)

    def abort(self) -> None:
        """Stop without a summary (tests: a crash while recording). An atomic file is removed."""
        if self._closed:
            return
        self._stream.close()
        self._closed = True
        if self._write_path != self.path:
            self._write_path.unlink(missing_ok=True)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort() if self._write_path != self.path else self.close()
