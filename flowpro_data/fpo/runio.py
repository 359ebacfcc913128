"""What a flowpro-fpo run writes: metrics.jsonl, checkpoints, and the return-vs-steps plot.

    OUT/config.json           every setting of the run
    OUT/metrics.jsonl         one JSON object per line: {"kind": "train", ...} per iteration,
                              {"kind": "eval", ...} per evaluation
    OUT/checkpoints/step-NNNNNNNNN/   policy/ (flowpro checkpoint for FPO; a Gaussian actor for PPO),
                              critic.safetensors, state.json (step, iteration, settings, last metrics)
    OUT/final/                the same layout, after the last iteration
    OUT/returns.png           training-episode return (and evaluation return) against environment steps

Checkpoint directories are written to a temporary sibling and renamed, like flowpro-train's.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

from safetensors.torch import save_file

from flowpro_data.fpo.harness import Agent
from flowpro_data.fpo.networks import Critic


class MetricsWriter:
    """Appends JSON lines and flushes each one (a killed run keeps what it had logged)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._f = open(path, "a")  # noqa: SIM115 (kept open for the whole run)

    def write(self, record: dict[str, Any]) -> None:
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in record.items()}
        self._f.write(json.dumps(clean) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def read_metrics(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def save_run_checkpoint(path: Path, agent: Agent, critic: Critic, state: dict[str, Any]) -> Path:
    """Write ``path/`` (policy/, critic.safetensors, state.json) atomically."""
    tmp = path.with_name(f".{path.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    agent.save_policy(tmp / "policy", extra={"source": "flowpro-fpo", **state})
    save_file({k: v.detach().contiguous() for k, v in critic.state_dict().items()}, str(tmp / "critic.safetensors"))
    (tmp / "state.json").write_text(json.dumps(state, indent=1, default=str))
    old = path.with_name(f".{path.name}.old")
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)
    return path


def plot_returns(records: list[dict[str, Any]], path: Path, title: str) -> Path:
    """PNG of return against environment steps from metrics records (Agg backend, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [(r["env_steps"], r["return_mean"]) for r in records
             if r.get("kind") == "train" and r.get("return_mean") is not None]
    evals = [(r["env_steps"], r["eval_return"]) for r in records if r.get("kind") == "eval"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    if train:
        ax.plot(*zip(*train, strict=True), label="training episodes (mean return)", lw=1.2)
    if evals:
        ax.plot(*zip(*evals, strict=True), "o-", label="evaluation", lw=1.2, ms=4)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if train or evals:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path
