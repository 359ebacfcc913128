"""The recorder writes profile-conformant MCAP that mcap/mcap-ros2-support read back unchanged."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from flowpro_data import profile
from flowpro_data.errors import UsageError
from flowpro_data.recorder import Recorder


class JsonDecoderFactory(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def read_all(path: Path) -> list[tuple[str, str, object, int, int]]:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        assert reader.get_header().profile == profile.PROFILE
        return [(c.topic, s.name if s else "", d, m.log_time, m.publish_time)
                for s, c, m, d in reader.iter_decoded_messages()]


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_round_trip(tmp_path: Path, encoding: str) -> None:
    path = tmp_path / "a.mcap"
    names = ["a", "b"]
    with Recorder(path, encoding=encoding, metadata={"task": "pick"}) as rec:
        rec.episode_start(10, episode="e0", task="pick")
        rec.joint_state(20, names, np.array([0.1, -0.2]), stamp_ns=19)
        rec.action(21, names, [0.3, 0.4])
        rec.image("top", 30, b"\xff\xd8jpegbytes\xff\xd9", stamp_ns=29)
        rec.episode_end(40, success=True)
    msgs = read_all(path)
    topics = [m[0] for m in msgs]
    assert topics == [profile.TOPIC_EVENTS, profile.TOPIC_JOINT_STATES, profile.TOPIC_ACTION, "/camera/top/compressed",
                      profile.TOPIC_EVENTS]
    js = msgs[1][2]
    get = (lambda o, k: o[k]) if encoding == "json" else getattr
    assert list(get(js, "position")) == [0.1, -0.2] and list(get(js, "name")) == names
    assert msgs[1][3] == 20 and msgs[1][4] == 19
    img = msgs[3][2]
    data = base64.b64decode(img["data"]) if encoding == "json" else bytes(img.data)
    assert data == b"\xff\xd8jpegbytes\xff\xd9"
    assert msgs[3][1] == ("foxglove.CompressedImage" if encoding == "json" else "sensor_msgs/msg/CompressedImage")
    assert msgs[0][2] == {"type": "episode_start", "episode": "e0", "task": "pick"}
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["flowpro"] == {"task": "pick"}


def test_invalid_event_is_refused_before_writing(tmp_path: Path) -> None:
    with Recorder(tmp_path / "a.mcap") as rec:
        with pytest.raises(UsageError, match="rollback event lacks to_ns"):
            rec.event(1, "rollback", id=0)
        with pytest.raises(UsageError, match="unknown event type 'jump'"):
            rec.event(1, "jump")
        with pytest.raises(UsageError, match="2 joint names but 3 positions"):
            rec.joint_state(1, ["a", "b"], [1, 2, 3])


def test_unknown_encoding_lists_choices(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="unknown encoding 'xml'; valid: cdr, json"):
        Recorder(tmp_path / "a.mcap", encoding="xml")


def test_atomic_recording_appears_only_when_closed(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    rec = Recorder(path, atomic=True)
    rec.episode_start(1, episode="e", task="t")
    assert not path.exists() and (tmp_path / "a.mcap.partial").exists()
    rec.close()
    assert path.exists() and not (tmp_path / "a.mcap.partial").exists()
