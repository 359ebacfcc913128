"""The ingest as a whole: logs -> parts (in parallel processes) -> one dataset, swapped in atomically.

Crash safety: everything is built under a hidden sibling ``.<out>.flowpro-staging/``. Finished parts
survive a kill and are reused by the next run (keyed by the log's content hash and the settings);
the dataset is assembled in the staging directory and renamed into place only when complete, so a
reader never sees a half-written dataset. Inputs are only ever opened for reading.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from flowpro_data import __version__
from flowpro_data.console import get_logger, progress
from flowpro_data.errors import DatasetError, UsageError
from flowpro_data.ingest.part import IngestOptions, build_part_safely, load_part
from flowpro_data.ingest.source import LogSource, discover_logs
from flowpro_data.keys import FLOWPRO_META_PATH, INFO_PATH
from flowpro_data.recipe import H264_VIDEO, VIDEO_CODECS, Recipe, VideoSettings, inferred_recipe, load_recipe

log = get_logger("ingest")

CODECS = VIDEO_CODECS


@dataclass(frozen=True)
class IngestConfig:
    """Arguments of flowpro-ingest (see ``flowpro-ingest --help``)."""

    inputs: tuple[str, ...]
    out: Path
    recipe: str | Path | Recipe | None = None
    task: str | None = None
    workers: int = 1
    append: bool = False
    overwrite: bool = False
    force: bool = False
    codec: str | None = None
    report: Path | None = None
    repo_id: str | None = None

    def __post_init__(self) -> None:
        if not self.inputs:
            raise UsageError("no input logs given")
        if self.append and self.overwrite:
            raise UsageError("--append and --overwrite exclude each other")
        if self.workers < 1:
            raise UsageError(f"--workers must be >= 1, got {self.workers}")
        if self.codec is not None and self.codec not in CODECS:
            raise UsageError(f"unknown --codec {self.codec!r}; valid: {', '.join(CODECS)}")


@dataclass
class LogReport:
    """What happened to one log."""

    log: str
    status: str  # ok | partial | rejected | skipped
    sha256: str = ""
    episodes: int = 0
    frames: int = 0
    interventions: int = 0
    resumed: bool = False
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    counts: dict[str, Any] = field(default_factory=dict)


@dataclass
class IngestReport:
    """The JSON ingest report: per log, plus the dataset's totals after the run."""

    dataset: str
    logs: list[LogReport]
    dataset_written: bool = False
    total_episodes: int = 0
    total_frames: int = 0
    flowpro_data_version: str = __version__

    @property
    def exit_code(self) -> int:
        """0 every log ingested (or already there); 1 some rejected or partly recovered; 2 nothing ingested."""
        statuses = [r.status for r in self.logs]
        ingested = any(s in ("ok", "partial") for s in statuses)
        if not ingested:
            return 0 if statuses and all(s == "skipped" for s in statuses) else 2
        return 0 if all(s in ("ok", "skipped") for s in statuses) else 1

    def to_json(self) -> str:
        return json.dumps(asdict(self) | {"exit_code": self.exit_code}, indent=1)

    def summary(self) -> str:
        by: dict[str, int] = {}
        for r in self.logs:
            by[r.status] = by.get(r.status, 0) + 1
        lines = [f"flowpro-ingest: {len(self.logs)} log(s): " + ", ".join(f"{n} {s}" for s, n in sorted(by.items()))]
        for r in self.logs:
            lines.append(f"  [{r.status:8s}] {r.log}: {r.episodes} episodes, {r.frames} frames, "
                         f"{r.interventions} interventions" + (" (resumed)" if r.resumed else ""))
            for e in r.errors:
                lines.append(f"      error: {e}")
            for w in r.warnings[:5]:
                lines.append(f"      warning: {w}")
            if len(r.warnings) > 5:
                lines.append(f"      ... {len(r.warnings) - 5} more warning(s) in the JSON report")
        if self.dataset_written:
            lines.append(f"dataset: {self.dataset} ({self.total_episodes} episodes, {self.total_frames} frames)")
        else:
            lines.append(f"dataset: {self.dataset} was not changed")
        return "\n".join(lines)


def staging_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.flowpro-staging"


def recover_swap(out: Path, stage: Path) -> None:
    """Finish or undo a swap that a kill interrupted between its two renames (ingest and --from-lerobot)."""
    old = stage / "old"
    if out.exists() or not old.exists():
        return
    if (stage / "READY").exists() and (stage / "dataset").exists():
        os.replace(stage / "dataset", out)
    else:
        os.replace(old, out)
    log.warning("recovered %s from an interrupted run", out)


def _fingerprint(recipe: Recipe, video: VideoSettings, task: str | None) -> str:
    blob = json.dumps([repr(recipe), repr(video), task, __version__], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_ingest(cfg: IngestConfig) -> IngestReport:
    """Ingest ``cfg.inputs`` into ``cfg.out``; raises only FlowproError (usage, output conflicts)."""
    out = cfg.out
    stage = staging_dir(out)
    recover_swap(out, stage)
    if out.exists() and not (cfg.append or cfg.overwrite):
        raise DatasetError(f"output {out} exists; pass --append to add to it or --overwrite to replace it")
    append = cfg.append and out.exists()
    if isinstance(cfg.recipe, Recipe):
        recipe = cfg.recipe
    else:
        recipe = load_recipe(cfg.recipe) if cfg.recipe else inferred_recipe()
    video = recipe.video
    if cfg.codec == "h264":
        video = H264_VIDEO
    elif cfg.codec == "libsvtav1":
        video = replace(VideoSettings(), crf=video.crf if video.codec == "libsvtav1" else 30)
    if append:
        info = json.loads((out / INFO_PATH).read_text()) if (out / INFO_PATH).exists() else {}
        if info and int(info.get("fps", recipe.fps)) != recipe.fps:
            raise DatasetError(f"{out} has {info['fps']} fps but the recipe {recipe.name} resamples to "
                               f"{recipe.fps} fps; append with the recipe the dataset was built with")
    opts = IngestOptions(recipe=recipe, video=video, task=cfg.task)
    sources = discover_logs(list(cfg.inputs))
    stage.mkdir(parents=True, exist_ok=True)
    fingerprint = _fingerprint(recipe, video, cfg.task)
    fp_path = stage / "settings.txt"
    if not fp_path.exists() or fp_path.read_text() != fingerprint:
        shutil.rmtree(stage / "parts", ignore_errors=True)
        fp_path.write_text(fingerprint)

    reports: list[LogReport] = []
    known: set[str] = set()
    if append and not cfg.force:
        meta_path = out / FLOWPRO_META_PATH
        if meta_path.exists():
            known = {s["sha256"] for s in json.loads(meta_path.read_text())["sources"]}
    todo: list[tuple[int, LogSource, str, Path]] = []
    seen: dict[str, str] = {}
    for source in progress(sources, desc="hashing logs", unit="log"):
        sha = source.sha256()
        rep = LogReport(source.name, "pending", sha256=sha)
        reports.append(rep)
        if sha in known:
            rep.status = "skipped"
            rep.warnings.append(f"already in {out} (same content hash {sha[:12]}); pass --force to ingest again")
            continue
        if sha in seen and not cfg.force:
            rep.status = "skipped"
            rep.warnings.append(f"same content as {seen[sha]} given earlier in this run; skipped")
            continue
        repeat = sum(1 for _, _, other, _ in todo if other == sha)
        seen[sha] = source.name
        name = sha[:16] + (f"-{repeat}" if repeat else "")
        todo.append((len(reports) - 1, source, sha, stage / "parts" / name))

    results: dict[int, tuple[str, Any]] = {}
    pending = []
    for i, source, sha, part_dir in todo:
        loaded = load_part(part_dir)
        if loaded is not None:
            results[i] = ("ok", loaded[0])
            reports[i].resumed = True
        else:
            shutil.rmtree(part_dir, ignore_errors=True)
            pending.append((i, source, sha, part_dir))
    if cfg.workers > 1 and len(pending) > 1:
        with ProcessPoolExecutor(max_workers=min(cfg.workers, len(pending)), mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(build_part_safely, s, sha, d, opts): i for i, s, sha, d in pending}
            for fut in progress(futures, desc="ingesting logs", total=len(futures), unit="log"):
                results[futures[fut]] = fut.result()
    else:
        for i, source, sha, part_dir in progress(pending, desc="ingesting logs", unit="log"):
            log.info("ingesting %s", source.name)
            results[i] = build_part_safely(source, sha, part_dir, opts)

    report = IngestReport(dataset=str(out), logs=reports)
    ok_parts = []
    for i, _source, _sha, part_dir in todo:
        status, value = results[i]
        rep = reports[i]
        if status == "rejected":
            rep.status, rep.errors = "rejected", [value]
            continue
        rep.status = value["status"]
        rep.warnings += value["warnings"]
        rep.errors += value["errors"]
        rep.counts = value["counts"]
        rep.seconds = value["seconds"]
        ok_parts.append((i, part_dir, value))

    if ok_parts:
        _assemble(out, stage, ok_parts, reports, report, recipe, video, append, cfg)
    shutil.rmtree(stage, ignore_errors=True)  # every part is accounted for: nothing left to resume
    if cfg.report is not None:
        cfg.report.parent.mkdir(parents=True, exist_ok=True)
        cfg.report.write_text(report.to_json())
    return report


def _assemble(out: Path, stage: Path, ok_parts: list[tuple[int, Path, dict[str, Any]]], reports: list[LogReport],
              report: IngestReport, recipe: Recipe, video: VideoSettings, append: bool, cfg: IngestConfig) -> None:
    # lerobot (and torch) load here, not at import: spawned workers re-import the CLI module
    from flowpro_data.ingest.dataset_writer import DatasetAssembler, prepare_append_copy

    build = stage / "dataset"
    shutil.rmtree(build, ignore_errors=True)
    (stage / "READY").unlink(missing_ok=True)
    if append:
        prepare_append_copy(out, build)
    logging.getLogger("lerobot").setLevel(logging.WARNING)
    assembler = DatasetAssembler(build, repo_id=cfg.repo_id or f"flowpro/{out.name}", recipe=recipe, video=video,
                                 append=append, first_record=ok_parts[0][2])
    added_any = False
    for i, part_dir, _ in progress(ok_parts, desc="assembling dataset", unit="log"):
        loaded = load_part(part_dir)
        assert loaded is not None
        record, arrays = loaded
        rep = reports[i]
        why = assembler.mismatch(record)
        if why is not None:
            rep.status, rep.errors = "rejected", [f"log does not fit the dataset's features: {why}"]
            continue
        added = assembler.add_part(record, arrays, part_dir)
        rep.episodes, rep.frames, rep.interventions = added["episodes"], added["frames"], added["interventions"]
        added_any = True
    if not added_any:
        shutil.rmtree(build, ignore_errors=True)
        return
    assembler.finish()
    report.total_episodes = assembler.meta.total_episodes
    report.total_frames = assembler.meta.total_frames
    (stage / "READY").write_text("ok")
    if out.exists():
        os.replace(out, stage / "old")
    os.replace(build, out)
    report.dataset_written = True
