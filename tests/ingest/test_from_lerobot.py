"""flowpro-ingest --from-lerobot on real lerobot datasets (written by LeRobotDataset.create with DAgger and
HIL-SERL columns): every frame's labels, the reused videos, build-pairs on the result, bad input."""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from lerobot.configs.video import RGBEncoderConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from flowpro_data.ingest.cli import main as ingest_main
from flowpro_data.ingest.run import staging_dir, staging_lock
from flowpro_data.ingest.takeovers import operator_runs, split_episode
from flowpro_data.pairs.cli import main as pairs_main
from flowpro_data.recipe import load_recipe

FPS = 30
JOINTS = list(load_recipe("sim_bimanual").joint_names or ())
HOME_RAD = np.array([0.0, -1.0, 0.6, 1.5, 0.0, 0.5] * 2)
CAMERAS = ("top", "wrist")
HEIGHT, WIDTH = 48, 64
TASK = "pick up the cube and place it in the bin"


@dataclass(frozen=True)
class SourceSpec:
    """A source dataset: per episode its length and operator runs (inclusive frame ranges)."""

    column: str
    episodes: tuple[tuple[int, tuple[tuple[int, int], ...]], ...]


DAGGER = SourceSpec("intervention", (
    (90, ((40, 59), (65, 79))),  # two takeovers; the second's tau_l is cut short by the first correction
    (60, ()),                    # autonomous only
    (50, ((20, 49),)),           # the correction runs to the end of the episode
))
HIL_SERL = SourceSpec("complementary_info.is_intervention", (
    (60, ((35, 50),)),
    (40, ((0, 9),)),             # the operator drives from the first frame: left out
    (40, ((10, 15),)),
))


def pixel_value(global_frame: int, camera: int) -> int:
    """Flat gray level of a source frame: differs by 5 between neighbouring frames, so an off-by-one seek fails."""
    return 10 + (5 * global_frame + 60 * camera) % 230


def joint_state(t_s: np.ndarray) -> np.ndarray:
    """(T, 12) smooth joint positions around the SO-101 home pose, well inside the limits."""
    w = 2 * np.pi / 4.0
    phase = np.arange(12) * 0.7
    return HOME_RAD + 0.15 * np.sin(w * t_s[:, None] + phase)


def write_source(root: Path, spec: SourceSpec) -> Path:
    """A LeRobot v3.0 dataset written by lerobot itself (H.264 for speed), with the spec's operator frames."""
    features: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": (12,), "names": JOINTS},
        "action": {"dtype": "float32", "shape": (12,), "names": JOINTS},
        **{f"observation.images.{c}": {"dtype": "video", "shape": (HEIGHT, WIDTH, 3),
                                       "names": ["height", "width", "channels"]} for c in CAMERAS},
    }
    hil = spec.column.startswith("complementary_info")
    features[spec.column] = {"dtype": "float32" if hil else "bool", "shape": (1,), "names": None}
    if hil:
        features["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    ds = LeRobotDataset.create("test/rollout_src", FPS, features, root=root, use_videos=True, video_backend="pyav",
                               rgb_encoder=RGBEncoderConfig(vcodec="h264", crf=10, preset=None))
    g = 0
    for length, runs in spec.episodes:
        operator = np.zeros(length, dtype=bool)
        for a, b in runs:
            operator[a:b + 1] = True
        q = joint_state(np.arange(length) / FPS + g / FPS)
        for f in range(length):
            frame: dict[str, Any] = {"observation.state": q[f].astype(np.float32),
                                     "action": q[min(f + 2, length - 1)].astype(np.float32), "task": TASK}
            for c, cam in enumerate(CAMERAS):
                frame[f"observation.images.{cam}"] = np.full((HEIGHT, WIDTH, 3), pixel_value(g, c), np.uint8)
            frame[spec.column] = (np.array([float(operator[f])], np.float32) if hil
                                  else np.array([operator[f]], dtype=bool))
            if hil:
                frame["next.reward"] = np.array([float(f == length - 1)], np.float32)
            ds.add_frame(frame)
            g += 1
        ds.save_episode()
    ds.finalize()
    return root


def expected_labels(spec: SourceSpec, negative_frames: int, skip: frozenset[int] = frozenset()
                    ) -> list[dict[str, Any]]:
    """The new episodes, written out by hand from the spec (independent of the code under test)."""
    episodes: list[dict[str, Any]] = []
    iv = 0
    g = 0
    for e, (length, runs) in enumerate(spec.episodes):
        if e in skip:
            g += length
            continue
        cuts = [0, *[a for a, _ in runs], length]
        phase = [0] * length
        ivx = [-1] * length
        prev_end = -1
        for k, (a, b) in enumerate(runs):
            for f in range(max(prev_end + 1, a - negative_frames), a):
                phase[f], ivx[f] = 1, iv + k
            for f in range(a, b + 1):
                phase[f], ivx[f] = 2, iv + k
            prev_end = b
        for lo, hi in itertools.pairwise(cuts):
            episodes.append({"source_episode": e, "source_first": g + lo, "length": hi - lo,
                             "phase": phase[lo:hi], "ivx": ivx[lo:hi]})
        iv += len(runs)
        g += length
    return episodes


def run_cli(tmp: Path, src: Path, *extra: str, out: str = "ds") -> tuple[int, dict[str, Any], Path]:
    report = tmp / f"{out}.report.json"
    code = ingest_main(["--from-lerobot", str(src), "--out", str(tmp / out), "--report", str(report), "-q", *extra])
    return code, json.loads(report.read_text()) if report.exists() else {}, tmp / out


def tree_digest(root: Path) -> dict[str, tuple[str, int]]:
    return {p.relative_to(root).as_posix(): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dagger(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any], dict[str, tuple[str, int]]]:
    tmp = tmp_path_factory.mktemp("dagger")
    src = write_source(tmp / "src", DAGGER)
    before = tree_digest(src)
    code, report, out = run_cli(tmp, src)
    assert code == 0, report
    return src, out, report, before


@pytest.fixture(scope="module")
def hil_serl(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any], int]:
    tmp = tmp_path_factory.mktemp("hil")
    src = write_source(tmp / "src", HIL_SERL)
    code, report, out = run_cli(tmp, src, "--negative-seconds", "0.5")
    return src, out, report, code


def load(root: Path) -> LeRobotDataset:
    return LeRobotDataset("flowpro/test", root=root, video_backend="pyav")


def check_labels(out: Path, spec: SourceSpec, negative_frames: int, skip: frozenset[int] = frozenset()) -> None:
    ds = load(out)
    expected = expected_labels(spec, negative_frames, skip)
    assert ds.meta.total_episodes == len(expected)
    assert ds.meta.total_frames == sum(e["length"] for e in expected)
    data = ds.hf_dataset.with_format("numpy")[:]
    src = load(out.parent / "src").hf_dataset.with_format("numpy")[:]
    row = 0
    for new_ep, e in enumerate(expected):
        n = e["length"]
        rows = slice(row, row + n)
        assert ds.meta.episodes[new_ep]["length"] == n
        np.testing.assert_array_equal(data["episode_index"][rows], new_ep)
        np.testing.assert_array_equal(data["frame_index"][rows], np.arange(n))
        np.testing.assert_allclose(data["timestamp"][rows], np.arange(n) / FPS, atol=1e-6)
        np.testing.assert_array_equal(data["index"][rows], np.arange(row, row + n))
        assert data["intervention.phase"][rows].tolist() == e["phase"], new_ep
        assert data["intervention.index"][rows].tolist() == e["ivx"], new_ep
        src_rows = slice(e["source_first"], e["source_first"] + n)
        np.testing.assert_array_equal(data["observation.state"][rows], src["observation.state"][src_rows])
        np.testing.assert_array_equal(data["action"][rows], src["action"][src_rows])
        np.testing.assert_array_equal(data[spec.column][rows], src[spec.column][src_rows])
        row += n


# --- DAgger ------------------------------------------------------------------------------------------------

def test_dagger_every_frame_is_labelled(dagger: tuple[Path, Path, dict[str, Any], Any]) -> None:
    _, out, report, _ = dagger
    check_labels(out, DAGGER, negative_frames=FPS)
    assert report["kind"] == "dagger" and report["intervention_column"] == "intervention"
    assert (report["episodes"], report["frames"], report["interventions"]) == (6, 200, 3)
    assert report["warnings"] == ["tau_l is shorter than 30 frames before 2 takeover(s): the episode starts or "
                                  "the previous correction ends less than that before them"]


def test_dagger_interventions_table(dagger: tuple[Path, Path, dict[str, Any], Any]) -> None:
    _, out, _, _ = dagger
    iv = pq.read_table(out / "meta" / "interventions.parquet").to_pylist()
    cols = ("intervention_index", "kind", "session_episode", "log_intervention_id", "negative_episode_index",
            "negative_first_frame", "negative_last_frame", "correction_episode_index", "correction_first_frame",
            "correction_last_frame")
    assert [tuple(r[c] for c in cols) for r in iv] == [
        (0, "dagger", "0", 0, 0, 10, 39, 1, 0, 19),
        (1, "dagger", "0", 1, 1, 20, 24, 2, 0, 14),   # tau_l = frames 60-64: starts after the first correction
        (2, "dagger", "2", 0, 4, 0, 19, 5, 0, 29),    # tau_w runs to the end: no episode follows it
    ]
    ns = 1_000_000_000
    assert (iv[0]["rollback_to_ns"], iv[0]["intervention_ns"], iv[0]["teleop_start_ns"], iv[0]["teleop_end_ns"]) \
        == (10 * ns // FPS, 40 * ns // FPS, 40 * ns // FPS, 60 * ns // FPS)
    assert iv[0]["session_success"] is None
    meta = json.loads((out / "meta" / "flowpro.json").read_text())
    assert iv[0]["source_sha256"] == meta["sources"][0]["sha256"] and len(iv[0]["source_sha256"]) == 64
    assert meta["sources"][0]["from_lerobot"]["episode_map"] == [[0, 0, 2], [1, 3, 3], [2, 4, 5]]


def test_dagger_video_frames_are_the_source_frames(dagger: tuple[Path, Path, dict[str, Any], Any]) -> None:
    src, out, _, _ = dagger
    ds, source = load(out), load(src)
    # first and last frames of every new episode (the split points), plus one inside
    picks = sorted({int(i) for ep in ds.meta.episodes for i in (ep["dataset_from_index"],
                                                                ep["dataset_to_index"] - 1)} | {75})
    for i in picks:
        item, ref = ds[i], source[i]  # no frame is dropped in this dataset: same global index
        for c, cam in enumerate(CAMERAS):
            key = f"observation.images.{cam}"
            assert abs(float(item[key].mean()) * 255 - pixel_value(i, c)) < 1.5, (i, cam)
            np.testing.assert_array_equal(item[key].numpy(), ref[key].numpy())


def test_dagger_source_untouched_and_videos_linked(dagger: tuple[Path, Path, dict[str, Any], Any]) -> None:
    src, out, _, before = dagger
    assert tree_digest(src) == before
    src_videos = sorted((src / "videos").rglob("*.mp4"))
    assert len(src_videos) == len(CAMERAS)
    for video in src_videos:
        twin = out / video.relative_to(src)
        assert twin.stat().st_ino == video.stat().st_ino  # hard link: no bytes copied
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.top"]["info"]["video.codec"] == "h264"
    assert info["features"]["intervention.phase"]["dtype"] == "int64"
    assert not list(out.parent.glob(".ds.flowpro-staging*"))


def test_dagger_stats(dagger: tuple[Path, Path, dict[str, Any], Any]) -> None:
    src, out, _, _ = dagger
    new, old = load(out).meta.stats, load(src).meta.stats
    for key in ("observation.state", "action", "observation.images.top"):
        np.testing.assert_allclose(new[key]["mean"], old[key]["mean"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(new[key]["std"], old[key]["std"], rtol=1e-4, atol=1e-6)
    assert int(new["observation.state"]["count"][0]) == 200
    np.testing.assert_allclose(new["intervention.phase"]["max"], [2])


def test_build_pairs_on_a_dagger_import(dagger: tuple[Path, Path, dict[str, Any], Any],
                                        capsys: pytest.CaptureFixture[str]) -> None:
    _, out, _, _ = dagger
    assert pairs_main([str(out), "--round", "1", "--workers", "1"]) == 0
    assert "preference rollback" in capsys.readouterr().out
    rows = pq.read_table(out / "pairs" / "round-001.parquet").to_pandas()
    iv = pq.read_table(out / "meta" / "interventions.parquet").to_pandas()
    n_neg = int((iv.negative_last_frame - iv.negative_first_frame + 1).sum())
    n_cor = int((iv.correction_last_frame - iv.correction_first_frame + 1).sum())
    pref = rows[rows.kind == "preference"]
    assert len(pref) >= 0.9 * n_neg and (rows.source == "correction").sum() == n_cor
    assert set(pref.intervention_index) == {0, 1, 2}
    # the rejected chunk is the policy's recorded commands from M on, held at the takeover
    data = load(out).hf_dataset.with_format("numpy")[:]
    r = pref[pref.intervention_index == 0].iloc[0]
    first = int(np.flatnonzero(data["episode_index"] == r.episode_index)[0])
    stop = first + int(iv.negative_last_frame[0])
    m = first + int(r.frame_index)
    np.testing.assert_allclose(np.stack(r.rejected), data["action"][np.minimum(np.arange(m, m + 30), stop)],
                               atol=1e-6)
    # tau_l ends at the takeover state, where tau_w starts: its last state is one frame of motion from tau_w
    for ivx, rows_of in pref.groupby("intervention_index"):
        last = rows_of[rows_of.frame_index == int(iv.negative_last_frame[ivx])]
        assert len(last) == 1 and float(last.align_distance.iloc[0]) == pytest.approx(rows_of.align_distance.min())
        assert float(last.align_distance.iloc[0]) < 0.05


# --- HIL-SERL ----------------------------------------------------------------------------------------------

def test_hil_serl_import_leaves_out_a_first_frame_takeover(hil_serl: tuple[Path, Path, dict[str, Any], int]
                                                             ) -> None:
    _, out, report, code = hil_serl
    assert code == 1 and report["exit_code"] == 1 and report["dataset_written"]
    assert report["kind"] == "hil_serl" and report["negative_frames"] == 15
    assert report["rejected"] == ["source episode 1: the operator drives from its first frame (frames 0-9 of 40), "
                                  "so no policy frames precede the takeover"]
    assert (report["source_episodes"], report["imported_source_episodes"], report["episodes"]) == (3, 2, 4)
    check_labels(out, HIL_SERL, negative_frames=15, skip=frozenset({1}))
    iv = pq.read_table(out / "meta" / "interventions.parquet").to_pylist()
    assert [r["kind"] for r in iv] == ["hil_serl", "hil_serl"]
    assert [r["session_episode"] for r in iv] == ["0", "2"]


def test_hil_serl_videos_after_the_left_out_episode(hil_serl: tuple[Path, Path, dict[str, Any], int]) -> None:
    _, out, _, _ = hil_serl
    ds = load(out)
    # new episode 2 is source episode 2's first part (source frames 100..109); episode 3 starts at frame 110
    for new_ep, source_first in ((2, 100), (3, 110)):
        ep = ds.meta.episodes[new_ep]
        for offset in (0, int(ep["length"]) - 1):
            item = ds[int(ep["dataset_from_index"]) + offset]
            for c, cam in enumerate(CAMERAS):
                value = float(item[f"observation.images.{cam}"].mean()) * 255
                assert abs(value - pixel_value(source_first + offset, c)) < 1.5, (new_ep, offset, cam)


# --- labels: the pure split ------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(20))
def test_split_episode_properties(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 200))
    mask = rng.random(n) < rng.uniform(0.05, 0.6)
    mask[0] = False
    negative = int(rng.integers(1, 40))
    split = split_episode(mask, negative)
    runs = operator_runs(mask)
    assert ((split.phase == 2) == mask).all()
    assert split.segment_starts.tolist() == [0, *[a for a, _ in runs]]
    for k, (tk, (a, b)) in enumerate(zip(split.takeovers, runs, strict=True)):
        assert (tk.start, tk.last) == (a, b)
        assert a - negative <= tk.negative_first < a
        assert (split.phase[tk.negative_first:a] == 1).all()
        assert (split.takeover_of_frame[tk.negative_first:b + 1] == k).all()
        # tau_l is as long as asked unless the episode start or the previous correction stops it
        previous_end = runs[k - 1][1] if k else -1
        assert tk.negative_first == max(a - negative, previous_end + 1)
        assert split.segment_of(a - 1) == k and split.segment_of(a) == k + 1
    assert ((split.phase == 0) == (split.takeover_of_frame == -1)).all()


# --- bad input ---------------------------------------------------------------------------------------------

def copy_of(src: Path, tmp: Path) -> Path:
    dst = tmp / "src"
    shutil.copytree(src, dst)
    return dst


def error_of(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after lerobot's own progress output
    assert err.startswith("flowpro-ingest: error: "), err
    return err.removeprefix("flowpro-ingest: error: ")


def test_no_intervention_column_names_the_columns(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    feats = {k: {"dtype": "float32", "shape": (12,), "names": JOINTS} for k in ("observation.state", "action")}
    ds = LeRobotDataset.create("test/plain", FPS, feats, root=tmp_path / "plain", use_videos=False)
    for _ in range(3):
        ds.add_frame({"observation.state": np.zeros(12, np.float32), "action": np.zeros(12, np.float32),
                      "task": TASK})
    ds.save_episode()
    ds.finalize()
    code, _, out = run_cli(tmp_path, tmp_path / "plain")
    assert code == 2 and not out.exists()
    assert error_of(capsys) == (
        f"{tmp_path / 'plain' / 'meta' / 'info.json'}: no intervention column: expected one of intervention, "
        "complementary_info.is_intervention (lerobot's DAgger rollout and HIL-SERL write them); the frames have "
        "action, episode_index, frame_index, index, observation.state, task_index, timestamp")


def test_takeover_in_the_first_frame_of_every_episode(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = write_source(tmp_path / "src", SourceSpec("intervention", ((20, ((0, 4),)),)))
    code, report, out = run_cli(tmp_path, src)
    assert code == 2 and not out.exists() and not report["dataset_written"]
    assert report["rejected"] == ["source episode 0: the operator drives from its first frame (frames 0-4 of 20), "
                                  "so no policy frames precede the takeover"]
    assert not list(tmp_path.glob(".ds.flowpro-staging*"))


def test_not_lerobot_v30(dagger: tuple[Path, Path, Any, Any], tmp_path: Path,
                         capsys: pytest.CaptureFixture[str]) -> None:
    src = copy_of(dagger[0], tmp_path)
    info_path = src / "meta" / "info.json"
    info_path.write_text(json.dumps(json.loads(info_path.read_text()) | {"codebase_version": "v2.1"}))
    code, _, out = run_cli(tmp_path, src)
    assert code == 2 and not out.exists()
    assert error_of(capsys) == (
        f"{info_path}: codebase_version is 'v2.1', expected 'v3.0' (lerobot 0.4-0.6). Convert it with lerobot's "
        "converter first, into a copy if you want to keep the original: python -m "
        f"lerobot.scripts.convert_dataset_v21_to_v30 --repo-id=<repo_id> --root={src} --push-to-hub=false "
        "(for v2.1; older versions convert to v2.1 with an older lerobot first)")


def test_missing_video_file(dagger: tuple[Path, Path, Any, Any], tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    src = copy_of(dagger[0], tmp_path)
    missing = src / "videos" / "observation.images.wrist" / "chunk-000" / "file-000.mp4"
    missing.unlink()
    code, _, out = run_cli(tmp_path, src)
    assert code == 2 and not out.exists()
    assert error_of(capsys) == (
        f"{src} is incomplete: 1 file(s) that meta/episodes references are missing: {missing} (episodes 0-2). "
        "Restore them (e.g. download the dataset again) before importing")


def test_existing_output_overlap_and_usage(dagger: tuple[Path, Path, Any, Any], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    src, out, _, _ = dagger
    assert ingest_main(["--from-lerobot", str(src), "--out", str(out), "-q"]) == 2
    assert error_of(capsys) == f"output {out} exists; pass --overwrite to replace it"
    assert ingest_main(["--from-lerobot", str(src), "--out", str(src / "inner"), "-q"]) == 2
    assert "overlaps the source dataset" in error_of(capsys)
    assert ingest_main(["--from-lerobot", str(src), "--out", str(src.parent), "--overwrite", "-q"]) == 2
    assert "overlaps the source dataset" in error_of(capsys) and (src / "meta" / "info.json").exists()
    assert ingest_main(["--from-lerobot", str(src), "--out", str(tmp_path / "x"), "--negative-seconds", "0"]) == 2
    assert error_of(capsys) == "--negative-seconds must be a positive number of seconds, got 0.0"
    for argv in (["a.mcap", "--from-lerobot", str(src)], ["--from-lerobot", str(src), "--codec", "h264"],
                 ["a.mcap", "--negative-seconds", "2"], []):
        with pytest.raises(SystemExit) as exc:
            ingest_main([*argv, "--out", str(tmp_path / "x")])
        assert exc.value.code == 2
    assert not (tmp_path / "x").exists()


def test_overwrite_replaces_only_a_flowpro_dataset(dagger: tuple[Path, Path, Any, Any], tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "keep.txt").write_text("mine")
    assert ingest_main(["--from-lerobot", str(dagger[0]), "--out", str(notes), "--overwrite", "-q"]) == 2
    assert f"refusing to overwrite {notes}: it is a directory, not a flowpro dataset" in error_of(capsys)
    assert sorted(p.name for p in notes.iterdir()) == ["keep.txt"]


def test_an_import_fails_fast_while_another_run_writes_the_dataset(dagger: tuple[Path, Path, Any, Any],
                                                                   tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    with staging_lock(out, staging_dir(out)):  # what a running flowpro-ingest into the same --out holds
        assert ingest_main(["--from-lerobot", str(dagger[0]), "--out", str(out), "-q"]) == 2
        assert f"another flowpro-ingest is writing {out} (pid {os.getpid()})" in error_of(capsys)
    assert not staging_dir(out).exists() and not out.exists()
    assert run_cli(tmp_path, dagger[0])[0] == 0  # the lock is gone with its holder


def test_overwrite_replaces_the_import_whole(dagger: tuple[Path, Path, Any, Any], tmp_path: Path) -> None:
    src = dagger[0]
    code, _, out = run_cli(tmp_path, src)
    assert code == 0
    code, report, out = run_cli(tmp_path, src, "--overwrite", "--negative-seconds", "0.2")
    assert code == 0 and report["negative_frames"] == 6
    check_labels_src = out.parent / "src"
    check_labels_src.symlink_to(src)  # check_labels reads the source beside the output
    check_labels(out, DAGGER, negative_frames=6)


def test_the_recipe_sets_the_negative_seconds(dagger: tuple[Path, Path, Any, Any], tmp_path: Path) -> None:
    src = dagger[0]
    recipe = tmp_path / "half.toml"
    recipe.write_text('name = "half"\n[dataset]\nfps = 30\ntakeover_negative_s = 0.5\n')
    code, report, _ = run_cli(tmp_path, src, "--recipe", str(recipe))
    assert code == 0 and report["negative_seconds"] == 0.5
    code, report, _ = run_cli(tmp_path, src, "--recipe", str(recipe), "--negative-seconds", "2", out="ds2")
    assert code == 0 and report["negative_seconds"] == 2.0  # the flag wins over the recipe
