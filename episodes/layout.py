"""The LeRobot dataset layout, one home for its names: file paths (v3.0 and the v2.x files read
for compatibility), the bookkeeping columns, our frame columns, feature keys and action names,
and the ``info.json`` the recorder writes for a new dataset."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

CODEBASE_VERSION = "v3.0"  # what the recorder writes
SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")  # what the reader reads

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PARQUET_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
LEGACY_EPISODES_PATH = "meta/episodes.jsonl"  # v2.x
LEGACY_TASKS_PATH = "meta/tasks.jsonl"  # v2.x
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"

# Columns every LeRobot frame row carries, besides the features, with their dtypes.
DEFAULT_COLUMNS = (
    ("timestamp", "float32"),
    ("frame_index", "int64"),
    ("episode_index", "int64"),
    ("index", "int64"),
    ("task_index", "int64"),
)
DEFAULT_COLUMN_NAMES = tuple(name for name, _ in DEFAULT_COLUMNS)

# Our frame columns.
STATE_KEY = "observation.state"
ACTION_KEY = "action"
CHUNK_KEY = "action.chunk"  # (H, action_dim) chunk received on the frame
CHUNK_VALID_KEY = "action.chunk_valid"  # whether the frame has one
INTERVENTION_KEY = "intervention"
OUTCOMES = ("success", "failure", "aborted")
# ALTER's deployment corpus: what an episode is, recorded in its notes ({"category": ...}).
EPISODE_CATEGORIES = ("demonstration", "autonomous", "hil", "recovery")

MAX_GOP = 30  # keyframe spacing at most: random access decodes from the last keyframe

def category_from_notes(notes: str | None) -> str | None:
    """An episode's corpus category from its notes (a JSON object with "category"), if it has one."""
    import json

    if not notes or not notes.lstrip().startswith("{"):
        return None
    try:
        value = json.loads(notes).get("category")
    except (ValueError, AttributeError):
        return None
    return value if value in EPISODE_CATEGORIES else None


class DatasetError(ValueError):
    """A dataset on disk is missing something or does not match what its metadata declares."""


def camera_key(name: str) -> str:
    return f"observation.images.{name}"


def tactile_key(view: str) -> str:
    return f"observation.tactile.{view}"


def canonical_action_names() -> list[str]:
    slot = ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21", "gripper"]
    return [f"arm{arm}_{c}" for arm in (0, 1) for c in slot] + [f"pad{i}" for i in range(20, 32)]


def recorder_info(fps: int, cameras: Mapping[str, tuple[int, int]], tactile: Mapping[str, tuple[int, int]],
                  state_dim: int, action_dim: int, robot: str | None, chunk_horizon: int, gop: int,
                  encoders: Mapping[str, Any], chunk_representation: str,
                  chunk_convention: str | None) -> dict[str, Any]:
    """The ``meta/info.json`` of a new dataset the recorder writes: LeRobot v3.0's fields, the
    features (ours and the bookkeeping columns), and the ``n0`` block (action frame and units, the
    chunk's representation, the camera and tactile keys, the encoders). ``encoders``: the
    ``writing.EncoderSpec`` per kind ("camera", "tactile")."""
    features: dict[str, dict[str, Any]] = {
        STATE_KEY: {
            "dtype": "float32",
            "shape": [state_dim],
            "names": [f"state_{i}" for i in range(state_dim)],
        },
        ACTION_KEY: {
            "dtype": "float32",
            "shape": [action_dim],
            "names": canonical_action_names()
            if action_dim == 32
            else [f"action_{i}" for i in range(action_dim)],
        },
        CHUNK_KEY: {"dtype": "float32", "shape": [chunk_horizon, action_dim], "names": ["step", "dim"]},
        CHUNK_VALID_KEY: {"dtype": "bool", "shape": [1], "names": None},
        INTERVENTION_KEY: {"dtype": "bool", "shape": [1], "names": None},
    }
    video_specs = {}
    for names, key_of, spec in ((cameras, camera_key, encoders["camera"]),
                                (tactile, tactile_key, encoders["tactile"])):
        for name, size in names.items():
            height, width = (int(v) for v in size)
            key = key_of(name)
            features[key] = {
                "dtype": "video",
                "shape": [height, width, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": height,
                    "video.width": width,
                    "video.codec": "h264" if spec.codec.startswith("libx264") else "av1",
                    "video.pix_fmt": spec.pix_fmt,
                    "video.is_depth_map": False,
                    "video.fps": fps,
                    "video.channels": 3,
                    "video.g": gop,
                    "video.lossless": spec.lossless,
                    "has_audio": False,
                },
            }
            video_specs[key] = spec
    for key, dtype in DEFAULT_COLUMNS:
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot,
        "total_episodes": 0,
        "total_frames": 0,
        "total_tasks": 0,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if video_specs else None,
        "features": features,
        "n0": {
            "recorder": "n0-vtla-serve",
            "action_frame": "absolute",
            "action_units": "m",
            "action_stats": "absolute",
            "chunk_representation": chunk_representation,
            **({} if chunk_convention is None else {"chunk_convention": chunk_convention}),
            "chunk_horizon": chunk_horizon,
            "cameras": {name: camera_key(name) for name in cameras},
            "tactile": {view: tactile_key(view) for view in tactile},
            "encoders": {
                key: {"codec": s.codec, "pix_fmt": s.pix_fmt, **s.options}
                for key, s in video_specs.items()
            },
        },
    }
