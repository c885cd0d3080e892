"""ALTER's labels: from a frozen pairwise progress model to per-frame `Advantage: positive|negative`.

For every stored episode e of T_e frames, with the model A(x_a, x_b) ∈ [-1, 1]:

    φ̂_t = δ_e + A(x_t, x_0^e)                                  global progress
    r̂_t = A(x_{min(t+H, T_e-1)}, x_t) · H / (min(t+H, T_e-1) - t)   local change (H = 50; the last
                                                                  frame's self-comparison is 0)
    s_t = running max of stage_of(median5(φ̂))                   stage, never moving back
    q_k = Quantile_{1-ρ}{ r̂_i : s_i = k }  over the whole corpus  (ρ = 0.3)
    c_t = [r̂_t ≥ q_{s_t}]                                       positive / negative

δ_e is 0 for an episode that starts at the nominal task start; a staged-recovery episode, which
starts from an error state, takes the mean of A(x_0^e, x_0^r) over three clean references r.

The labels live beside the dataset, never in its videos (`episodes.labels`: one parquet row per
frame and a JSON of how they were made), which `n0-check` validates.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from episodes.labels import write_labels
from training.stages import stage_of

RHO = 0.3
HORIZON = 50
MEDIAN_FRAMES = 5
RECOVERY_REFERENCES = 3

def median_filter(x: np.ndarray, width: int = MEDIAN_FRAMES) -> np.ndarray:
    """Centred running median (edges use the frames there are)."""
    x = np.asarray(x, np.float64)
    half = width // 2
    return np.array([np.median(x[max(0, i - half):i + half + 1]) for i in range(x.size)])


def stages_from_progress(phi_hat: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Stage per frame from predicted global progress: median-filtered, then never decreasing."""
    return np.maximum.accumulate(stage_of(median_filter(phi_hat), weights))


def local_change(pairs_score: Callable[[np.ndarray, np.ndarray], np.ndarray], length: int,
                 horizon: int = HORIZON) -> np.ndarray:
    """r̂_t for t = 0..T-1 given `pairs_score(later, earlier)` over frame indices of the episode."""
    t = np.arange(length)
    later = np.minimum(t + horizon, length - 1)
    r = np.asarray(pairs_score(later, t), np.float64)
    steps = later - t
    scale = np.where(steps > 0, horizon / np.maximum(steps, 1), 0.0)  # short-horizon normalization
    return np.where(steps > 0, r * scale, 0.0)


@dataclass
class EpisodeScores:
    episode: int
    progress: np.ndarray  # φ̂_t
    local_change: np.ndarray  # r̂_t
    stage: np.ndarray  # s_t


def score_episode(episode: int, length: int, score: Callable[[np.ndarray, np.ndarray], np.ndarray],
                  weights: np.ndarray, offset: float = 0.0, horizon: int = HORIZON) -> EpisodeScores:
    """φ̂, r̂ and the stage of every frame of one episode; `score(a, b)` = A(x_a, x_b) over frame
    index arrays, `offset` = δ_e."""
    t = np.arange(length)
    phi_hat = offset + np.asarray(score(t, np.zeros(length, int)), np.float64)
    return EpisodeScores(episode, phi_hat, local_change(score, length, horizon),
                         stages_from_progress(phi_hat, weights))


def recovery_offset(start_vs_reference: Sequence[float]) -> float:
    """δ_e of a staged-recovery episode: its first observation against clean starts, averaged."""
    values = list(start_vs_reference)
    if not values:
        raise ValueError("recovery_offset: needs at least one clean reference")
    return float(np.mean(values))


def thresholds(scores: Sequence[EpisodeScores], num_stages: int, rho: float = RHO) -> np.ndarray:
    """q_k per stage over the whole corpus (NaN for a stage no frame reached)."""
    if not 0 < rho < 1:
        raise ValueError(f"rho: expected a fraction in (0, 1), got {rho}")
    r = np.concatenate([s.local_change for s in scores])
    stage = np.concatenate([s.stage for s in scores])
    return np.array([np.quantile(r[stage == k], 1 - rho) if np.any(stage == k) else np.nan
                     for k in range(num_stages)])


def labels(scores: EpisodeScores, q: np.ndarray) -> np.ndarray:
    """c_t = r̂_t ≥ q_{s_t}."""
    return scores.local_change >= q[scores.stage]


# ---------------------------------------------------------------------------------------------
# Writing them


def write_advantage_labels(root: str | Path, scores: Sequence[EpisodeScores], q: np.ndarray,
                           meta: Mapping[str, Any]) -> Path:
    """Write every frame's label beside the dataset (`episodes.labels`); returns the parquet path."""
    columns = {
        "episode_index": np.concatenate([np.full(s.progress.size, s.episode, np.int64) for s in scores]),
        "frame_index": np.concatenate([np.arange(s.progress.size, dtype=np.int64) for s in scores]),
        "advantage": np.concatenate([labels(s, q) for s in scores]),
        "progress": np.concatenate([s.progress.astype(np.float32) for s in scores]),
        "local_change": np.concatenate([s.local_change.astype(np.float32) for s in scores]),
        "stage": np.concatenate([s.stage.astype(np.int16) for s in scores]),
    }
    thresholds_ = [None if np.isnan(v) else float(v) for v in q]
    return write_labels(root, columns, {**meta, "thresholds": thresholds_})
