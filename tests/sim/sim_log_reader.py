"""Read recorded simulator logs back: every message decoded (ROS 2 CDR and JSON), by topic.

A uniquely named helper module (not conftest) so that test files can import it whatever other
conftest.py files the test tree holds.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes channels with message encoding "json" (mcap ships no decoder for them)."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        if message_encoding == "json":
            return lambda data: json.loads(data)
        return None


@dataclass
class Msg:
    log_ns: int
    publish_ns: int
    msg: Any


@dataclass
class Log:
    """Every message of a file by topic, in log-time order, plus its metadata and profile."""

    profile: str
    metadata: dict[str, dict[str, str]]
    topics: dict[str, list[Msg]] = field(default_factory=dict)
    encodings: dict[str, str] = field(default_factory=dict)

    def events(self) -> list[tuple[int, dict[str, Any]]]:
        return [(m.log_ns, m.msg) for m in self.topics.get("/flowpro/events", [])]


def read_log(path: Path) -> Log:
    """Decode a whole MCAP file (ROS 2 CDR and JSON channels)."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[Ros2DecoderFactory(), JsonDecoderFactory()])
        header = reader.get_header()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        topics: dict[str, list[Msg]] = defaultdict(list)
        encodings: dict[str, str] = {}
        for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            topics[channel.topic].append(Msg(message.log_time, message.publish_time, decoded))
            encodings[channel.topic] = channel.message_encoding
    return Log(profile=header.profile, metadata=metadata, topics=dict(topics), encodings=encodings)


def field_of(msg: Any, name: str) -> Any:
    """A message field from a decoded ROS 2 object or a JSON dict."""
    return msg[name] if isinstance(msg, dict) else getattr(msg, name)


def header_stamp_ns(msg: Any) -> int:
    stamp = field_of(field_of(msg, "header"), "stamp")
    return int(field_of(stamp, "sec")) * 1_000_000_000 + int(field_of(stamp, "nanosec"))
