"""Per-episode and dataset statistics with the semantics of lerobot 0.7.1, in numpy alone.

LeRobot v3.0 stores, for every numeric feature of every episode (meta/episodes/*.parquet, ``stats/...``)
and for the dataset (meta/stats.json): min, max, mean, std, count and the quantiles q01, q10, q50, q90,
q99. lerobot computes them in ``lerobot.datasets.compute_stats`` (``get_feature_stats``,
``compute_episode_stats``, ``aggregate_stats``), a module that cannot be imported without torch,
torchvision and the Hugging Face ``datasets`` library (4-13 s of CPU on a 2-core machine). The ingest
needs only the numbers, so this module computes the same ones:

- mean and std are float64 over the frames (std from the mean of squares, clipped at 0), min and max
  in float64;
- quantiles come from a 5000-bin histogram per dimension whose edges span [min - 1e-10, max + 1e-10],
  read by linear interpolation inside the bin where the cumulative count reaches ``q * count``;
- with fewer than 2 rows, lerobot falls back to plain numpy stats in the input dtype and sets every
  quantile to the mean; so does this module;
- aggregation over episodes weights means and variances by count (parallel variance formula), takes
  min/max of min/max, and keeps the lowest q01..q50 and the highest q90/q99 (an envelope, not a
  quantile).

The same numpy operations in the same order and memory layout give the same float64 bits (checked
against lerobot itself in tests/ingest/test_lerobot_meta.py). Image stats of uint8 frames take a
shortcut that gives the same bits: the count of each of the 256 values per channel (OpenCV's histogram of
each plane), whose weighted sums are exact integers in float64, replaces the per-channel sort of
``np.histogram``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Final

import numpy as np

QUANTILES: Final = (0.01, 0.10, 0.50, 0.90, 0.99)
"""The quantiles lerobot stores (its DEFAULT_QUANTILES)."""
QUANTILE_KEYS: Final = ("q01", "q10", "q50", "q90", "q99")
"""Their keys, in the order lerobot writes them (after min, max, mean, std, count)."""
HISTOGRAM_BINS: Final = 5000
"""Bins of the histogram the quantiles are read from."""
EDGE_PAD: Final = 1e-10
"""The histogram spans [min - EDGE_PAD, max + EDGE_PAD], so min and max fall inside it."""
_EXACT_SUM_LIMIT: Final = 2**53
"""Below this, integer sums are exact in float64 (the uint8 shortcut needs sum(v**2) under it)."""

Stats = dict[str, np.ndarray]


def feature_stats(values: np.ndarray) -> Stats:
    """Stats of one numeric episode column, shaped as lerobot stores them: (D,) for (frames, D) values,
    (1,) for a 1-D column; count is (1,) int64 (the number of frames)."""
    rows = values.reshape(-1, 1) if values.ndim == 1 else values
    if rows.shape[0] < 2:
        stats = _few_rows_stats(rows, values.shape[0])
    else:
        stats = _rows_stats(rows.astype(np.float64, copy=False))
        stats["count"] = np.array([values.shape[0]])
    if values.ndim == 1:
        return {k: v if k == "count" else v.reshape(1) for k, v in stats.items()}
    return stats


def image_stats(samples_chw: np.ndarray, scale: float = 255.0) -> Stats:
    """Per-channel stats of sampled (N, C, H, W) frames divided by ``scale`` (lerobot stores RGB in
    [0, 1]), shaped (C, 1, 1); count is N, the number of sampled frames (lerobot's episode stats then
    replace it by the episode's length, as the dataset writer does). uint8 frames take the exact
    value-count shortcut; other dtypes the general path."""
    n, channels, height, width = samples_chw.shape
    pixels = n * height * width
    if samples_chw.dtype == np.uint8 and pixels >= 2 and pixels * 255**2 < _EXACT_SUM_LIMIT:
        stats = _uint8_channel_stats(samples_chw)
    else:
        rows = samples_chw.transpose(0, 2, 3, 1).reshape(-1, channels)
        stats = _few_rows_stats(rows, n) if rows.shape[0] < 2 else _rows_stats(rows.astype(np.float64))
    out = {k: v.reshape(channels, 1, 1) / scale for k, v in stats.items() if k != "count"}
    return {"min": out["min"], "max": out["max"], "mean": out["mean"], "std": out["std"],
            "count": np.array([n]), **{q: out[q] for q in QUANTILE_KEYS}}


def aggregate_stats(stats_list: Iterable[Mapping[str, Stats]]) -> dict[str, Stats]:
    """Dataset stats from episode (or partial dataset) stats: every feature any of them has, aggregated
    over those that have it (lerobot's aggregate_stats; features in order of first appearance)."""
    stats_list = list(stats_list)
    keys = list(dict.fromkeys(k for stats in stats_list for k in stats))
    return {k: _aggregate_feature([stats[k] for stats in stats_list if k in stats]) for k in keys}


def _aggregate_feature(parts: list[Stats]) -> Stats:
    means = np.stack([s["mean"] for s in parts])
    variances = np.stack([s["std"] ** 2 for s in parts])
    counts = np.stack([s["count"] for s in parts])
    total_count = counts.sum(axis=0)
    while counts.ndim < means.ndim:
        counts = np.expand_dims(counts, axis=-1)
    total_mean = (means * counts).sum(axis=0) / total_count
    total_variance = ((variances + (means - total_mean) ** 2) * counts).sum(axis=0) / total_count
    out: Stats = {
        "min": np.min(np.stack([s["min"] for s in parts]), axis=0),
        "max": np.max(np.stack([s["max"] for s in parts]), axis=0),
        "mean": total_mean,
        "std": np.sqrt(total_variance),
        "count": total_count,
    }
    for q in (k for k in parts[0] if k.startswith("q") and k[1:].isdigit()):
        if all(q in s for s in parts):
            values = np.stack([s[q] for s in parts])
            out[q] = np.min(values, axis=0) if int(q[1:]) <= 50 else np.max(values, axis=0)
    return out


def _few_rows_stats(rows: np.ndarray, count: int) -> Stats:
    """Under 2 rows lerobot has no histogram: numpy stats in the input dtype, quantiles = mean."""
    mean = np.mean(rows, axis=0)
    stats = {"min": np.min(rows, axis=0), "max": np.max(rows, axis=0), "mean": mean,
             "std": np.std(rows, axis=0), "count": np.array([count])}
    return stats | {q: mean.copy() for q in QUANTILE_KEYS}


def _rows_stats(rows: np.ndarray) -> Stats:
    """Stats of (n >= 2, D) float64 rows: moments, then quantiles from a per-dimension histogram."""
    mean = np.mean(rows, axis=0)
    mean_sq = np.mean(rows**2, axis=0)
    lo, hi = np.min(rows, axis=0), np.max(rows, axis=0)
    edges = _edges(lo, hi)
    hist = np.stack([np.histogram(rows[:, d], bins=edges[d])[0] for d in range(rows.shape[1])]).astype(np.float64)
    return _finish(mean, mean_sq, lo, hi, hist, edges, rows.shape[0])


def _uint8_channel_stats(samples_chw: np.ndarray) -> Stats:
    """_rows_stats of uint8 (N, C, H, W) frames per channel, from the count of each of the 256 values.

    Sums of v and v**2 weighted by integer counts are exact in float64, like the row sums lerobot
    takes; a value v lies in histogram bin i exactly when edge[i] <= v < edge[i + 1], which is where
    ``np.histogram`` puts it."""
    n, channels, height, width = samples_chw.shape
    pixels = n * height * width
    counts = _value_counts(samples_chw)
    values = np.arange(256, dtype=np.float64)
    weights = counts.astype(np.float64)
    mean = (weights @ values) / pixels
    mean_sq = (weights @ values**2) / pixels
    present = counts > 0
    lo = np.array([values[p].min() for p in present])
    hi = np.array([values[p].max() for p in present])
    edges = _edges(lo, hi)
    hist = np.zeros((channels, HISTOGRAM_BINS))
    for c in range(channels):
        bins = np.clip(np.searchsorted(edges[c], values[present[c]], side="right") - 1, 0, HISTOGRAM_BINS - 1)
        hist[c] = np.bincount(bins, weights=weights[c][present[c]], minlength=HISTOGRAM_BINS)
    return _finish(mean, mean_sq, lo, hi, hist, edges, pixels)


def _value_counts(samples_chw: np.ndarray) -> np.ndarray:
    """(C, 256) int64: how often each uint8 value occurs per channel. OpenCV's histogram of each frame's
    plane (SIMD, no copy; its float32 counts are exact below 2**24 pixels per plane), summed as integers;
    np.bincount of the channel's gathered values (a strided copy) is 10-100x slower on video frames."""
    n, channels, height, width = samples_chw.shape
    if height * width >= 2**24 or not samples_chw.flags.c_contiguous:
        return np.stack([np.bincount(samples_chw[:, c].ravel(), minlength=256) for c in range(channels)])
    import cv2  # the ingest's image decoder; imported here so that the stats module stays light

    counts = np.zeros((channels, 256), dtype=np.int64)
    for i in range(n):
        for c in range(channels):
            counts[c] += cv2.calcHist([samples_chw[i, c]], [0], None, [256], [0, 256])[:, 0].astype(np.int64)
    return counts


def _edges(lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """Histogram edges per dimension, one np.linspace each (a vectorised linspace rounds differently)."""
    return [np.linspace(lo[d] - EDGE_PAD, hi[d] + EDGE_PAD, HISTOGRAM_BINS + 1) for d in range(len(lo))]


def _finish(mean: np.ndarray, mean_sq: np.ndarray, lo: np.ndarray, hi: np.ndarray, hist: np.ndarray,
            edges: list[np.ndarray], count: int) -> Stats:
    # lerobot folds its first batch into a running mean: m + (m - m) * (n / n). That is m for finite
    # values but nan for an infinite one, which stats.json then shows: do the same.
    mean = mean + (mean - mean) * 1.0
    mean_sq = mean_sq + (mean_sq - mean_sq) * 1.0
    std = np.sqrt(np.maximum(0, mean_sq - mean**2))
    stats: Stats = {"min": lo.copy(), "max": hi.copy(), "mean": mean, "std": std, "count": np.array([count])}
    cumulative = np.cumsum(hist, axis=1)
    for q, key in zip(QUANTILES, QUANTILE_KEYS, strict=True):
        stats[key] = np.array([_quantile(cumulative[d], edges[d], q * count) for d in range(len(edges))])
    return stats


def _quantile(cumulative: np.ndarray, edges: np.ndarray, target: float) -> float:
    """The value where the cumulative histogram count reaches ``target``, interpolated inside its bin."""
    i = int(np.searchsorted(cumulative, target))
    if i == 0:
        return float(edges[0])
    if i >= len(cumulative):
        return float(edges[-1])
    before = cumulative[i - 1]
    in_bin = cumulative[i] - before
    if in_bin == 0:
        return float(edges[i])
    return float(edges[i] + (target - before) / in_bin * (edges[i + 1] - edges[i]))
