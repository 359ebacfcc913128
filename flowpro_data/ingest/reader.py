"""Read MCAP records robustly: chunk by chunk, recovering what precedes a truncation or a bad chunk.

The indexed reader of the mcap package needs an intact summary section; a recording that crashed
has none. This reader streams the file once in write order instead, decompresses and CRC-checks each
chunk on its own, skips a corrupt chunk (saying which time range was lost) and stops at a truncation
(saying where), so every readable message is kept. Reading is deterministic, so the ingest's two
passes over a damaged file see exactly the same messages.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory

from flowpro_data.errors import NotMcapError, SchemaError
from flowpro_data.ingest.source import LogSource

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class ChannelInfo:
    """A channel of one file of a log, with its schema (None for schemaless channels)."""

    key: tuple[int, int]
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass
class ReadProblems:
    """What went wrong while reading, for the report: every entry names the file."""

    warnings: list[str] = field(default_factory=list)
    truncated: bool = False
    corrupt_chunks: int = 0

    @property
    def recovered(self) -> bool:
        return self.truncated or self.corrupt_chunks > 0


def check_mcap_file(path: Path) -> None:
    """Raise NotMcapError when ``path`` is empty or does not start with the MCAP magic."""
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if not head:
        raise NotMcapError("the file is empty (0 bytes), not an MCAP log", path=str(path))
    if head != MCAP_MAGIC:
        raise NotMcapError(f"not an MCAP file: it starts with {head[:8]!r}, expected the MCAP magic "
                           f"{MCAP_MAGIC!r}", path=str(path))


class LogReader:
    """Streams the messages of a log source; collects channels, metadata and read problems."""

    def __init__(self, source: LogSource) -> None:
        self.source = source
        for path in source.files:
            check_mcap_file(path)
        self.channels: dict[tuple[int, int], ChannelInfo] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.problems = ReadProblems()

    def messages(self) -> Iterator[tuple[ChannelInfo, Message]]:
        """Every readable message, in file order (a fresh, identical pass each call)."""
        self.problems = ReadProblems()
        for file_index, path in enumerate(self.source.files):
            yield from self._file_messages(file_index, path)

    def _file_messages(self, file_index: int, path: Path) -> Iterator[tuple[ChannelInfo, Message]]:
        schemas: dict[int, Schema] = {}
        with open(path, "rb") as stream:
            reader = StreamReader(stream, emit_chunks=True, record_size_limit=1 << 31)
            records = reader.records
            while True:
                offset = stream.tell()
                try:
                    record = next(records)
                except StopIteration:
                    return
                except (McapError, EOFError, ValueError, OSError, MemoryError, KeyError) as exc:
                    self._truncated(path, offset, exc)
                    return
                except Exception as exc:  # struct.error and friends from a cut record
                    self._truncated(path, offset, exc)
                    return
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:
                        self.problems.corrupt_chunks += 1
                        self.problems.warnings.append(
                            f"file {path}: corrupt chunk at byte {offset} ({type(exc).__name__}: {exc}); "
                            f"messages logged between {record.message_start_time} and "
                            f"{record.message_end_time} ns were lost, the rest was kept")
                        continue
                    for item in inner:
                        msg = self._handle(file_index, item, schemas)
                        if msg is not None:
                            yield msg
                else:
                    msg = self._handle(file_index, record, schemas)
                    if msg is not None:
                        yield msg
                    if isinstance(record, (DataEnd, Footer)):
                        return

    def _handle(self, file_index: int, record: Any, schemas: dict[int, Schema]
                ) -> tuple[ChannelInfo, Message] | None:
        if isinstance(record, Message):
            info = self.channels.get((file_index, record.channel_id))
            if info is None:
                return None
            return info, record
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            schema = schemas.get(record.schema_id)
            self.channels[(file_index, record.id)] = ChannelInfo(
                key=(file_index, record.id), topic=record.topic, message_encoding=record.message_encoding,
                schema_name=schema.name if schema else "", schema_encoding=schema.encoding if schema else "",
                schema_data=schema.data if schema else b"")
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)
        return None

    def _truncated(self, path: Path, offset: int, exc: BaseException) -> None:
        self.problems.truncated = True
        self.problems.warnings.append(
            f"file {path}: truncated or unreadable from byte {offset} ({type(exc).__name__}); "
            "recovered the messages before the break (a crash while recording?)")

    def topics(self) -> list[str]:
        """The topics seen so far (after a full pass: all topics of the log)."""
        return sorted({c.topic for c in self.channels.values()})

    def make_decoders(self) -> Decoders:
        """Message decoders for this log's channels (ROS bag readers offer the same method)."""
        return Decoders(self.source.name)


class Decoders:
    """Message decoders per channel: ROS 2 CDR through mcap-ros2-support, JSON through json.loads."""

    def __init__(self, path: str) -> None:
        self._path = path
        self._factory = DecoderFactory()
        self._cache: dict[tuple[int, int], Callable[[bytes], Any]] = {}

    def for_channel(self, info: ChannelInfo, expected: tuple[str, ...]) -> Callable[[bytes], Any]:
        """A decoder for ``info``; SchemaError unless its schema is one of ``expected`` (CDR) or it is JSON."""
        found = self._cache.get(info.key)
        if found is not None:
            return found
        if info.message_encoding == "json":
            decoder: Callable[[bytes], Any] = json.loads
        elif info.message_encoding == "cdr" and info.schema_encoding == "ros2msg":
            if info.schema_name not in expected:
                raise SchemaError(f"schema {info.schema_name!r} is not supported here; expected "
                                  f"{' or '.join(expected)}", path=self._path, topic=info.topic)
            schema = Schema(id=info.key[1], name=info.schema_name, encoding=info.schema_encoding,
                            data=info.schema_data)
            try:
                decoder = self._factory.decoder_for("cdr", schema)  # type: ignore[assignment]
            except Exception as exc:
                raise SchemaError(f"cannot parse the ROS 2 message definition of {info.schema_name!r}: {exc}",
                                  path=self._path, topic=info.topic) from exc
            if decoder is None:
                raise SchemaError(f"no decoder for {info.schema_name!r}", path=self._path, topic=info.topic)
        else:
            raise SchemaError(
                f"unknown message encoding {info.message_encoding!r} with schema encoding "
                f"{info.schema_encoding!r} (schema {info.schema_name!r}); supported: cdr with ros2msg "
                "schemas, or json", path=self._path, topic=info.topic)
        self._cache[info.key] = decoder
        return decoder
