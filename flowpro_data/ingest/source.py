"""Find the logs to ingest: MCAP files, directories of them, and ROS 2 bag directories."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import yaml

from flowpro_data.errors import UsageError


@dataclass(frozen=True)
class LogSource:
    """One recording session: a single .mcap file, or the ordered files of one ROS 2 bag directory."""

    name: str
    files: tuple[Path, ...]

    def sha256(self) -> str:
        """Content hash over all files in order (the identity used to skip re-ingesting a log)."""
        digest = hashlib.sha256()
        for path in self.files:
            with open(path, "rb") as f:
                while block := f.read(1 << 22):
                    digest.update(block)
        return digest.hexdigest()


def _bag_files(bag_dir: Path) -> tuple[Path, ...]:
    """The MCAP files of a ROS 2 bag directory, in the order metadata.yaml lists them."""
    meta_path = bag_dir / "metadata.yaml"
    try:
        meta = yaml.safe_load(meta_path.read_text()) or {}
        listed = meta.get("rosbag2_bagfile_information", {}).get("relative_file_paths") or []
    except (OSError, yaml.YAMLError):
        listed = []
    files = [bag_dir / p for p in listed if (bag_dir / p).suffix == ".mcap" and (bag_dir / p).exists()]
    return tuple(files) if files else tuple(sorted(bag_dir.glob("*.mcap")))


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
            files = _bag_files(path)
            if not files:
                raise UsageError(f"ROS 2 bag directory {path} holds no .mcap files")
            sources.append(LogSource(str(path), files))
        else:
            bags = sorted(p.parent for p in path.rglob("metadata.yaml"))
            for bag in bags:
                sources.append(LogSource(str(bag), _bag_files(bag)))
            in_bags = {f for s in sources for f in s.files}
            loose = sorted(p for p in path.rglob("*.mcap") if p not in in_bags)
            sources.extend(LogSource(str(p), (p,)) for p in loose)
            if not bags and not loose:
                raise UsageError(f"directory {path} holds no .mcap files or ROS 2 bags")
    return sources
