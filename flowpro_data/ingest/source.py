"""Find the logs to ingest: MCAP files, directories of them, and ROS 2 bag directories."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import yaml

from flowpro_data.errors import UsageError, clip


@dataclass(frozen=True)
class LogSource:
    """One recording session: a single .mcap file, or the ordered files of one ROS 2 bag directory."""

    name: str
    files: tuple[Path, ...]
    warnings: tuple[str, ...] = ()
    """Problems found while discovering the source (e.g. bag files listed outside the bag), for the report."""

    def sha256(self) -> str:
        """Content hash over all files in order (the identity used to skip re-ingesting a log)."""
        digest = hashlib.sha256()
        for path in self.files:
            with open(path, "rb") as f:
                while block := f.read(1 << 22):
                    digest.update(block)
        return digest.hexdigest()


def _inside(path: Path, root: Path) -> bool:
    """True when ``path`` (symbolic links followed) lies inside the directory ``root``."""
    try:
        return path.resolve().is_relative_to(root.resolve())
    except (OSError, RuntimeError):  # a symlink loop
        return False


def _bag_files(bag_dir: Path) -> tuple[tuple[Path, ...], tuple[str, ...]]:
    """The MCAP files of a ROS 2 bag directory, in the order metadata.yaml lists them, and warnings.

    metadata.yaml is input too: a listed path (or a symbolic link) that leads outside the bag directory
    (``../other.mcap``, ``/etc/...``) is not read, and is named in a warning.
    """
    meta_path = bag_dir / "metadata.yaml"
    try:
        meta = yaml.safe_load(meta_path.read_text()) or {}
        listed = meta.get("rosbag2_bagfile_information", {}).get("relative_file_paths") or []
    except (OSError, yaml.YAMLError, AttributeError):
        listed = []
    if not isinstance(listed, list):
        listed = []
    outside = []
    files = []
    for entry in listed:
        candidate = bag_dir / str(entry)
        if not _inside(candidate, bag_dir):
            outside.append(str(entry))
        elif candidate.suffix == ".mcap" and candidate.is_file():
            files.append(candidate)
    if not files:
        for candidate in sorted(bag_dir.glob("*.mcap")):
            if _inside(candidate, bag_dir):
                files.append(candidate)
            else:
                outside.append(candidate.name)
    warnings = (f"ROS 2 bag {bag_dir}: metadata.yaml or a link names {clip(', '.join(outside))}, outside the bag "
                "directory; not read",) if outside else ()
    return tuple(files), warnings


def discover_logs(inputs: list[str | Path]) -> list[LogSource]:
    """Expand CLI inputs into log sources, in a stable order; a missing path is a UsageError."""
    sources: list[LogSource] = []
    for raw in inputs:
        path = Path(raw)
        if not path.exists():
            raise UsageError(f"input {path} does not exist")
        if path.is_file():
            sources.append(LogSource(str(path), (path,)))
        elif (path / "metadata.yaml").exists():
            files, warnings = _bag_files(path)
            if not files:
                raise UsageError(f"ROS 2 bag directory {path} holds no .mcap files"
                                 + (f" ({warnings[0]})" if warnings else ""))
            sources.append(LogSource(str(path), files, warnings))
        else:
            bags = sorted(p.parent for p in path.rglob("metadata.yaml"))
            for bag in bags:
                files, warnings = _bag_files(bag)
                sources.append(LogSource(str(bag), files, warnings))
            in_bags = {f for s in sources for f in s.files}
            loose = sorted(p for p in path.rglob("*.mcap") if p not in in_bags)
            sources.extend(LogSource(str(p), (p,)) for p in loose)
            if not bags and not loose:
                raise UsageError(f"directory {path} holds no .mcap files or ROS 2 bags")
    return sources
