"""Dataset statistics in LeRobot's stats.json layout: per feature min/max/mean/std/count/q01..q99,
per episode and aggregated as LeRobot aggregates them; image features per channel."""

from __future__ import annotations

from typing import Any

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


def quantile_key(q: float) -> str:
    return f"q{round(q * 100):02d}"


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats over axis 0 of ``values`` (T, ...), as LeRobot computes them for numeric features."""
    data = np.asarray(values, dtype=np.float64)
    if data.ndim == 1:
        data = data[:, None]
    stats = {
        "min": data.min(axis=0),
        "max": data.max(axis=0),
        "mean": data.mean(axis=0),
        "std": data.std(axis=0),
        "count": np.array([data.shape[0]], dtype=np.int64),
    }
    for q in QUANTILES:
        stats[quantile_key(q)] = np.quantile(data, q, axis=0)
    return stats


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Combine per-episode stats: exact min/max/mean/std, count-weighted quantiles (as LeRobot does)."""
    counts = np.array([float(s["count"][0]) for s in per_episode])
    weights = counts / counts.sum()
    shape = (len(per_episode),) + (1,) * np.asarray(per_episode[0]["mean"]).ndim

    def stack(name: str) -> np.ndarray:
        return np.stack([np.asarray(s[name], dtype=np.float64) for s in per_episode])

    means = stack("mean")
    mean = (means * weights.reshape(shape)).sum(axis=0)
    variance = ((stack("std") ** 2 + (means - mean) ** 2) * weights.reshape(shape)).sum(axis=0)
    out = {
        "min": stack("min").min(axis=0),
        "max": stack("max").max(axis=0),
        "mean": mean,
        "std": np.sqrt(variance),
        "count": np.array([int(counts.sum())], dtype=np.int64),
    }
    for q in QUANTILES:
        key = quantile_key(q)
        if all(key in s for s in per_episode):
            out[key] = (stack(key) * weights.reshape(shape)).sum(axis=0)
    return out


class ImageStats:
    """Per-channel running stats of uint8 frames, with exact quantiles from 256-bin histograms."""

    def __init__(self) -> None:
        self.frames = 0
        self.pixels = 0
        self.sum = np.zeros(3)
        self.sum_sq = np.zeros(3)
        self.hist = np.zeros((3, 256), dtype=np.int64)

    def add(self, image: np.ndarray) -> None:
        # Large frames are subsampled: stats need the distribution, not every pixel.
        step = max(1, max(image.shape[:2]) // 160)
        pixels = image[::step, ::step].reshape(-1, 3)
        self.frames += 1
        self.pixels += pixels.shape[0]
        as_float = pixels.astype(np.float64)
        self.sum += as_float.sum(axis=0)
        self.sum_sq += (as_float**2).sum(axis=0)
        for c in range(3):
            self.hist[c] += np.bincount(pixels[:, c], minlength=256)

    def result(self) -> dict[str, np.ndarray]:
        mean = self.sum / self.pixels
        std = np.sqrt(np.maximum(self.sum_sq / self.pixels - mean**2, 0.0))
        cumulative = np.cumsum(self.hist, axis=1)
        levels = np.arange(256)
        present = self.hist > 0
        stats = {
            "min": np.array([levels[present[c]].min() for c in range(3)], dtype=np.float64),
            "max": np.array([levels[present[c]].max() for c in range(3)], dtype=np.float64),
            "mean": mean,
            "std": std,
        }
        for q in QUANTILES:
            target = q * self.pixels
            stats[quantile_key(q)] = np.array(
                [np.searchsorted(cumulative[c], target) for c in range(3)], dtype=np.float64
            )
        # LeRobot keeps image stats per channel as (3, 1, 1), scaled to [0, 1].
        out = {k: (v / 255.0).reshape(3, 1, 1) for k, v in stats.items()}
        out["count"] = np.array([self.frames], dtype=np.int64)
        return out


def stats_to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {key: {name: np.asarray(v).tolist() for name, v in s.items()} for key, s in stats.items()}
