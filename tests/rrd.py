"""Read a saved .rrd back into plain Python: entity -> step -> {component: value}."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any


def read_rrd(path: str | Path) -> dict[str, dict[int, dict[str, Any]]]:
    from rerun.chunk import RrdReader

    out: dict[str, dict[int, dict[str, Any]]] = defaultdict(dict)
    for chunk in RrdReader(str(path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "step" not in names:
            continue
        steps = batch.column("step").to_pylist()
        data_cols = [n for n in names if ":" in n and not n.startswith("rerun.")]
        for col in data_cols:
            values = batch.column(col).to_pylist()
            for step, value in zip(steps, values, strict=True):
                if value is not None:
                    out[chunk.entity_path].setdefault(step, {}).setdefault(col, value)
    return dict(out)


def recording_ids(path: str | Path) -> list[str]:
    from rerun.chunk import RrdReader

    return [e.recording_id for e in RrdReader(str(path)).recordings()]
