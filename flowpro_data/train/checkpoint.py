"""Checkpoints: weights in safetensors plus a JSON config, never pickle.

A checkpoint directory holds ``model.safetensors`` (the policy's state dict, normalisation buffers
included) and ``config.json`` (the PolicyConfig, and whatever training metadata the caller adds). It is
written to a temporary sibling and renamed, so a crash never leaves a half-written checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

from safetensors.torch import load_file, save_file

from flowpro_data.errors import DatasetError
from flowpro_data.train.policy import FlowPolicy, PolicyConfig

WEIGHTS = "model.safetensors"
CONFIG = "config.json"


def save_checkpoint(policy: FlowPolicy, path: Path, extra: dict[str, Any] | None = None) -> Path:
    """Write ``path/`` atomically; ``extra`` (JSON-able) is stored under "training" in config.json."""
    tmp = path.with_name(f".{path.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({k: v.detach().contiguous() for k, v in policy.state_dict().items()}, str(tmp / WEIGHTS))
    (tmp / CONFIG).write_text(json.dumps({"policy": asdict(policy.cfg), "training": extra or {}}, indent=1))
    old = path.with_name(f".{path.name}.old")
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)
    return path


def load_checkpoint(path: Path) -> tuple[FlowPolicy, dict[str, Any]]:
    """The policy stored in ``path/`` and its training metadata."""
    if not (path / WEIGHTS).exists() or not (path / CONFIG).exists():
        raise DatasetError(f"{path} is not a flowpro checkpoint: it needs {WEIGHTS} and {CONFIG}")
    meta = json.loads((path / CONFIG).read_text())
    policy = FlowPolicy(PolicyConfig(**meta["policy"]))
    policy.load_state_dict(load_file(str(path / WEIGHTS)))
    return policy, meta.get("training", {})
