"""Property-based: mutated log bytes and event sequences never crash the ingest or leave partial output.

Only FlowproError may escape run_ingest; afterwards the output either does not exist or is a complete
dataset that lerobot loads, and no staging directory is left behind.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from pathlib import Path
from typing import Any

import pytest
from factories import T0_NS, LogSpec, default_events, write_log
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from flowpro_data.errors import FlowproError
from flowpro_data.ingest.run import IngestConfig, run_ingest, staging_dir

EVENT_TYPES = ["episode_start", "episode_end", "intervention", "rollback", "teleop_start", "teleop_end", "bogus"]


@pytest.fixture(scope="module")
def base_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("base") / "base.mcap"
    write_log(path, LogSpec(episodes=2, cameras=("top",), size=(32, 32)), seed=0)
    return path.read_bytes()


def check_ingest(log: Path, workdir: Path) -> None:
    out = workdir / "ds"
    with contextlib.suppress(FlowproError):  # the property: nothing else escapes
        run_ingest(IngestConfig(inputs=(str(log),), out=out))
    assert not staging_dir(out).exists()
    if out.exists():
        ds = LeRobotDataset("flowpro/ds", root=out, video_backend="pyav")
        assert ds.num_frames > 0
        ds[ds.num_frames - 1]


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
        check_ingest(log, Path(tmp))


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
