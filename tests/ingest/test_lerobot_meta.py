"""The ingest's own stats and LeRobot metadata writer against lerobot 0.7.1 itself (issue 12 item 7).

flowpro_data/stats.py and flowpro_data/ingest/lerobot_meta.py write what lerobot's compute_stats and
LeRobotDatasetMetadata write, so that the ingest need not import lerobot (and torch). Here lerobot is the
judge: stats are compared bit for bit (same dtype, shape and float64 bits), and the same logs ingested
through both writers give the same files: byte for byte, except stats.json, whose key order lerobot takes
from a set (compared as JSON), and meta/flowpro.json's ingestion times.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from factories import LogSpec, write_log
from lerobot.datasets import utils as lerobot_utils
from lerobot.datasets.compute_stats import aggregate_stats as lerobot_aggregate
from lerobot.datasets.compute_stats import compute_episode_stats
from lerobot.datasets.feature_utils import get_hf_features_from_features
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.video_utils import get_video_info
from lerobot.utils.constants import DEFAULT_FEATURES
from lerobot_reference import LerobotReferenceAssembler, lerobot_encoder, lerobot_image_stats

from flowpro_data import stats
from flowpro_data.ingest import dataset_writer, lerobot_meta
from flowpro_data.ingest.cli import main as ingest_main
from flowpro_data.recipe import H264_VIDEO, VideoSettings

REPO = Path(__file__).resolve().parents[2]


def assert_same_stats(ours: dict[str, np.ndarray], theirs: dict[str, np.ndarray]) -> None:
    """Same keys in the same order, and per key the same dtype, shape and bytes (so 0.0 is not -0.0)."""
    assert list(ours) == list(theirs)
    for key in theirs:
        a, b = ours[key], theirs[key]
        assert (a.dtype, a.shape) == (b.dtype, b.shape), key
        assert a.tobytes() == b.tobytes(), (key, a, b)


def vector_columns(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Episode columns of the kinds the ingest writes, with ties, constants and signed zeros."""
    return {
        "observation.state": rng.normal(0, 2, (n, 7)).astype(np.float32),
        "action": np.round(rng.normal(0, 1, (n, 3)), 1).astype(np.float32),
        "intervention.phase": rng.integers(0, 3, n).astype(np.int64),
        "constant": np.full((n, 2), -0.0, np.float32),
        "timestamp": (np.arange(n) / 30).astype(np.float32),
        "index": np.arange(1000, 1000 + n, dtype=np.int64),
    }


def features_of(columns: dict[str, np.ndarray]) -> dict[str, dict]:
    return {k: {"dtype": str(v.dtype), "shape": v.shape[1:] or (1,), "names": None} for k, v in columns.items()}


@pytest.mark.parametrize("n", [1, 2, 3, 57, 480])
def test_episode_stats_equal_lerobots_bit_for_bit(n: int) -> None:
    columns = vector_columns(np.random.default_rng(n), n)
    theirs = compute_episode_stats(columns, features_of(columns))
    for key, values in columns.items():
        assert_same_stats(stats.feature_stats(values), theirs[key])


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_non_finite_values_give_lerobots_stats(bad: float) -> None:
    """lerobot does not refuse inf or nan: its running mean turns inf into nan; ours must say the same."""
    values = np.random.default_rng(1).normal(size=(20, 3)).astype(np.float32)
    values[4, 1] = bad
    with np.errstate(invalid="ignore", over="ignore"):
        theirs = compute_episode_stats({"x": values}, features_of({"x": values}))["x"]
        assert_same_stats(stats.feature_stats(values), theirs)


@pytest.mark.parametrize(("shape", "dtype"), [((1, 3, 4, 5), np.uint8), ((7, 3, 30, 40), np.uint8),
                                              ((100, 3, 120, 160), np.uint8), ((9, 3, 12, 16), np.float32)])
def test_image_stats_equal_lerobots_bit_for_bit(shape: tuple[int, ...], dtype: type) -> None:
    rng = np.random.default_rng(sum(shape))
    frames = rng.integers(0, 256, shape).astype(dtype)
    frames[:, 1] = frames[:, 1] // 4 + 60  # a channel with a narrow range
    frames[:, 2, :2] = 255  # and one with a spike at its maximum
    assert_same_stats(stats.image_stats(frames), lerobot_image_stats(frames))


def test_image_stats_of_a_strided_view_equal_lerobots() -> None:
    """Frames that are a view of (N, H, W, C) data (not C-contiguous as (N, C, H, W)) take the other
    counting path; the stats are the same bits."""
    frames_hwc = np.random.default_rng(3).integers(0, 256, (6, 20, 24, 3), dtype=np.uint8)
    view = frames_hwc.transpose(0, 3, 1, 2)
    assert not view.flags.c_contiguous
    assert_same_stats(stats.image_stats(view), lerobot_image_stats(np.ascontiguousarray(view)))


def test_aggregate_equals_lerobots_over_episodes() -> None:
    """Running (one episode at a time, as save_episode does) and all at once, images included."""
    rng = np.random.default_rng(7)
    episodes = []
    for n in (1, 5, 40, 300):
        columns = vector_columns(rng, n)
        ep = compute_episode_stats(columns, features_of(columns))
        ep["observation.images.top"] = lerobot_image_stats(rng.integers(0, 256, (4, 3, 10, 12), dtype=np.uint8))
        episodes.append(ep)
    ours = theirs = episodes[0]
    for ep in episodes[1:]:
        ours, theirs = stats.aggregate_stats([ours, ep]), lerobot_aggregate([theirs, ep])
    together_ours, together_theirs = stats.aggregate_stats(episodes), lerobot_aggregate(episodes)
    assert set(ours) == set(theirs) == set(together_theirs)
    for key in theirs:
        assert_same_stats(ours[key], theirs[key])
        assert_same_stats(together_ours[key], together_theirs[key])


def test_layout_constants_and_schema_are_lerobots() -> None:
    assert lerobot_meta.DEFAULT_FEATURES == DEFAULT_FEATURES
    assert lerobot_meta.CODEBASE_VERSION == "v3.0"
    assert lerobot_meta.DATA_PATH == lerobot_utils.DEFAULT_DATA_PATH
    assert lerobot_meta.VIDEO_PATH == lerobot_utils.DEFAULT_VIDEO_PATH
    assert lerobot_meta.EPISODES_PATH == lerobot_utils.DEFAULT_EPISODES_PATH
    assert lerobot_meta.TASKS_PATH == lerobot_utils.DEFAULT_TASKS_PATH
    assert lerobot_meta.STATS_PATH == lerobot_utils.STATS_PATH
    assert lerobot_meta.CHUNKS_SIZE == lerobot_utils.DEFAULT_CHUNK_SIZE
    assert lerobot_meta.DATA_FILES_SIZE_IN_MB == lerobot_utils.DEFAULT_DATA_FILE_SIZE_IN_MB
    assert lerobot_meta.VIDEO_FILES_SIZE_IN_MB == lerobot_utils.DEFAULT_VIDEO_FILE_SIZE_IN_MB
    assert list(lerobot_meta.INFO_DEFAULTS) == [f.name for f in lerobot_utils.DatasetInfo.__dataclass_fields__.values()]
    features = {"observation.state": {"dtype": "float32", "shape": (6,), "names": None},
                "observation.images.top": {"dtype": "video", "shape": (48, 64, 3), "names": None},
                "flag": {"dtype": "bool", "shape": (1,), "names": None}, **DEFAULT_FEATURES}
    theirs = get_hf_features_from_features(features).arrow_schema
    assert lerobot_meta.data_schema(features).equals(theirs, check_metadata=True)


@pytest.mark.parametrize("video", [VideoSettings(), VideoSettings(preset=None), H264_VIDEO],
                         ids=["av1", "av1-no-preset", "h264"])
def test_video_info_is_lerobots(video: VideoSettings, ingested: tuple[Path, Path]) -> None:
    clip = next((ingested[0] / "videos").rglob("*.mp4"))
    theirs = get_video_info(clip, video_encoder=lerobot_encoder(video))
    ours = lerobot_meta.probe_video_info(clip, lerobot_meta.encoder_record(video))
    assert list(ours.items()) == list(theirs.items())


# --- whole datasets --------------------------------------------------------------------------------------
def ingest_both_ways(logs: Path, root: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """a.mcap then --append b.mcap, once with the ingest's writer and once with lerobot's."""
    out = {}
    for name, assembler in (("ours", dataset_writer.DatasetAssembler), ("lerobot", LerobotReferenceAssembler)):
        with monkeypatch.context() as m:
            m.setattr(dataset_writer, "DatasetAssembler", assembler)
            out[name] = root / name
            assert ingest_main([str(logs / "a.mcap"), "--out", str(out[name]), "-q"]) == 0
            assert ingest_main([str(logs / "b.mcap"), "--out", str(out[name]), "--append", "-q"]) == 0
    return out["ours"], out["lerobot"]


@pytest.fixture(scope="module")
def ingested(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    logs = tmp_path_factory.mktemp("logs")
    # 6 session episodes with a rollback each: 12 dataset episodes, more than one 10-row batch
    write_log(logs / "a.mcap", LogSpec(episodes=6, cameras=("top", "wrist")), seed=3)
    write_log(logs / "b.mcap", LogSpec(episodes=1, cameras=("top", "wrist"), encoding="json", task="stack it"),
              seed=4)
    with pytest.MonkeyPatch.context() as monkeypatch:
        return ingest_both_ways(logs, tmp_path_factory.mktemp("out"), monkeypatch)


def test_same_files_as_lerobots_writer(ingested: tuple[Path, Path]) -> None:
    ours, theirs = ingested
    files = sorted(p.relative_to(theirs) for p in theirs.rglob("*") if p.is_file())
    assert sorted(p.relative_to(ours) for p in ours.rglob("*") if p.is_file()) == files
    assert Path("meta/episodes/chunk-000/file-001.parquet") in files  # the append started a new file
    assert pq.ParquetFile(theirs / "meta/episodes/chunk-000/file-000.parquet").metadata.num_row_groups == 2
    for rel in files:
        a, b = (ours / rel).read_bytes(), (theirs / rel).read_bytes()
        if rel.as_posix() == lerobot_meta.STATS_PATH:
            assert json.loads(a) == json.loads(b)
        elif rel.name == "flowpro.json":
            ja, jb = json.loads(a), json.loads(b)
            for source in ja["sources"] + jb["sources"]:
                source.pop("ingested_at")
            assert ja == jb
        else:
            assert a == b, rel


def test_lerobot_loads_the_appended_dataset(ingested: tuple[Path, Path]) -> None:
    ours = ingested[0]
    ds = LeRobotDataset("flowpro/ours", root=ours, video_backend="pyav")
    assert ds.num_episodes == 14
    assert ds.meta.tasks.index.tolist() == ["pick up the cube and place it in the bin", "stack it"]
    assert ds[len(ds) - 1]["task"] == "stack it"
    assert ds.meta.stats["observation.images.top"]["mean"].shape == (3, 1, 1)


def test_image_stats_count_every_frame_of_the_episode(tmp_path: Path) -> None:
    """As lerobot's compute_episode_stats does: an episode's image count is its length, not the number of
    frames sampled for the estimate (lerobot samples fewer than all from 100 frames on), so the dataset's
    image mean weights episodes by length."""
    from flowpro_data.ingest.run import IngestConfig, run_ingest
    from flowpro_data.recipe import load_recipe
    from flowpro_data.sim.session import SimConfig, record_session

    recipe = load_recipe("sim_bimanual")
    record_session(tmp_path / "s.mcap", SimConfig(seed=3, episodes=1, mode="expert", cameras=("top",),
                                                  resolution=(48, 64), recipe=recipe))
    assert run_ingest(IngestConfig(inputs=(str(tmp_path / "s.mcap"),), out=tmp_path / "ds", recipe=recipe)
                      ).exit_code == 0
    episodes = pq.read_table(tmp_path / "ds" / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    lengths = episodes["length"]
    assert min(lengths) > 150  # long enough that the estimate samples fewer frames than the episode has
    assert [c[0] for c in episodes["stats/observation.images.top/count"]] == lengths


def test_an_ingest_imports_neither_torch_nor_lerobot(ingested: tuple[Path, Path], tmp_path: Path) -> None:
    """A fresh interpreter runs a whole ingest and an --append; then none of the heavy modules is loaded."""
    log = tmp_path / "c.mcap"
    write_log(log, LogSpec(episodes=1, cameras=("top",), interventions=False), seed=5)
    code = (
        "import json, sys\n"
        "from flowpro_data.ingest.cli import main\n"
        f"assert main([{str(log)!r}, '--out', {str(tmp_path / 'ds')!r}, '-q']) == 0\n"
        f"assert main([{str(log)!r}, '--out', {str(tmp_path / 'ds')!r}, '--append', '--force', '-q']) == 0\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    loaded = set(json.loads(proc.stdout.strip().splitlines()[-1]))
    assert "pyarrow" in loaded  # the check sees the modules the ingest used
    assert loaded.isdisjoint({"torch", "torchvision", "lerobot", "datasets"}), loaded
    assert json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())["total_episodes"] == 2
