"""Cameras logged as compressed video (issue 12, item 5): foxglove CompressedVideo packets (H.264 or H.265,
Annex B, ROS 2 CDR or JSON) are remuxed into the dataset's mp4 when the dataset's codec matches and the
packets fit the frame grid, else decoded and encoded; either way the dataset loads in lerobot."""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import av
import numpy as np
import pytest
from bag_factories import copy_mcap_with_video
from factories import LogSpec, write_log
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from flowpro_data.ingest.cli import main as ingest_main
from flowpro_data.ingest.compressed_video import PacketDecoder, is_keyframe, nal_first_bytes

EPISODE_FRAMES = 121  # 4 s at 30 fps, both ends included
SECOND_EPISODE_ORDINAL = 135  # the second episode starts 4.5 s into the log (camera at 30 Hz)
GOP = 45  # keyframes at 0, 1.5, 3, 4.5 s ...: both episodes start on one


def ingest(log: Path, out: Path, *extra: str) -> tuple[int, dict[str, Any]]:
    report = out.parent / f"{out.name}.report.json"
    code = ingest_main([str(log), "--out", str(out), "--report", str(report), "-q", *extra])
    return code, json.loads(report.read_text())


def log_packets(log: Path, topic: str) -> list[tuple[bytes, str]]:
    """(Annex B packet, format) of every message on ``topic``, in log order."""
    out = []
    with open(log, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic != topic:
                continue
            if channel.message_encoding == "json":
                msg = json.loads(message.data)
                out.append((base64.b64decode(msg["data"]), msg["format"]))
            else:
                msg = DecoderFactory().decoder_for("cdr", schema)(message.data)
                out.append((bytes(msg.data), msg.format))
    return out


def log_frames_rgb(log: Path, topic: str) -> list[np.ndarray]:
    """Every frame of the camera decoded straight from the log's packets, RGB (H, W, 3) uint8."""
    packets = log_packets(log, topic)
    decoder = PacketDecoder(packets[0][1])
    frames = [f for i, (p, _) in enumerate(packets) for f in decoder.decode(i, p)] + decoder.flush()
    assert [o for o, _ in frames] == list(range(len(packets)))
    return [img[:, :, ::-1] for _, img in frames]


def dataset_rgb(root: Path, key: str, indices: list[int]) -> np.ndarray:
    ds = LeRobotDataset(f"flowpro/{root.name}", root=root, video_backend="pyav")
    return np.stack([(ds[k][key].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8) for k in indices])


def video_slices(path: Path) -> list[bytes]:
    """The slice NAL units (without their length prefixes) of every packet of an mp4's H.264 stream."""
    slices = []
    with av.open(str(path)) as c:
        for packet in c.demux(video=0):
            data, i = bytes(packet), 0
            while i + 4 <= len(data):
                n = int.from_bytes(data[i:i + 4], "big")
                if data[i + 4] & 0x1F in (1, 5):
                    slices.append(data[i + 4:i + 4 + n])
                i += 4 + n
    return slices


def annexb_slices(packet: bytes) -> list[bytes]:
    parts = [p for p in packet.split(b"\x00\x00\x01") if p]
    return [p.rstrip(b"\x00") for p in parts if p[0] & 0x1F in (1, 5)]


@pytest.fixture(scope="module")
def plain_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("log") / "plain.mcap"
    write_log(path, LogSpec(episodes=2, interventions=False, cameras=("top", "wrist")), seed=2)
    return path


@pytest.fixture(scope="module")
def video_log(plain_log: Path) -> Path:
    return copy_mcap_with_video(plain_log, plain_log.with_name("video.mcap"), "h264", gop=GOP)


def test_keyframes_are_told_from_the_nal_units(video_log: Path) -> None:
    packets = log_packets(video_log, "/camera/top/video")
    keys = [i for i, (p, fmt) in enumerate(packets) if is_keyframe(p, fmt)]
    assert keys == list(range(0, len(packets), GOP))
    assert 7 in [b & 0x1F for b in nal_first_bytes(packets[0][0])]  # the keyframe carries its SPS


def test_matching_codec_remuxes_the_logs_own_packets(video_log: Path, tmp_path: Path) -> None:
    code, rep = ingest(video_log, tmp_path / "ds", "--codec", "h264")
    assert code == 0, rep
    assert not [w for w in rep["logs"][0]["warnings"] if "re-encoded" in w]
    root = tmp_path / "ds"
    ordinals = [*range(EPISODE_FRAMES), *range(SECOND_EPISODE_ORDINAL, SECOND_EPISODE_ORDINAL + EPISODE_FRAMES)]
    packets = log_packets(video_log, "/camera/top/video")
    (mp4,) = sorted((root / "videos" / "observation.images.top").rglob("*.mp4"))
    assert video_slices(mp4) == [s for o in ordinals for s in annexb_slices(packets[o][0])]  # copied, not encoded
    frames = log_frames_rgb(video_log, "/camera/top/video")
    probe = [0, 1, 60, EPISODE_FRAMES - 1, EPISODE_FRAMES, EPISODE_FRAMES + 50]
    np.testing.assert_array_equal(dataset_rgb(root, "observation.images.top", probe),
                                  np.stack([frames[ordinals[k]] for k in probe]))


def test_remux_off_or_another_codec_decodes_and_encodes(video_log: Path, tmp_path: Path) -> None:
    recipe = tmp_path / "r.toml"
    recipe.write_text('name = "r"\n[video]\ncodec = "h264"\nremux = false\n')
    frames = log_frames_rgb(video_log, "/camera/wrist/video")
    packets = log_packets(video_log, "/camera/wrist/video")
    probe = [0, 33, EPISODE_FRAMES + 7]
    ordinals = [0, 33, SECOND_EPISODE_ORDINAL + 7]
    for name, extra in (("off", ("--recipe", str(recipe))), ("av1", ("--codec", "libsvtav1"))):
        code, rep = ingest(video_log, tmp_path / name, *extra)
        assert code == 0, rep
        if name == "off":  # same codec, but encoded anew: the packets are not the log's
            mp4 = next((tmp_path / name / "videos" / "observation.images.wrist").rglob("*.mp4"))
            copied = [s for o in range(EPISODE_FRAMES) for s in annexb_slices(packets[o][0])]
            assert video_slices(mp4)[:EPISODE_FRAMES] != copied[:EPISODE_FRAMES]
        got = dataset_rgb(tmp_path / name, "observation.images.wrist", probe).astype(float)
        want = np.stack([frames[o] for o in ordinals]).astype(float)
        assert np.abs(got - want).mean() < 6, name  # the same pictures, through one more lossy encode
    info = json.loads((tmp_path / "av1" / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.top"]["info"]["video.codec"] == "av1"


def test_episodes_off_the_keyframes_are_reencoded_with_the_reason(plain_log: Path, tmp_path: Path) -> None:
    log = tmp_path / "iv.mcap"
    write_log(log, LogSpec(episodes=1, interventions=True, cameras=("top",)), seed=1)
    video = copy_mcap_with_video(log, tmp_path / "iv_video.mcap", "h264", gop=GOP)
    code, rep = ingest(video, tmp_path / "ds", "--codec", "h264")
    assert code == 0, rep
    (why,) = [w for w in rep["logs"][0]["warnings"] if "re-encoded" in w]
    assert "camera top: h264 packets re-encoded, not remuxed: episode piece 1 starts on message 69" in why
    assert LeRobotDataset("flowpro/ds", root=tmp_path / "ds", video_backend="pyav").num_episodes == 2


def test_json_h265_packets_remux_into_hevc(plain_log: Path, tmp_path: Path) -> None:
    video = copy_mcap_with_video(plain_log, tmp_path / "h265.mcap", "h265", gop=GOP, encoding="json")
    recipe = tmp_path / "r.toml"
    recipe.write_text('name = "r"\n[video]\ncodec = "hevc"\n')
    code, rep = ingest(video, tmp_path / "ds", "--recipe", str(recipe))
    assert code == 0, rep
    assert not [w for w in rep["logs"][0]["warnings"] if "re-encoded" in w]
    frames = log_frames_rgb(video, "/camera/top/video")
    probe = [5, EPISODE_FRAMES + 3]
    np.testing.assert_array_equal(dataset_rgb(tmp_path / "ds", "observation.images.top", probe),
                                  np.stack([frames[5], frames[SECOND_EPISODE_ORDINAL + 3]]))
