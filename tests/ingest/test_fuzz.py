"""Property-based: mutated log bytes, chunk headers, image headers and event sequences never crash the
ingest or leave partial output.

Only FlowproError may escape run_ingest; afterwards the output either does not exist or is a complete
dataset that lerobot loads, and no staging directory is left behind. Header fields a log declares (chunk
sizes, compression, CRCs, image dimensions) are never trusted: no "unreadable content" (an exception the
reader did not expect) comes out of them either.
"""

from __future__ import annotations

import contextlib
import shutil
import struct
import tempfile
import zlib
from pathlib import Path
from typing import Any

import cv2
import pytest
from factories import T0_NS, LogSpec, default_events, textured_frame, write_log
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from mcap.reader import make_reader

from flowpro_data.errors import FlowproError
from flowpro_data.ingest.run import IngestConfig, IngestReport, run_ingest, staging_dir

EVENT_TYPES = ["episode_start", "episode_end", "intervention", "rollback", "teleop_start", "teleop_end", "bogus"]


@pytest.fixture(scope="module")
def base_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("base") / "base.mcap"
    write_log(path, LogSpec(episodes=2, cameras=("top",), size=(32, 32)), seed=0)
    return path.read_bytes()


def check_ingest(log: Path, workdir: Path, codec: str | None = None) -> IngestReport | None:
    out = workdir / "ds"
    report = None
    with contextlib.suppress(FlowproError):  # the property: nothing else escapes
        report = run_ingest(IngestConfig(inputs=(str(log),), out=out, codec=codec))
    assert not staging_dir(out).exists()
    if out.exists():
        ds = LeRobotDataset("flowpro/ds", root=out, video_backend="pyav")
        assert ds.num_frames > 0
        ds[ds.num_frames - 1]
    return report


def unexpected(report: IngestReport | None) -> list[str]:
    """Errors that say the reader met content it did not expect (rather than naming what was wrong)."""
    return [e for r in (report.logs if report else []) for e in r.errors if "unreadable content" in e]


mutation = st.tuples(st.floats(0, 1, allow_nan=False), st.binary(min_size=1, max_size=16))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutations=st.lists(mutation, min_size=1, max_size=4), cut=st.one_of(st.none(), st.floats(0.0, 1.0)))
def test_mutated_bytes_only_raise_flowpro_errors(base_log: bytes, mutations: list[tuple[float, bytes]],
                                                  cut: float | None) -> None:
    data = bytearray(base_log)
    for where, patch in mutations:
        at = int(where * (len(data) - 1))
        data[at: at + len(patch)] = patch
    if cut is not None:
        data = data[: int(cut * len(data))]
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "m.mcap"
        log.write_bytes(bytes(data))
        report = check_ingest(log, Path(tmp))
        assert unexpected(report) == []  # a message that does not decode is dropped alone


event_edit = st.tuples(st.sampled_from(["drop", "retype", "reid", "move", "to_ns"]), st.integers(0, 50),
                       st.sampled_from(EVENT_TYPES), st.integers(-2, 3), st.floats(-3.0, 12.0))


def edit_events(events: list[tuple[float, dict[str, Any]]], edits: list[tuple[Any, ...]]
                ) -> list[tuple[float, dict[str, Any]]]:
    events = [(t, dict(p)) for t, p in events]
    for op, i, kind, new_id, t_s in edits:
        if not events:
            break
        i %= len(events)
        _, p = events[i]
        if op == "drop":
            events.pop(i)
        elif op == "retype":
            p["type"] = kind
        elif op == "reid":
            p["id"] = new_id
        elif op == "move":
            events[i] = (t_s, p)
        elif op == "to_ns":
            p["to_ns"] = T0_NS + int(t_s * 1e9)
    return events


@settings(max_examples=30, deadline=None)
@given(edits=st.lists(event_edit, min_size=1, max_size=5))
def test_mutated_event_sequences_only_raise_flowpro_errors(edits: list[tuple[Any, ...]]) -> None:
    spec = LogSpec(episodes=2, cameras=(), events=edit_events(default_events(LogSpec(episodes=2)), edits))
    tmp = Path(tempfile.mkdtemp())
    try:
        log = tmp / "e.mcap"
        write_log(log, spec)
        check_ingest(log, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------------------- chunk headers
# The fields of an MCAP chunk record (https://mcap.dev/spec#chunk-op0x06) as (name, offset from the record's
# opcode byte, struct format): the record length, the time range, the declared uncompressed size and CRC,
# the compression string's length and name, and the length of the compressed records.
CHUNK_FIELDS = [("record_length", 1, "<Q"), ("message_start_time", 9, "<Q"), ("message_end_time", 17, "<Q"),
                ("uncompressed_size", 25, "<Q"), ("uncompressed_crc", 33, "<I"), ("compression_length", 37, "<I"),
                ("compression", 41, "4s"), ("records_length", 45, "<Q")]
field_value = st.one_of(st.integers(0, 64), st.integers(0, 1 << 20), st.integers(0, (1 << 32) - 1),
                        st.sampled_from([(1 << 32) - 1, (1 << 62), (1 << 64) - 1, 4 << 30]))
chunk_edit = st.tuples(st.integers(0, 100), st.sampled_from(CHUNK_FIELDS), field_value,
                       st.sampled_from([b"zstd", b"lz4\x00", b"\x00\x00\x00\x00", b"gzip", b"\xff\xfe\xfd\xfc"]))


@pytest.fixture(scope="module")
def base_chunks(base_log: bytes, tmp_path_factory: pytest.TempPathFactory) -> list[int]:
    path = tmp_path_factory.mktemp("chunks") / "base.mcap"
    path.write_bytes(base_log)
    with open(path, "rb") as f:
        offsets = [c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes]
    assert len(offsets) > 2 and all(base_log[o] == 0x06 and base_log[o + 37:o + 45] == b"\x04\x00\x00\x00zstd"
                                    for o in offsets)
    return offsets


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=st.lists(chunk_edit, min_size=1, max_size=3))
def test_mutated_chunk_headers_only_raise_flowpro_errors(base_log: bytes, base_chunks: list[int],
                                                         edits: list[tuple[Any, ...]]) -> None:
    data = bytearray(base_log)
    for which, (_, offset, fmt), value, name in edits:
        at = base_chunks[which % len(base_chunks)] + offset
        if fmt == "4s":
            data[at:at + 4] = name
        else:
            data[at:at + struct.calcsize(fmt)] = struct.pack(fmt, value % (1 << (8 * struct.calcsize(fmt))))
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "c.mcap"
        log.write_bytes(bytes(data))
        report = check_ingest(log, Path(tmp))
        assert unexpected(report) == []


# ---------------------------------------------------------------------------- image headers

def _patch_jpeg(data: bytes, height: int, width: int) -> bytes:
    """The JPEG with the dimensions of its SOF0 frame header replaced."""
    at = data.index(b"\xff\xc0")
    return data[:at + 5] + struct.pack(">HH", height, width) + data[at + 9:]


def _png(k: int, height: int, width: int, size: tuple[int, int]) -> bytes:
    """A PNG of frame k whose IHDR claims height x width (with a valid CRC, so only the size is wrong)."""
    data = cv2.imencode(".png", textured_frame(*size, k))[1].tobytes()
    assert data[12:16] == b"IHDR"  # length, b"IHDR", 13 bytes of fields (width, height first), CRC
    chunk = b"IHDR" + struct.pack(">II", width, height) + data[24:29]
    return data[:12] + chunk + struct.pack(">I", zlib.crc32(chunk)) + data[33:]


dimension = st.one_of(st.integers(0, 4), st.integers(1, 256), st.integers(1, 65535))
image_edit = st.tuples(st.integers(0, 130), st.sampled_from(["jpeg", "png", "cut"]), dimension, dimension)


@settings(max_examples=20, deadline=None)
@given(edits=st.lists(image_edit, min_size=1, max_size=4))
def test_mutated_image_headers_only_raise_flowpro_errors(edits: list[tuple[Any, ...]]) -> None:
    size = (32, 32)
    by_frame = {k: (kind, h, w) for k, kind, h, w in edits}

    def hook(cam: str, k: int, data: bytes) -> bytes:
        if k not in by_frame:
            return data
        kind, h, w = by_frame[k]
        if kind == "jpeg":
            return _patch_jpeg(data, h, w)
        if kind == "png":
            return _png(k, h, w, size)
        return data[: 2 + h % 200] + b"\xff\xd9"  # a header cut short, still ending like a JPEG

    spec = LogSpec(episodes=1, cameras=("top",), size=size, camera_hook=hook)
    tmp = Path(tempfile.mkdtemp())
    try:
        log = tmp / "i.mcap"
        write_log(log, spec)
        report = check_ingest(log, tmp, codec="h264")
        assert unexpected(report) == []
        if report is not None and report.dataset_written:
            entry = report.logs[0]
            top = entry.counts.get("/camera/top/compressed", {})
            huge = {k for k, (kind, h, w) in by_frame.items() if kind != "cut" and h * w > 7680 * 4320}
            assert top.get("oversized", 0) == len(huge)  # dropped unread, and only those
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
