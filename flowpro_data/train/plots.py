"""PNG plots of a training run: the implicit rewards r_w and r_l over training, and the loss.

The paper explains plain DPO's collapse by the drift of r_w far below zero ("likelihood
underdetermination"); the proximal term of RPRO holds both rewards near zero. These plots show it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def read_metrics(path: Path) -> list[dict[str, float]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _smooth(y: np.ndarray, n: int = 25) -> np.ndarray:
    if len(y) < n:
        return y
    kernel = np.ones(n) / n
    return np.convolve(y, kernel, mode="valid")


def plot_rewards(metrics_path: Path, png: Path) -> Path | None:
    """Loss per round, and r_w / r_l of the preference tuples against the global step; None without metrics."""
    records = read_metrics(metrics_path)
    if not records:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_loss, ax_r) = plt.subplots(1, 2, figsize=(11, 4))
    offset = 0
    for rnd in sorted({int(r["round"]) for r in records}):
        rows = [r for r in records if int(r["round"]) == rnd]
        steps = offset + np.array([r["step"] for r in rows])
        ax_loss.plot(steps[: len(_smooth(np.array([r["loss"] for r in rows])))],
                     _smooth(np.array([r["loss"] for r in rows])), label=f"round {rnd} ({rows[0]['method']})")
        with_r = [r for r in rows if "r_w" in r]
        if with_r:
            s = offset + np.array([r["step"] for r in with_r])
            for key, style in (("r_w", "-"), ("r_l", "--")):
                y = _smooth(np.array([r[key] for r in with_r]))
                ax_r.plot(s[: len(y)], y, style, label=f"{key} round {rnd}")
        offset = int(steps.max()) + 1
    ax_loss.set(xlabel="step (all rounds)", ylabel="training loss", yscale="log", title="loss")
    ax_r.axhline(0.0, color="k", lw=0.5)
    ax_r.set(xlabel="step (all rounds)", ylabel="implicit reward", title="r_w (chosen) and r_l (rejected)")
    for ax in (ax_loss, ax_r):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return png
