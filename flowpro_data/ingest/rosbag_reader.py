"""Read ROS 1 bags (.bag) and ROS 2 bags in sqlite3 storage (.db3) through the ``rosbags`` package.

``rosbags`` is pure Python: it reads both formats without a ROS installation and deserialises messages
with a type store built from the message definitions the bag carries (a ROS 1 bag always carries them,
a ROS 2 bag since Iron; older ROS 2 bags fall back to the standard types of ROS 2 Humble). Type names
come out in ROS 2 form (``sensor_msgs/msg/JointState``) for both, and deserialised messages have the same
fields as the MCAP decoders give, so the streams code treats every format alike.

The reader offers what :class:`flowpro_data.ingest.reader.LogReader` offers: channels, metadata,
read problems, and fresh, identical passes over the messages in log-time order. ROS 2 bag metadata's
``custom_data`` (rosbag2's free key/value strings) becomes the metadata record ``custom_data``.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.typesys import Stores, get_typestore

from flowpro_data.errors import LogError, SchemaError
from flowpro_data.ingest.reader import ChannelInfo, ReadProblems
from flowpro_data.ingest.source import FORMAT_ROS1, FORMATS, LogSource

ROS2_CUSTOM_DATA_RECORD = "custom_data"
"""Metadata record name under which a ROS 2 bag's metadata.yaml ``custom_data`` is offered."""

DEFAULT_STORES = {FORMAT_ROS1: Stores.ROS1_NOETIC}
"""Types for bags without embedded definitions; ROS 2 bags default to Humble (the last distro before
rosbag2 started storing definitions)."""

_SCHEMA_ENCODING = {MessageDefinitionFormat.MSG: "ros2msg", MessageDefinitionFormat.IDL: "ros2idl",
                    MessageDefinitionFormat.NONE: ""}

FORWARD: tuple[tuple[str, str, str], ...] = (
    (FORMAT_ROS1, "index", "its index is missing or damaged (a crash while recording?): reindex it with "
                           "`rosbag reindex FILE.bag` and ingest again"),
    (FORMAT_ROS1, "version", "only ROS 1 bag format 2.0 is read: migrate it with `rosbag fix`, or convert it to "
                             "MCAP (`mcap convert FILE.bag FILE.mcap`)"),
    (FORMAT_ROS1, "encryption", "decrypt the bag with ROS 1's rosbag tools first"),
    ("", "missing", "a file that metadata.yaml lists is missing: copy the whole bag directory"),
    ("", "metadata", "metadata.yaml is unreadable or incomplete: recreate it with `ros2 bag reindex BAG_DIR`"),
    ("", "version", "this rosbag2 version is newer than rosbags reads: convert the bag to MCAP with "
                    "`ros2 bag convert`"),
)
"""(format or "" for any, text in rosbags' error message, a way forward): no error ends at a dead end."""


@dataclass(frozen=True)
class BagMessage:
    """One bag message in the shape the streams code reads from MCAP messages."""

    log_time: int
    data: bytes


class RosbagReader:
    """Streams the messages of a ROS 1 bag or a ROS 2 sqlite3 bag; collects channels and metadata."""

    def __init__(self, source: LogSource) -> None:
        self.source = source
        self.problems = ReadProblems()
        self.metadata: dict[str, dict[str, str]] = {}
        self._bag = _open(source)
        weakref.finalize(self, _close, self._bag)
        self.channels: dict[tuple[int, int], ChannelInfo] = {}
        self._key_of: dict[int, tuple[int, int]] = {}
        ros1 = source.format == FORMAT_ROS1
        for index, conn in enumerate(self._bag.connections):
            key = (0, index)
            self._key_of[id(conn)] = key
            self.channels[key] = ChannelInfo(
                key=key, topic=conn.topic, message_encoding="ros1" if ros1 else "cdr", schema_name=conn.msgtype,
                schema_encoding="ros1msg" if ros1 else _SCHEMA_ENCODING[conn.msgdef.format],
                schema_data=conn.msgdef.data.encode())
        if not ros1:
            custom = _custom_data(Path(source.name))
            if custom:
                self.metadata[ROS2_CUSTOM_DATA_RECORD] = custom

    def messages(self) -> Iterator[tuple[ChannelInfo, BagMessage]]:
        """Every message in log-time order (a fresh, identical pass each call)."""
        self.problems = ReadProblems()
        try:
            for conn, t_ns, raw in self._bag.messages():
                yield self.channels[self._key_of[id(conn)]], BagMessage(int(t_ns), bytes(raw))
        except (AnyReaderError, OSError, ValueError, KeyError) as exc:
            self.problems.truncated = True
            self.problems.warnings.append(f"file {self.source.name}: unreadable from here on "
                                          f"({type(exc).__name__}: {exc}); kept the messages before it")

    def topics(self) -> list[str]:
        """The bag's topics (known from its index before any pass)."""
        return sorted({c.topic for c in self.channels.values()})

    def make_decoders(self) -> RosbagDecoders:
        return RosbagDecoders(self.source.name, self._bag)

    def close(self) -> None:
        _close(self._bag)


class RosbagDecoders:
    """Message decoders per channel, through the bag's own type store (the ``Decoders`` interface)."""

    def __init__(self, path: str, bag: AnyReader) -> None:
        self._path = path
        self._bag = bag
        self._cache: dict[tuple[int, int], Callable[[bytes], Any]] = {}

    def for_channel(self, info: ChannelInfo, expected: tuple[str, ...]) -> Callable[[bytes], Any]:
        """A decoder for ``info``; SchemaError unless its message type is one of ``expected``."""
        found = self._cache.get(info.key)
        if found is not None:
            return found
        if info.schema_name not in expected:
            raise SchemaError(f"message type {info.schema_name!r} is not supported here; expected "
                              f"{' or '.join(expected)}", path=self._path, topic=info.topic)
        typestore = self._bag.typestore
        if info.schema_name not in typestore.fielddefs:
            raise SchemaError(f"the bag carries no definition of {info.schema_name!r} and it is no standard ROS 2 "
                              "Humble type: record with ROS 2 Iron or later (bags then store their message "
                              "definitions), or convert the bag to MCAP with `ros2 bag convert`", path=self._path,
                              topic=info.topic)
        name = info.schema_name
        if info.message_encoding == "ros1":
            def decoder(data: bytes) -> Any:
                return typestore.deserialize_ros1(data, name)
        else:
            def decoder(data: bytes) -> Any:
                return typestore.deserialize_cdr(data, name)
        self._cache[info.key] = decoder
        return decoder


def _open(source: LogSource) -> AnyReader:
    """An open AnyReader over the source; LogError naming the format and a way forward otherwise."""
    ros1 = source.format == FORMAT_ROS1
    paths = list(source.files) if ros1 else [Path(source.name)]
    default = get_typestore(DEFAULT_STORES.get(source.format, Stores.ROS2_HUMBLE))
    kind = next(f.description for f in FORMATS if f.name == source.format)
    try:
        bag = AnyReader(paths, default_typestore=default)
        bag.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as exc:
        text = str(exc)
        hint = next((h for fmt, k, h in FORWARD if fmt in ("", source.format) and k in text.lower()),
                    "check the file with `rosbag info` / `ros2 bag info`, or convert it to MCAP "
                    "(`mcap convert` for ROS 1 bags, `ros2 bag convert` for ROS 2 bags)")
        raise LogError(f"cannot read this {kind}: {text or type(exc).__name__}; {hint}", path=source.name) from exc
    return bag


def _close(bag: AnyReader) -> None:
    if bag.stack is not None:
        bag.close()


def _custom_data(bag_dir: Path) -> dict[str, str]:
    """metadata.yaml's custom_data of a ROS 2 bag directory ({} for a bare .db3 file or none given)."""
    meta_path = bag_dir / "metadata.yaml"
    if not meta_path.is_file():
        return {}
    try:
        meta = yaml.safe_load(meta_path.read_text()) or {}
    except (OSError, yaml.YAMLError):
        return {}
    custom = (meta.get("rosbag2_bagfile_information") or {}).get("custom_data") or {}
    return {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}
