"""ALTER's advantage labels, stored beside a LeRobot dataset (never in its videos).

    meta/n0_advantage.parquet   one row per frame: episode_index, frame_index, advantage (bool),
                                progress (φ̂, float32), local_change (r̂, float32), stage (int16)
    meta/n0_advantage.json      how they were made: ρ, H, the stage names and weights, the per-stage
                                thresholds, the progress model

`training.advantage` makes them; `n0-train --advantage-labels` reads them; `n0-check` validates them.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from episodes.writing import write_json_atomic

LABELS_PARQUET = "meta/n0_advantage.parquet"
LABELS_JSON = "meta/n0_advantage.json"
COLUMNS = ("episode_index", "frame_index", "advantage", "progress", "local_change", "stage")


def write_labels(root: str | Path, columns: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> Path:
    """Write the label columns (`COLUMNS`, one row per frame) and their metadata (atomically)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    missing = sorted(set(COLUMNS) - set(columns))
    if missing:
        raise ValueError(f"labels: columns {missing} missing")
    root = Path(root)
    path = root / LABELS_PARQUET
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(pa.table({k: pa.array(np.asarray(columns[k])) for k in COLUMNS}), tmp)
    tmp.replace(path)
    write_json_atomic(root / LABELS_JSON, dict(meta))
    return path


def read_labels(root: str | Path) -> tuple[dict[tuple[int, int], bool], dict[str, Any]]:
    """{(episode, frame): positive} and the sidecar's metadata."""
    import pyarrow.parquet as pq

    root = Path(root)
    table = pq.read_table(root / LABELS_PARQUET, columns=["episode_index", "frame_index", "advantage"])
    episodes = table.column("episode_index").to_numpy()
    frames = table.column("frame_index").to_numpy()
    positive = table.column("advantage").to_numpy(zero_copy_only=False)
    meta = json.loads((root / LABELS_JSON).read_text())
    return {(int(e), int(f)): bool(p) for e, f, p in zip(episodes, frames, positive, strict=True)}, meta


def check_labels(root: str | Path, lengths: Mapping[int, int]) -> list[str]:
    """What is wrong with a dataset's label sidecar (empty: nothing); `lengths`: frames per episode."""
    import pyarrow.parquet as pq

    root = Path(root)
    if not (root / LABELS_PARQUET).is_file():
        return []
    problems = []
    if not (root / LABELS_JSON).is_file():
        problems.append(f"{LABELS_PARQUET} without {LABELS_JSON}")
        return problems
    meta = json.loads((root / LABELS_JSON).read_text())
    table = pq.read_table(root / LABELS_PARQUET)
    missing = sorted(set(COLUMNS) - set(table.column_names))
    if missing:
        return [f"{LABELS_PARQUET}: columns {missing} missing"]
    episodes = table.column("episode_index").to_numpy()
    frames = table.column("frame_index").to_numpy()
    seen: dict[int, np.ndarray] = {}
    for e in np.unique(episodes):
        seen[int(e)] = np.sort(frames[episodes == e])
    for e, length in lengths.items():
        got = seen.pop(e, None)
        if got is None:
            problems.append(f"{LABELS_PARQUET}: episode {e} has no labels")
        elif got.size != length or not np.array_equal(got, np.arange(length)):
            problems.append(f"{LABELS_PARQUET}: episode {e} has labels for {got.size} frames, not its "
                            f"{length}")
    if seen:
        problems.append(f"{LABELS_PARQUET}: labels for episodes the dataset does not have: "
                        f"{sorted(seen)[:10]}")
    stages = table.column("stage").to_numpy()
    names = meta.get("stages") or []
    if names and (stages.min() < 0 or stages.max() >= len(names)):
        problems.append(f"{LABELS_PARQUET}: stage indices outside 0..{len(names) - 1}")
    if not np.all(np.isfinite(table.column("progress").to_numpy())):
        problems.append(f"{LABELS_PARQUET}: progress is not finite everywhere")
    return problems
