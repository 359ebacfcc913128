"""The dataset writer as it was before lerobot_meta.py: every metadata file and stat through lerobot's own code.

Tests only. The ingest writes its metadata without lerobot (flowpro_data/ingest/lerobot_meta.py and
flowpro_data/stats.py); this subclass puts lerobot 0.7.1's LeRobotDatasetMetadata, compute_episode_stats,
get_feature_stats, the ``datasets`` schema and VideoEncoderConfig back in their places, so that a test can
write the same log both ways and compare the files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from lerobot.configs.video import VideoEncoderConfig
from lerobot.datasets.compute_stats import compute_episode_stats, get_feature_stats
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.feature_utils import get_hf_features_from_features
from lerobot.datasets.io_utils import write_info

from flowpro_data.ingest.dataset_writer import DatasetAssembler
from flowpro_data.ingest.record import PartRecord
from flowpro_data.recipe import VideoSettings


def lerobot_image_stats(samples_chw: np.ndarray) -> dict[str, np.ndarray]:
    """What the writer stored for sampled frames: lerobot's get_feature_stats per channel, in [0, 1]."""
    stats = get_feature_stats(samples_chw, axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in stats.items()}


def lerobot_encoder(video: VideoSettings) -> VideoEncoderConfig:
    """lerobot's record of the codec settings, as the writer built it."""
    return VideoEncoderConfig(vcodec=video.codec, pix_fmt=video.pix_fmt, g=video.gop, crf=video.crf,
                              preset=video.preset)


class LerobotReferenceAssembler(DatasetAssembler):
    """DatasetAssembler with lerobot's metadata writer and stats."""

    def open_metadata(self, root: Path, repo_id: str, features: dict[str, dict[str, Any]], append: bool
                      ) -> Any:
        if append:
            return LeRobotDatasetMetadata(repo_id, root=root)
        return LeRobotDatasetMetadata.create(repo_id=repo_id, fps=self.recipe.fps, features=features,
                                             robot_type=self.recipe.robot_type, root=root, use_videos=True)

    def frame_schema(self) -> pa.Schema:
        return get_hf_features_from_features(self.features).arrow_schema

    def episode_stats(self, columns: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        return compute_episode_stats(columns, {k: self.features[k] for k in columns})

    def image_stats(self, record: PartRecord, part_dir: Path) -> dict[tuple[int, str], dict[str, np.ndarray]]:
        return {(p, cam.name): lerobot_image_stats(np.load(part_dir / cam.stats_samples[p]))
                for p in range(len(record.episodes)) for cam in record.cameras}

    def finish_metadata(self) -> None:
        meta = self.meta
        meta.finalize()
        if self.new_episodes and meta.video_keys:
            cfg = lerobot_encoder(self.video)
            for key in meta.video_keys:
                if not meta.features[key].get("info"):
                    meta.update_video_info(key, video_encoder=cfg)
            write_info(meta.info, self.root)
