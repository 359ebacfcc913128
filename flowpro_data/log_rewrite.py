"""Rewrite the camera messages of an MCAP log: a log-rewriting utility for making logs of other camera types.

:func:`rewrite_images` copies an MCAP log message by message and hands every ROS 2 (CDR)
``sensor_msgs/msg/CompressedImage`` message, decoded, to a callback that returns the message to write in its
place: another topic, type and payload (raw pixels as ``sensor_msgs/msg/Image``, H.264 packets as foxglove
``CompressedVideo``...). Every other message is copied byte for byte, with its channel and schema. The tests
and benchmarks turn the recorder's JPEG logs into raw-image and compressed-video logs with it.

Schemas are registered once per name and channels once per topic, in the order they first occur; log time,
publish time and sequence number of each message are kept. Metadata and attachment records are not copied.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory

from flowpro_data import profile


@dataclass(frozen=True)
class RewrittenMessage:
    """What a callback writes in place of one CompressedImage message."""

    topic: str
    schema_name: str
    schema_encoding: str
    """The schema's encoding: "ros2msg" for a ROS 2 message definition, "jsonschema" for JSON channels."""
    schema_data: bytes
    data: bytes
    """The serialised message (CDR or JSON, as ``message_encoding`` says)."""
    message_encoding: str = "cdr"


ImageCallback = Callable[[str, Any], RewrittenMessage]
"""(topic, the decoded sensor_msgs/msg/CompressedImage: header, format, data) -> the message to write instead."""


def rewrite_images(src: Path, dst: Path, callback: ImageCallback, *, log_time_order: bool = False) -> Path:
    """Write ``dst``: the MCAP log ``src`` with every CDR CompressedImage message replaced by ``callback``'s
    message (see the module docstring); messages in file order, or by log time with ``log_time_order``."""
    factory = DecoderFactory()
    decoders: dict[int, Callable[[bytes], Any]] = {}
    with open(src, "rb") as f, open(dst, "wb") as g:
        writer = Writer(g)
        writer.start(profile=profile.PROFILE)
        schema_ids: dict[str, int] = {}
        channel_ids: dict[str, int] = {}

        def channel_id(topic: str, message_encoding: str, schema: tuple[str, str, bytes] | None) -> int:
            if topic not in channel_ids:
                sid = 0
                if schema is not None:
                    if schema[0] not in schema_ids:
                        schema_ids[schema[0]] = writer.register_schema(*schema)
                    sid = schema_ids[schema[0]]
                channel_ids[topic] = writer.register_channel(topic, message_encoding, sid)
            return channel_ids[topic]

        for schema, channel, message in make_reader(f).iter_messages(log_time_order=log_time_order):
            if schema is not None and schema.name == profile.SCHEMA_COMPRESSED_IMAGE:
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for("cdr", schema)  # type: ignore[assignment]
                out = callback(channel.topic, decoders[channel.id](message.data))
                cid = channel_id(out.topic, out.message_encoding, (out.schema_name, out.schema_encoding,
                                                                   out.schema_data))
                data = out.data
            else:
                cid = channel_id(channel.topic, channel.message_encoding,
                                 (schema.name, schema.encoding, schema.data) if schema is not None else None)
                data = message.data
            writer.add_message(cid, log_time=message.log_time, publish_time=message.publish_time, data=data,
                               sequence=message.sequence)
        writer.finish()
    return dst
