"""Shared pieces of the benchmark scripts: the standard payload, a server, figures."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from client.local_server import ServerProcess, start_server  # the same launcher the tests use

CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
VIEWS = ("left_wrist_left", "left_wrist_right", "right_wrist_left", "right_wrist_right")

__all__ = ["CAMERAS", "VIEWS", "ServerProcess", "figures", "standard_predict", "start_server"]


def standard_predict(session: str, seed: int = 0, size: int = 224) -> dict:
    """3 cameras and 4 tactile views at size x size x 3 uint8, a 32-d state and a prompt."""
    rng = np.random.default_rng(seed)
    return {
        "cmd": "predict", "session": session, "prompt": "insert the peg into the hole",
        "images": {c: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for c in CAMERAS},
        "tactile": {v: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for v in VIEWS},
        "state": (rng.standard_normal(32) * 0.1).astype(np.float32),
    }


def figures(values_ms: list[float] | np.ndarray) -> str:
    v = np.asarray(values_ms, dtype=np.float64)
    return f"median {np.median(v):8.2f}  p99 {np.percentile(v, 99):8.2f}  mean {v.mean():8.2f}"
