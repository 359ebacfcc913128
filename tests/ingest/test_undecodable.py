"""A message whose payload does not decode loses that message only (issue 11: bad input gets a clear error
naming file, topic and what was wrong, and nothing else is lost).

Logs written by the tests (an MCAP log in CDR and in JSON, and its copies as ROS 1 and ROS 2 bags) carry two
/joint_states messages and one camera message cut short after their header stamp, so the decoder raises
(struct.error, SerdeError, JSONDecodeError). Every other message is ingested, as from the intact log; the
report counts the three as corrupt, names the first of each topic with its log time and the decoder's
error, counts the further ones in one line, and the log is partial (exit status 1).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from bag_factories import copy_mcap_to_bag, copy_mcap_with_video
from factories import LogSpec, garble_messages, message_log_times, write_log

from flowpro_data import profile
from flowpro_data.ingest.cli import main as ingest_main

CAMERA = profile.camera_topic("top")
JOINTS = profile.TOPIC_JOINT_STATES
GARBLED = {JOINTS: (100, 300), CAMERA: (10,)}
"""Topic -> the ordinals of its messages that are cut short (not the first camera frame: pass 1 reads the
others' payload without the generic decoder)."""
DECODER_ERROR = {"mcap-cdr": "error", "mcap-json": "JSONDecodeError", "ros1": "SerdeError",
                 "ros2-sqlite3": "SerdeError"}
"""The error type each decoder raises for such a payload (mcap_ros2: struct.error; json; rosbags)."""


def ingest(log: Path, out: Path) -> tuple[int, dict[str, Any]]:
    report = out.parent / f"{out.name}.report.json"
    code = ingest_main([str(log), "--out", str(out), "--codec", "h264", "--report", str(report), "-q"])
    return code, json.loads(report.read_text())


def state(root: Path) -> np.ndarray:
    tables = [pq.read_table(p).to_pandas() for p in sorted((root / "data").rglob("*.parquet"))]
    return np.stack([np.asarray(v) for t in tables for v in t["observation.state"]])


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("logs")
    for encoding in ("cdr", "json"):
        write_log(d / f"clean-{encoding}.mcap", LogSpec(encoding=encoding, cameras=("top",), size=(32, 32)), seed=2)
    return {"cdr": d / "clean-cdr.mcap", "json": d / "clean-json.mcap"}


@pytest.fixture(scope="module")
def clean(logs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], np.ndarray]:
    """The intact CDR log's report entry and state column (every variant must give the same frames)."""
    out = tmp_path_factory.mktemp("clean") / "ds"
    code, rep = ingest(logs["cdr"], out)
    assert code == 0, rep
    return rep["logs"][0], state(out)


@pytest.mark.parametrize("kind", sorted(DECODER_ERROR))
def test_a_message_that_does_not_decode_is_dropped_alone(kind: str, logs: dict[str, Path],
                                                         clean: tuple[dict[str, Any], np.ndarray],
                                                         tmp_path: Path) -> None:
    src = logs["json" if kind == "mcap-json" else "cdr"]
    times = {topic: [message_log_times(src, topic)[k] for k in ordinals] for topic, ordinals in GARBLED.items()}
    garbled = {(topic, t) for topic, ts in times.items() for t in ts}
    if kind.startswith("mcap"):
        log = garble_messages(src, tmp_path / "damaged.mcap", garbled)
    else:
        log = copy_mcap_to_bag(src, tmp_path / ("damaged.bag" if kind == "ros1" else "damaged"), kind,
                               garbled=garbled)
    code, rep = ingest(log, tmp_path / "ds")
    (entry,) = rep["logs"]
    assert code == 1 and entry["status"] == "partial" and entry["errors"] == [], rep
    clean_entry, clean_state = clean
    assert (entry["episodes"], entry["frames"]) == (clean_entry["episodes"], clean_entry["frames"])
    for topic, ts in times.items():
        counts, intact = entry["counts"][topic], clean_entry["counts"][topic]
        assert counts["received"] == intact["received"]
        assert (counts["corrupt"], counts["kept"]) == (intact["corrupt"] + len(ts), intact["kept"] - len(ts)), counts
        told = [w for w in entry["warnings"] if f"topic {topic}: the message logged at" in w]
        assert len(told) == 1, entry["warnings"]
        pattern = (rf"file {re.escape(str(log))}, topic {re.escape(topic)}: the message logged at {ts[0]} ns does "
                   rf"not decode \({DECODER_ERROR[kind]}: .+\); dropped it, the rest was kept")
        assert re.fullmatch(pattern, told[0]), told[0]
        in_all = f"file {log}, topic {topic}: dropped {len(ts)} corrupt or undecodable message(s)"
        assert in_all in entry["warnings"], entry["warnings"]
    # one joint sample of 200 per second is missing: the frames interpolate across its neighbours
    np.testing.assert_allclose(state(tmp_path / "ds"), clean_state, atol=1e-3)


def test_an_undecodable_video_packet_leaves_the_rest_of_the_video(logs: dict[str, Path], tmp_path: Path) -> None:
    """A compressed-video camera decodes every packet in pass 2; the one that did not decode in pass 1 is left
    out (FFmpeg would take an empty packet for the end of the stream), so the frames after it decode."""
    video = copy_mcap_with_video(logs["cdr"], tmp_path / "video.mcap", "h264", gop=45)
    topic = "/camera/top/video"
    log = garble_messages(video, tmp_path / "damaged.mcap", {(topic, message_log_times(video, topic)[20])})
    code, rep = ingest(log, tmp_path / "ds")
    (entry,) = rep["logs"]
    assert code == 1 and entry["status"] == "partial", rep
    assert entry["counts"][topic]["corrupt"] == 1
    assert any("re-encoded, not remuxed" in w for w in entry["warnings"])  # a message is missing: decoded
    assert not [w for w in entry["warnings"] if "failed to decode" in w], entry["warnings"]
