"""End to end: logs -> flowpro-ingest -> a dataset that lerobot loads, plays and visualises."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from factories import LogSpec, write_log
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from flowpro_data.ingest.cli import main as ingest_main

FPS = 30


def load(root: Path) -> LeRobotDataset:
    return LeRobotDataset(f"flowpro/{root.name}", root=root, video_backend="pyav")


def frames_table(root: Path) -> pd.DataFrame:
    """Every frame of a dataset, read straight from its parquet files."""
    files = sorted((root / "data").rglob("*.parquet"))
    return pd.concat([pq.read_table(p).to_pandas() for p in files], ignore_index=True)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("logs")
    write_log(d / "a.mcap", LogSpec(episodes=2, cameras=("top", "wrist")), seed=0)
    write_log(d / "b.mcap", LogSpec(episodes=1, cameras=("top", "wrist"), encoding="json"), seed=1)
    return d


@pytest.fixture(scope="module")
def dataset(logs: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("out") / "ds"
    assert ingest_main([str(logs), "--out", str(out), "-q"]) == 0
    return out


def test_lerobot_loads_the_dataset_offline(dataset: Path) -> None:
    ds = load(dataset)
    # per session episode: [0, 1.5] s -> 46 frames, then [2.3, 4.0] s -> 52 frames; the rewind is absent
    assert ds.num_episodes == 6
    assert ds.num_frames == 3 * (46 + 52)
    assert set(ds.meta.video_keys) == {"observation.images.top", "observation.images.wrist"}
    item = ds[50]
    assert item["observation.state"].shape == (12,)
    assert item["observation.images.top"].shape == (3, 48, 64)
    assert item["task"] == "pick up the cube and place it in the bin"
    assert ds.meta.info["codebase_version"] == "v3.0"


def test_every_video_has_as_many_frames_as_the_parquet_says(dataset: Path) -> None:
    ds = load(dataset)
    episodes = ds.meta.episodes.to_pandas()
    for key in ds.meta.video_keys:
        for (chunk, file), group in episodes.groupby([f"videos/{key}/chunk_index", f"videos/{key}/file_index"]):
            path = dataset / ds.meta.video_path.format(video_key=key, chunk_index=chunk, file_index=file)
            with av.open(str(path)) as container:
                n_video = sum(1 for _ in container.decode(video=0))
            assert n_video == int(group["length"].sum())
            spans = (group[f"videos/{key}/to_timestamp"] - group[f"videos/{key}/from_timestamp"]) * FPS
            np.testing.assert_allclose(spans.to_numpy(), group["length"].to_numpy())


def test_decoded_frames_follow_the_camera(dataset: Path) -> None:
    """Frame k of an episode shows the camera image nearest to its grid time (the factory's pattern)."""
    ds = load(dataset)
    a = ds[0]["observation.images.top"].numpy()
    b = ds[10]["observation.images.top"].numpy()
    assert np.abs(a - b).mean() > 0.01  # the textured pattern moves between frames


def test_phases_and_interventions_table_agree(dataset: Path) -> None:
    frames = frames_table(dataset)
    iv = pq.read_table(dataset / "meta" / "interventions.parquet").to_pandas()
    assert len(iv) == 3 and iv["intervention_index"].tolist() == [0, 1, 2]
    assert set(iv["kind"]) == {"rollback"}
    for _, row in iv.iterrows():
        neg = frames[(frames.episode_index == row.negative_episode_index)]
        labelled = neg[neg["intervention.phase"] == 1]
        assert labelled.frame_index.min() == row.negative_first_frame
        assert labelled.frame_index.max() == row.negative_last_frame == neg.frame_index.max()
        assert (labelled["intervention.index"] == row.intervention_index).all()
        # rollback to 0.8 s of a segment starting at 0 s
        assert row.negative_first_frame == 24
        cor = frames[(frames.episode_index == row.correction_episode_index)]
        corr = cor[cor["intervention.phase"] == 2]
        assert (corr.frame_index.min(), corr.frame_index.max()) == (row.correction_first_frame,
                                                                    row.correction_last_frame)
        assert row.correction_first_frame == 0 and row.correction_last_frame == 30
        assert row.teleop_end_ns - row.teleop_start_ns == 1_000_000_000
    auto = frames[frames["intervention.phase"] == 0]
    assert (auto["intervention.index"] == -1).all()
    assert frames["index"].tolist() == list(range(len(frames)))


def test_lerobot_dataset_viz_opens_it(dataset: Path, tmp_path: Path) -> None:
    viz = Path(sys.executable).parent / "lerobot-dataset-viz"
    env = os.environ | {"CI": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run([str(viz), "--repo-id", "flowpro/ds", "--root", str(dataset), "--episode-index", "1",
                           "--save", "1", "--output-dir", str(tmp_path), "--num-workers", "0"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (rrd,) = tmp_path.glob("*.rrd")
    assert rrd.stat().st_size > 10_000


def test_cdr_and_json_logs_give_identical_frames(tmp_path: Path) -> None:
    for enc in ("cdr", "json"):
        write_log(tmp_path / f"{enc}.mcap", LogSpec(encoding=enc), seed=7)
        assert ingest_main([str(tmp_path / f"{enc}.mcap"), "--out", str(tmp_path / enc), "-q"]) == 0
    a, b = frames_table(tmp_path / "cdr"), frames_table(tmp_path / "json")
    np.testing.assert_array_equal(np.stack(a["observation.state"]), np.stack(b["observation.state"]))
    np.testing.assert_array_equal(np.stack(a["action"]), np.stack(b["action"]))
    np.testing.assert_array_equal(a["intervention.phase"], b["intervention.phase"])


def test_recipe_ingest_checks_joint_names_and_uses_recipe_cameras(tmp_path: Path) -> None:
    write_log(tmp_path / "a.mcap", LogSpec(cameras=("top", "left_wrist", "right_wrist")), seed=2)
    out = tmp_path / "ds"
    assert ingest_main([str(tmp_path / "a.mcap"), "--out", str(out), "--recipe", "sim_bimanual", "-q"]) == 0
    ds = load(out)
    assert ds.meta.robot_type == "so101_bimanual"
    assert ds.meta.features["observation.state"]["names"][0] == "left_shoulder_pan"
    assert len(ds.meta.video_keys) == 3


def _stats(root: Path) -> dict:
    return json.loads((root / "meta" / "stats.json").read_text())


def test_append_keeps_indices_stats_and_interventions_consistent(logs: Path, dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    assert ingest_main([str(logs / "a.mcap"), "--out", str(out), "-q"]) == 0
    assert ingest_main([str(logs / "b.mcap"), "--out", str(out), "--append", "-q"]) == 0
    appended, whole = frames_table(out), frames_table(dataset)
    for col in ("index", "episode_index", "frame_index", "intervention.phase", "intervention.index", "task_index"):
        assert appended[col].tolist() == whole[col].tolist(), col
    iv_a = pq.read_table(out / "meta" / "interventions.parquet").to_pandas().drop(columns=["source_log"])
    iv_w = pq.read_table(dataset / "meta" / "interventions.parquet").to_pandas().drop(columns=["source_log"])
    assert iv_a.equals(iv_w)
    sa, sw = _stats(out), _stats(dataset)
    for key in ("observation.state", "action", "intervention.phase"):
        for stat in ("mean", "std", "min", "max", "count"):
            np.testing.assert_allclose(sa[key][stat], sw[key][stat], rtol=1e-5, atol=1e-6)
    ds = load(out)
    assert ds.num_episodes == 6 and ds.num_frames == len(whole)
    ds[len(ds) - 1]  # the appended videos decode


def test_the_same_log_twice_is_skipped_unless_forced(logs: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    assert ingest_main([str(logs / "a.mcap"), "--out", str(out), "-q"]) == 0
    before = (out / "meta" / "info.json").read_text()
    report = tmp_path / "r.json"
    assert ingest_main([str(logs / "a.mcap"), "--out", str(out), "--append", "--report", str(report), "-q"]) == 0
    rep = json.loads(report.read_text())
    assert rep["logs"][0]["status"] == "skipped" and "already in" in rep["logs"][0]["warnings"][0]
    assert (out / "meta" / "info.json").read_text() == before
    assert ingest_main([str(logs / "a.mcap"), "--out", str(out), "--append", "--force", "-q"]) == 0
    assert load(out).num_episodes == 8


def test_existing_output_is_refused_unless_append_or_overwrite(logs: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert ingest_main([str(logs / "a.mcap"), "--out", str(out), "-q"]) == 2
    assert "exists; pass --append to add to it or --overwrite to replace it" in capsys.readouterr().err
    assert (out / "keep.txt").exists()
    # --overwrite replaces a flowpro dataset only, never a directory of other files (issue 11, item 1)
    assert ingest_main([str(logs / "a.mcap"), "--out", str(out), "--overwrite", "-q"]) == 2
    assert "it is a directory, not a flowpro dataset" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "x"
    (out / "keep.txt").unlink()
    assert ingest_main([str(logs / "a.mcap"), "--out", str(out), "--overwrite", "-q"]) == 0  # empty: allowed
    assert ingest_main([str(logs / "a.mcap"), "--out", str(out), "--overwrite", "-q"]) == 0  # a dataset
    assert load(out).num_episodes == 4


def test_parallel_workers_give_the_same_dataset(logs: Path, dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    assert ingest_main([str(logs), "--out", str(out), "--workers", "2", "-q"]) == 0
    assert frames_table(out).equals(frames_table(dataset))


def test_ros2_bag_directory_is_one_log(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    write_log(bag / "bag_0.mcap", LogSpec(cameras=()), seed=3)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: 8\n  storage_identifier: mcap\n"
                                       "  relative_file_paths:\n    - bag_0.mcap\n")
    out = tmp_path / "ds"
    assert ingest_main([str(tmp_path), "--out", str(out), "-q"]) == 0
    ds = load(out)
    assert ds.num_episodes == 2 and not ds.meta.video_keys


def test_log_without_events_is_one_demonstration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_log(tmp_path / "demo.mcap", LogSpec(with_events=False, cameras=()), seed=4)
    out = tmp_path / "ds"
    assert ingest_main([str(tmp_path / "demo.mcap"), "--out", str(out), "-q"]) == 2
    report = json.loads((tmp_path / "ds.ingest-report.json").read_text())
    assert "the log has no events and no task: pass --task" in report["logs"][0]["errors"][0]
    assert ingest_main([str(tmp_path / "demo.mcap"), "--out", str(out), "--task", "stack", "-q"]) == 0
    ds = load(out)
    assert ds.num_episodes == 1 and ds[0]["task"] == "stack"
    assert (frames_table(out)["intervention.phase"] == 0).all()
    write_log(tmp_path / "meta.mcap", LogSpec(with_events=False, cameras=(), metadata={"task": "wipe"}), seed=5)
    assert ingest_main([str(tmp_path / "meta.mcap"), "--out", str(tmp_path / "m"), "-q"]) == 0
    assert load(tmp_path / "m")[0]["task"] == "wipe"


LEADER_FOLLOWER_RECIPE = """
name = "leader_follower"
task = "fold the towel"
[dataset]
fps = 25
[topics]
state = ["/robot/arm_left_follow/joint_states", "/robot/arm_right_follow/joint_states"]
action = ["/robot/arm_left_lead/joint_states", "/robot/arm_right_lead/joint_states"]
state_joints = ["l1", "l2", "r1", "r2"]
action_joints = ["l1", "l2", "r1", "r2"]
[cameras]
"""


def test_state_and_action_assembled_from_several_topics(tmp_path: Path) -> None:
    from flowpro_data.recorder import Recorder

    recipe = tmp_path / "lf.toml"
    recipe.write_text(LEADER_FOLLOWER_RECIPE)
    log = tmp_path / "lf.mcap"
    t0 = 1_000_000_000_000
    with Recorder(log) as rec:
        for k in range(401):  # 2 s at 200 Hz
            t = t0 + k * 5_000_000
            rec.joint_state(t, ["l2", "l1"], [k, -k], topic="/robot/arm_left_follow/joint_states")
            rec.joint_state(t, ["r1", "r2"], [2 * k, 3 * k], topic="/robot/arm_right_follow/joint_states")
            rec.action(t, ["l1", "l2"], [0.5, 0.25], topic="/robot/arm_left_lead/joint_states")
            rec.action(t, ["r1", "r2"], [1.5, 1.25], topic="/robot/arm_right_lead/joint_states")
    out = tmp_path / "ds"
    assert ingest_main([str(log), "--out", str(out), "--recipe", str(recipe), "-q"]) == 0
    ds = load(out)
    assert ds.fps == 25 and ds.num_frames == 51 and not ds.meta.video_keys
    assert ds.meta.features["observation.state"]["names"] == ["l1", "l2", "r1", "r2"]
    s = ds[4]["observation.state"].tolist()  # frame 4 = 0.16 s = sample 32
    assert s == [-32.0, 32.0, 64.0, 96.0]
    assert ds[4]["action"].tolist() == [0.5, 0.25, 1.5, 1.25]
    assert ds[0]["task"] == "fold the towel"


def test_append_with_another_frame_rate_is_refused(logs: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    assert ingest_main([str(logs / "a.mcap"), "--out", str(out), "-q"]) == 0
    recipe = tmp_path / "r.toml"
    recipe.write_text('name = "r50"\n[dataset]\nfps = 50\n')
    assert ingest_main([str(logs / "b.mcap"), "--out", str(out), "--append", "--recipe", str(recipe), "-q"]) == 2
    assert "has 30 fps but the recipe r50 resamples to 50 fps" in capsys.readouterr().err
