"""Contract 1: the teleop log profile "flowpro-log/1" (topics, message definitions, events).

Shared by the recorder (which writes it) and the ingest (which reads it), so the two cannot drift.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final, Literal

import jsonschema

from flowpro_data.errors import clip
from flowpro_data.resources import load_schema

PROFILE: Final = "flowpro-log/1"

TOPIC_JOINT_STATES: Final = "/joint_states"
TOPIC_ACTION: Final = "/action"
TOPIC_EVENTS: Final = "/flowpro/events"
CAMERA_TOPIC_PREFIX: Final = "/camera/"
CAMERA_TOPIC_SUFFIX: Final = "/compressed"

METADATA_NAME: Final = "flowpro"
"""Name of the MCAP metadata record holding the session's task and recipe (optional)."""
METADATA_TASK_KEY: Final = "task"
"""Key of the task string in that record (a recipe's ``task_metadata`` can name another record and key)."""

Encoding = Literal["cdr", "json"]
ENCODINGS: Final[tuple[Encoding, ...]] = ("cdr", "json")

EventType = Literal["episode_start", "episode_end", "intervention", "rollback", "teleop_start", "teleop_end"]
EVENT_TYPES: Final[tuple[str, ...]] = (
    "episode_start", "episode_end", "intervention", "rollback", "teleop_start", "teleop_end",
)

SCHEMA_JOINT_STATE: Final = "sensor_msgs/msg/JointState"
SCHEMA_COMPRESSED_IMAGE: Final = "sensor_msgs/msg/CompressedImage"
SCHEMA_JSON_JOINT_STATE: Final = "sensor_msgs/msg/JointState"
SCHEMA_JSON_COMPRESSED_IMAGE: Final = "foxglove.CompressedImage"
SCHEMA_EVENT: Final = "flowpro.Event"
SCHEMA_STRING: Final = "std_msgs/msg/String"
"""The events topic's type in ROS bags (and ROS 2 CDR channels): its ``data`` is the JSON event."""

_HEADER_DEFS: Final = """
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

MSGDEF_JOINT_STATE: Final = (
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
    + _HEADER_DEFS
)
MSGDEF_COMPRESSED_IMAGE: Final = "std_msgs/Header header\nstring format\nuint8[] data\n" + _HEADER_DEFS

JSON_SCHEMA_JOINT_STATE: Final[dict[str, Any]] = {
    "type": "object",
    "properties": {
        "header": {"type": "object", "properties": {
            "stamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                      "nanosec": {"type": "integer"}}},
            "frame_id": {"type": "string"}}},
        "name": {"type": "array", "items": {"type": "string"}},
        "position": {"type": "array", "items": {"type": "number"}},
        "velocity": {"type": "array", "items": {"type": "number"}},
        "effort": {"type": "array", "items": {"type": "number"}},
    },
}
JSON_SCHEMA_COMPRESSED_IMAGE: Final[dict[str, Any]] = {
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                      "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}


def camera_topic(name: str) -> str:
    """The default topic of camera ``name``: /camera/NAME/compressed."""
    return f"{CAMERA_TOPIC_PREFIX}{name}{CAMERA_TOPIC_SUFFIX}"


def camera_name_from_topic(topic: str) -> str | None:
    """NAME for a /camera/NAME/compressed topic, else None."""
    if topic.startswith(CAMERA_TOPIC_PREFIX) and topic.endswith(CAMERA_TOPIC_SUFFIX):
        name = topic[len(CAMERA_TOPIC_PREFIX):-len(CAMERA_TOPIC_SUFFIX)]
        if name and "/" not in name:
            return name
    return None


def stamp_to_ns(sec: int, nanosec: int) -> int:
    """A ROS time (sec, nanosec) in integer nanoseconds."""
    return int(sec) * 1_000_000_000 + int(nanosec)


def ns_to_stamp(t_ns: int) -> tuple[int, int]:
    """Integer nanoseconds as a ROS time (sec, nanosec)."""
    return int(t_ns) // 1_000_000_000, int(t_ns) % 1_000_000_000


@dataclass(frozen=True)
class Event:
    """One /flowpro/events message: its log time and its JSON fields."""

    t_ns: int
    type: str
    fields: dict[str, Any]

    @property
    def id(self) -> int | None:
        return self.fields.get("id")


_EVENT_VALIDATOR = None


def event_problem(payload: Any) -> str | None:
    """Why ``payload`` is not a valid event under schemas/events.schema.json, or None if it is."""
    global _EVENT_VALIDATOR
    if _EVENT_VALIDATOR is None:
        _EVENT_VALIDATOR = jsonschema.Draft202012Validator(load_schema("events.schema.json"))
    if not isinstance(payload, dict):
        return f"expected a JSON object, found {type(payload).__name__}"
    kind = payload.get("type")
    if kind not in EVENT_TYPES:
        return f"unknown event type {clip(repr(kind))}; valid types: {', '.join(EVENT_TYPES)}"
    errors = list(_EVENT_VALIDATOR.iter_errors(payload))
    if not errors:
        return None
    required = {
        "episode_start": ("episode", "task"), "episode_end": ("success",), "rollback": ("id", "to_ns"),
    }.get(kind, ("id",))
    missing = [k for k in required if k not in payload]
    if missing:
        return f"{kind} event lacks {', '.join(missing)}"
    return f"{kind} event has a field of the wrong type: {clip(payload)}"
