"""Checkpoints: weights in safetensors plus a JSON config, never pickle.

A checkpoint directory holds ``model.safetensors`` (the policy's state dict, normalisation buffers
included) and ``config.json`` (the PolicyConfig, and whatever training metadata the caller adds). It is
written to a temporary sibling and renamed, so a crash never leaves a half-written checkpoint.

A training-state directory (``save_train_state``) adds what an exact resume needs: the optimiser's
moments and the torch RNG state (safetensors), the step, the sampler position and the metric history (JSON).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from flowpro_data.errors import DatasetError
from flowpro_data.train.policy import FlowPolicy, PolicyConfig

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
TRAIN_STATE_WEIGHTS = "train_state.safetensors"
TRAIN_STATE_JSON = "train_state.json"


def save_checkpoint(policy: FlowPolicy, path: Path, extra: dict[str, Any] | None = None) -> Path:
    """Write ``path/`` atomically; ``extra`` (JSON-able) is stored under "training" in config.json."""
    tmp = path.with_name(f".{path.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({k: v.detach().contiguous() for k, v in policy.state_dict().items()}, str(tmp / WEIGHTS))
    (tmp / CONFIG).write_text(json.dumps({"policy": asdict(policy.cfg), "training": extra or {}}, indent=1))
    _replace_dir(tmp, path)
    return path


def _replace_dir(tmp: Path, path: Path) -> None:
    old = path.with_name(f".{path.name}.old")
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)


def save_train_state(path: Path, policy: FlowPolicy, optimizer: torch.optim.Optimizer, extra: dict[str, Any]) -> None:
    """Everything an exact resume needs, atomically: weights, optimiser moments, RNG state (safetensors) and
    the step, sampler position and history (``extra``, JSON)."""
    tensors = {f"model.{k}": v.detach().contiguous() for k, v in policy.state_dict().items()}
    opt = optimizer.state_dict()
    for idx, state in opt["state"].items():
        for name, value in state.items():
            tensors[f"optim.{idx}.{name}"] = torch.as_tensor(value).contiguous()
    tensors["rng.torch"] = torch.get_rng_state()
    tmp = path.with_name(f".{path.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file(tensors, str(tmp / TRAIN_STATE_WEIGHTS))
    (tmp / TRAIN_STATE_JSON).write_text(json.dumps({"param_groups": opt["param_groups"], **extra}))
    _replace_dir(tmp, path)


def load_train_state(path: Path, policy: FlowPolicy, optimizer: torch.optim.Optimizer) -> dict[str, Any] | None:
    """Restore what ``save_train_state`` wrote into ``policy`` and ``optimizer``; returns ``extra`` (None when
    ``path`` holds no state)."""
    if not (path / TRAIN_STATE_WEIGHTS).exists() or not (path / TRAIN_STATE_JSON).exists():
        return None
    tensors = load_file(str(path / TRAIN_STATE_WEIGHTS))
    meta = json.loads((path / TRAIN_STATE_JSON).read_text())
    policy.load_state_dict({k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta.pop("param_groups")})
    torch.set_rng_state(tensors["rng.torch"])
    return meta


def load_checkpoint(path: Path) -> tuple[FlowPolicy, dict[str, Any]]:
    """The policy stored in ``path/`` and its training metadata."""
    if not (path / WEIGHTS).exists() or not (path / CONFIG).exists():
        raise DatasetError(f"{path} is not a flowpro checkpoint: it needs {WEIGHTS} and {CONFIG}")
    meta = json.loads((path / CONFIG).read_text())
    policy = FlowPolicy(PolicyConfig(**meta["policy"]))
    policy.load_state_dict(load_file(str(path / WEIGHTS)))
    return policy, meta.get("training", {})
