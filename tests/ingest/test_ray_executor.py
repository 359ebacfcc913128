"""flowpro-ingest --executor ray: the parts built as Ray tasks on a real local cluster of two nodes (two raylets,
one CPU each, their own object stores) give the very dataset a single-process ingest gives; a driver killed
midway resumes from the parts it had written; a failing log or a dying task is reported rejected.

Ray is a test dependency (the ``distributed`` extra, which ``make test`` installs): without it this module
fails at import, it is never skipped.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import av
import pyarrow.parquet as pq
import pytest
import ray
from factories import LogSpec, write_log
from ray.cluster_utils import Cluster

from flowpro_data.console import LOGGER_NAME
from flowpro_data.dataset import content_digests
from flowpro_data.errors import UsageError
from flowpro_data.ingest.cli import main as ingest_main
from flowpro_data.ingest.distributed import RayRunner, collect_part
from flowpro_data.ingest.run import IngestConfig, staging_dir
from flowpro_data.ingest.source import LogSource

OBJECT_STORE_BYTES = 80 * 1024**2
"""Per node; Ray's floor is 75 MiB. The parts of these logs are a few hundred kB."""
GOOD_LOGS = 3


@pytest.fixture(scope="module")
def cluster() -> Iterator[Cluster]:
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "object_store_memory": OBJECT_STORE_BYTES,
                                                      "include_dashboard": False})
    c.add_node(num_cpus=1, object_store_memory=OBJECT_STORE_BYTES)
    c.wait_for_nodes()
    yield c
    c.shutdown()


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("logs")
    for i in range(GOOD_LOGS):
        write_log(d / f"{i}.mcap", LogSpec(episodes=2, cameras=("top", "wrist"), size=(64, 96),
                                           encoding="json" if i % 2 else "cdr"), seed=i)
    (d / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)  # magic, then no records
    return d


@pytest.fixture(scope="module")
def reference(logs: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """The same logs ingested in this process, one after the other (the default executor)."""
    out = tmp_path_factory.mktemp("single") / "ds"
    report = out.parent / "report.json"
    assert ingest_main([str(logs), "--out", str(out), "--report", str(report), "-q"]) == 1
    return out, json.loads(report.read_text())


def per_log(report: dict) -> list[tuple]:
    return [(r["log"], r["status"], r["sha256"], r["episodes"], r["frames"], r["interventions"], r["errors"])
            for r in report["logs"]]


def test_on_a_laptop_ray_starts_a_local_instance_and_gives_the_same_dataset(
        logs: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No --ray-address and no $RAY_ADDRESS: a new Ray instance on this machine, gone after the ingest (this
    test runs before the module's cluster starts)."""
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("RAY_DEFAULT_OBJECT_STORE_MEMORY_PROPORTION", "0.01")  # a small store for a tiny part
    log = str(logs / "0.mcap")
    assert ingest_main([log, "--out", str(tmp_path / "ray"), "--executor", "ray", "-q"]) == 0
    assert not ray.is_initialized()
    assert ingest_main([log, "--out", str(tmp_path / "single"), "-q"]) == 0
    assert content_digests(tmp_path / "ray") == content_digests(tmp_path / "single")


def test_a_killed_ray_ingest_resumes_and_equals_a_single_process_ingest(
        cluster: Cluster, logs: Path, reference: tuple[Path, dict], tmp_path: Path,
        caplog: pytest.LogCaptureFixture) -> None:
    ref, ref_report = reference
    out = tmp_path / "ds"
    ray_args = [str(logs), "--out", str(out), "--executor", "ray", "--ray-address", cluster.address]
    # 1. a driver on the cluster, killed once a part is in staging
    stderr = tmp_path / "driver.err"
    with stderr.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "flowpro_data.ingest.cli", *ray_args], stdout=err,
                                stderr=err, env=os.environ | {"FLOWPRO_NO_PROGRESS": "1"})
        parts = staging_dir(out) / "parts"
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not list(parts.glob("*/part.json")):
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    written = len(list(parts.glob("*/part.json")))
    assert 1 <= written < GOOD_LOGS, f"{written} parts written: the driver was killed too late to test resume"
    assert not out.exists()
    assert f"ray: {GOOD_LOGS + 1} log(s) to build on 2 node(s) with 2 CPU(s)" in stderr.read_text()

    # 2. the same command again: it reuses those parts and builds the rest on the cluster
    report_path = tmp_path / "report.json"
    flowpro_log = logging.getLogger(LOGGER_NAME)
    flowpro_log.addHandler(caplog.handler)  # the CLI's logger does not propagate to pytest's
    try:
        assert ingest_main([*ray_args, "--report", str(report_path)]) == 1
    finally:
        flowpro_log.removeHandler(caplog.handler)
    report = json.loads(report_path.read_text())
    assert sum(r["resumed"] for r in report["logs"]) == written
    progress = [m for m in caplog.messages if re.match(rf"\[\d/{GOOD_LOGS + 1 - written}\] ", m)]
    assert len(progress) == GOOD_LOGS + 1 - written, caplog.messages  # one line per log built, saying where
    assert all(m.endswith((f"ok on {socket.gethostname()}", f"rejected on {socket.gethostname()}")) for m in progress)
    assert per_log(report) == per_log(ref_report)
    statuses = [r["status"] for r in report["logs"]]
    assert statuses.count("ok") == GOOD_LOGS and statuses.count("rejected") == 1
    (broken,) = [r for r in report["logs"] if r["status"] == "rejected"]
    assert broken["log"].endswith("broken.mcap") and "required topic(s) /joint_states, /action missing" in \
        broken["errors"][0]
    assert not staging_dir(out).exists()

    # 3. the dataset is the single-process one: the same data, metadata, stats, interventions and videos (byte
    # for byte: the same encoder build on the same machine)
    digests = content_digests(out)  # meta/flowpro.json among them: its sources, ingest times aside
    assert {"data/chunk-000/file-000.parquet", "meta/interventions.parquet", "meta/stats.json",
            "meta/episodes/chunk-000/file-000.parquet", "videos/observation.images.top/chunk-000/file-000.mp4",
            "meta/flowpro.json"} <= set(digests)
    assert digests == content_digests(ref)
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pandas()
    interventions = pq.read_table(out / "meta/interventions.parquet")
    assert len(episodes) == GOOD_LOGS * 4 and interventions.num_rows == GOOD_LOGS * 2
    for key in ("observation.images.top", "observation.images.wrist"):
        videos = sorted((out / "videos" / key).rglob("*.mp4"))
        assert len(videos) == GOOD_LOGS
        decoded = 0
        for path in videos:
            with av.open(str(path)) as container:
                decoded += sum(1 for _ in container.decode(video=0))
        assert decoded == int(episodes["length"].sum())


def test_a_dead_task_or_an_unreadable_log_is_rejected_and_the_rest_goes_on(cluster: Cluster, tmp_path: Path
                                                                            ) -> None:
    """A worker process that dies (here by os._exit) and a log that the nodes cannot see become rejected
    logs with Ray's or the node's reason, not a crashed ingest."""

    @ray.remote(max_retries=0)
    def die() -> None:
        os._exit(3)

    good = tmp_path / "good.mcap"
    write_log(good, LogSpec(cameras=()), seed=5)
    ray.init(address=cluster.address, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    try:
        result, host = collect_part(ray, die.remote(), "crash.mcap", tmp_path / "part")
        assert result[0] == "rejected" and host == ""
        assert result[1].startswith("file crash.mcap: the Ray task for this log failed (") and "Error" in result[1]
        assert not (tmp_path / "part").exists()
        with RayRunner.connected(None) as runner:  # uses this process's connection
            gone = LogSource(str(tmp_path / "gone.mcap"), (tmp_path / "gone.mcap",))
            hashed = runner.hashes([LogSource(str(good), (good,)), gone])
        assert hashed[0] == hashlib.sha256(good.read_bytes()).hexdigest()
        assert "not readable on the Ray node" in str(hashed[1]) and "same path (shared storage)" in str(hashed[1])
        assert ray.is_initialized()  # a connection the runner did not open stays open
    finally:
        ray.shutdown()


def test_without_ray_the_executor_is_refused_with_how_to_install_it(monkeypatch: pytest.MonkeyPatch,
                                                                    tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "a.mcap"
    write_log(log, LogSpec(cameras=()), seed=6)
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError, as where it is absent
    assert ingest_main([str(log), "--out", str(tmp_path / "ds"), "--executor", "ray"]) == 2
    err = capsys.readouterr().err
    assert "--executor ray needs Ray, which is not installed" in err
    assert "pip install 'flowpro-data[distributed]'" in err
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"executor": "ray", "workers": 2}, "--workers does not apply to --executor ray"),
    ({"ray_address": "auto"}, "--ray-address applies to --executor ray, not process"),
    ({"executor": "spark"}, "unknown --executor 'spark'; valid: process, ray"),
])
def test_options_that_do_not_fit_the_executor_are_refused(kwargs: dict, message: str, tmp_path: Path) -> None:
    with pytest.raises(UsageError, match=re.escape(message)):
        IngestConfig(inputs=("a.mcap",), out=tmp_path / "ds", **kwargs)


def test_a_head_address_where_nothing_listens_is_refused_at_once(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Ray itself would retry a wrong HOST:PORT forever."""
    with socket.socket() as s:  # a port that was free a moment ago, closed again: nothing listens on it
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = tmp_path / "a.mcap"
    write_log(log, LogSpec(cameras=()), seed=7)
    args = [str(log), "--out", str(tmp_path / "ds"), "--executor", "ray", "--ray-address", f"127.0.0.1:{port}"]
    assert ingest_main(args) == 2
    assert f"cannot reach the Ray head at 127.0.0.1:{port} (Connection refused); is `ray start --head` running" \
        in capsys.readouterr().err
    assert not ray.is_initialized() and not (tmp_path / "ds").exists()
