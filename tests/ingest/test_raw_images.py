"""Raw sensor_msgs/Image cameras (issue 12, item 2): rgb8, bgr8, rgba8, bgra8 and mono8 frames become video
like JPEG frames do; depth encodings are refused as "not supported yet"; image topics that are no camera of
the recipe are reported instead of skipped silently. The logs are ROS bags and MCAP files the tests write."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bag_factories import copy_mcap_to_bag, copy_mcap_with_raw_images, raw_images
from factories import LogSpec, write_log
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from flowpro_data.ingest.cli import main as ingest_main

CAMERAS = ("top", "wrist")
PROBE = (0, 30, 50, 97)  # of the 98 frames: both episodes of the session


def ingest(inputs: list[Path], out: Path, *extra: str) -> tuple[int, dict[str, Any]]:
    report = out.parent / f"{out.name}.report.json"
    code = ingest_main([*map(str, inputs), "--out", str(out), "--codec", "h264", "--report", str(report), "-q",
                        *extra])
    return code, json.loads(report.read_text())


def images(root: Path, key: str) -> np.ndarray:
    ds = LeRobotDataset(f"flowpro/{root.name}", root=root, video_backend="pyav")
    return np.stack([ds[k][key].numpy() for k in PROBE])


@pytest.fixture(scope="module")
def mcap_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("mcap") / "session.mcap"
    write_log(path, LogSpec(episodes=1, cameras=CAMERAS), seed=5)
    return path


@pytest.fixture(scope="module")
def jpeg_dataset(mcap_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "jpeg"
    assert ingest([mcap_log], out)[0] == 0
    return out


@pytest.mark.parametrize(("kind", "encoding", "pad"), [
    ("ros2-sqlite3", "rgb8", 0), ("ros2-sqlite3", "bgr8", 0), ("ros1", "rgba8", 0), ("ros1", "bgra8", 8),
])
def test_raw_colour_frames_give_the_same_video_as_their_jpegs(kind: str, encoding: str, pad: int, mcap_log: Path,
                                                              jpeg_dataset: Path, tmp_path: Path) -> None:
    """The raw frames hold the JPEGs' exact decoded pixels, so the encoder sees the same input."""
    bag = copy_mcap_to_bag(mcap_log, tmp_path / ("raw.bag" if kind == "ros1" else "raw"), kind,
                           transform=raw_images(encoding, pad=pad))
    code, rep = ingest([bag], tmp_path / "ds")  # cameras inferred from /camera/NAME/image_raw
    assert code == 0, rep
    for cam in CAMERAS:
        key = f"observation.images.{cam}"
        np.testing.assert_array_equal(images(tmp_path / "ds", key), images(jpeg_dataset, key), err_msg=key)


def test_mono8_frames_become_grey_video(mcap_log: Path, jpeg_dataset: Path, tmp_path: Path) -> None:
    bag = copy_mcap_to_bag(mcap_log, tmp_path / "mono", "ros2-sqlite3", transform=raw_images("mono8"))
    code, rep = ingest([bag], tmp_path / "ds")
    assert code == 0, rep
    grey = images(tmp_path / "ds", "observation.images.top")
    colour = images(jpeg_dataset, "observation.images.top")
    assert grey.shape == colour.shape
    assert np.abs(grey[:, 0] - grey[:, 1]).max() < 0.02 and np.abs(grey[:, 0] - grey[:, 2]).max() < 0.02
    luma = 0.299 * colour[:, 0] + 0.587 * colour[:, 1] + 0.114 * colour[:, 2]
    assert np.abs(grey[:, 1] - luma).mean() < 0.02  # the grey video follows the colour frames' luminance
    assert np.abs(grey[:, 1] - colour[:, 1]).mean() > 0.02  # and is not the colour video


def test_depth_camera_named_in_the_recipe_is_not_supported_yet(mcap_log: Path, tmp_path: Path) -> None:
    bag = copy_mcap_to_bag(mcap_log, tmp_path / "depth", "ros2-sqlite3",
                           transform=raw_images("rgb8", depth_topic="/camera/depth/image_raw"))
    recipe = tmp_path / "r.toml"
    recipe.write_text('name = "r"\n[cameras]\ndepth = "/camera/depth/image_raw"\nwrist = "/camera/wrist/image_raw"\n')
    code, rep = ingest([bag], tmp_path / "ds", "--recipe", str(recipe))
    assert code == 2
    err = rep["logs"][0]["errors"][0]
    assert "topic /camera/depth/image_raw" in err
    assert "raw image encoding '16UC1' (depth in mm) is not supported yet" in err


def test_an_inferred_depth_camera_is_skipped_with_a_warning(mcap_log: Path, tmp_path: Path) -> None:
    bag = copy_mcap_to_bag(mcap_log, tmp_path / "depth", "ros2-sqlite3",
                           transform=raw_images("rgb8", depth_topic="/camera/depth/image_raw"))
    code, rep = ingest([bag], tmp_path / "ds")
    assert code == 0, rep
    assert any("'16UC1'" in w and "camera 'depth' skipped" in w for w in rep["logs"][0]["warnings"])
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert [k for k in info["features"] if k.startswith("observation.images.")] == ["observation.images.wrist"]


def test_image_topics_that_are_no_camera_are_reported(mcap_log: Path, tmp_path: Path) -> None:
    bag = copy_mcap_to_bag(mcap_log, tmp_path / "other", "ros2-sqlite3",
                           transform=raw_images("rgb8", rename=lambda t: t.replace("/camera/", "/debug/")
                                                .replace("compressed", "image_raw")))
    code, rep = ingest([bag], tmp_path / "ds")
    assert code == 0, rep
    warnings = rep["logs"][0]["warnings"]
    for cam in CAMERAS:
        topic = f"/debug/{cam}/image_raw"
        assert any(f"topic {topic}: carries images (sensor_msgs/msg/Image) but is not a camera" in w
                   for w in warnings), warnings


@pytest.mark.parametrize("encoding", ["rgb8", "bgra8"])
def test_raw_frames_in_an_mcap_log(encoding: str, mcap_log: Path, jpeg_dataset: Path, tmp_path: Path) -> None:
    """ROS 2 CDR sensor_msgs/msg/Image channels in MCAP, decoded by the MCAP reader, give the same video."""
    log = copy_mcap_with_raw_images(mcap_log, tmp_path / "raw.mcap", encoding, pad=4)
    code, rep = ingest([log], tmp_path / "ds")
    assert code == 0, rep
    key = "observation.images.wrist"
    np.testing.assert_array_equal(images(tmp_path / "ds", key), images(jpeg_dataset, key))
