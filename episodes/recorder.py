"""Record deployment episodes as a LeRobot v3.0 dataset.

Per frame: state, the commanded absolute action (32-d canonical container, metres), camera frames,
tactile frames at native resolution, the predicted chunk (H x 32) on frames where one arrived, and a
human-intervention flag. Per episode: task, outcome (success / failure / aborted), notes.

Layout: one data parquet, one episodes-metadata parquet and one mp4 per video key per episode
(``file_index`` advances with each episode), which v3.0 metadata describes exactly: every episode row
points at its own files with ``from_timestamp = 0``.

Atomicity: an episode is written into ``<root>/.staging/episode_XXXXXX/`` while it is recorded. At
``end_episode`` its files are fsynced and moved into place with ``os.replace``; the episode's row in
``meta/episodes/`` is moved last and is the commit point. ``info.json`` and ``stats.json`` are then
rewritten through a temporary file and a rename. A crash at any moment leaves every earlier episode
intact; reopening the recorder discards leftover staging, removes files of an uncommitted episode and
rebuilds ``info.json``/``stats.json`` from the committed episode rows.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import shutil
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from episodes.dataset import (
    EPISODES_DIR,
    INFO_PATH,
    STATS_PATH,
    TASKS_PARQUET_PATH,
    LeRobotDataset,
)

log = logging.getLogger(__name__)

# Columns every LeRobot frame row carries, besides the features.
DEFAULT_COLUMNS = (
    ("timestamp", "float32"),
    ("frame_index", "int64"),
    ("episode_index", "int64"),
    ("index", "int64"),
    ("task_index", "int64"),
)
CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
STAGING_DIR = ".staging"
LOCK_FILE = ".recorder.lock"

STATE_KEY = "observation.state"
ACTION_KEY = "action"
CHUNK_KEY = "action.chunk"
CHUNK_VALID_KEY = "action.chunk_valid"
INTERVENTION_KEY = "intervention"
OUTCOMES = ("success", "failure", "aborted")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
EXACT_STATS_KEYS = (STATE_KEY, ACTION_KEY)
MAX_GOP = 30


def camera_key(name: str) -> str:
    return f"observation.images.{name}"


def tactile_key(view: str) -> str:
    return f"observation.tactile.{view}"


def canonical_action_names() -> list[str]:
    slot = ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21", "gripper"]
    return [f"arm{arm}_{c}" for arm in (0, 1) for c in slot] + [f"pad{i}" for i in range(20, 32)]


class RecorderError(RuntimeError):
    """The recorder was used out of order or given data that does not match its configuration."""


# --------------------------------------------------------------------------------------------------
# Encoder choice
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EncoderSpec:
    codec: str
    pix_fmt: str
    options: dict[str, str]
    lossless: bool


def _has_encoder(name: str) -> bool:
    import av

    try:
        av.codec.Codec(name, "w")
        return True
    except Exception:
        return False


def choose_encoder(kind: str, gop: int = MAX_GOP, codec: str | None = None) -> EncoderSpec:
    """Pick the video encoder for ``kind`` ("camera" or "tactile") from what PyAV's FFmpeg provides.

    Cameras: H.264 (libx264, yuv420p, CRF 20), else AV1 (libsvtav1). Tactile: lossless RGB H.264
    (libx264rgb, QP 0): contact is read as ``tac_t - tac_0``, so codec noise would appear as spurious
    contact; lossless keeps the zero-contact difference exactly zero. Fallbacks: libx264 yuv444p QP 0
    (lossless in YUV, off by at most a rounding step after RGB conversion), then libsvtav1 at low CRF.
    """
    if not 1 <= gop <= MAX_GOP:
        raise ValueError(
            f"gop must be in 1..{MAX_GOP} (random access decodes from the last keyframe), got {gop}"
        )
    g = str(gop)
    candidates = {
        "camera": [
            EncoderSpec("libx264", "yuv420p", {"crf": "20", "preset": "veryfast", "g": g}, False),
            EncoderSpec("libsvtav1", "yuv420p", {"crf": "30", "preset": "10", "g": g}, False),
        ],
        "tactile": [
            EncoderSpec("libx264rgb", "rgb24", {"qp": "0", "preset": "veryfast", "g": g}, True),
            EncoderSpec("libx264", "yuv444p", {"qp": "0", "preset": "veryfast", "g": g}, False),
            EncoderSpec("libsvtav1", "yuv420p", {"crf": "10", "preset": "10", "g": g}, False),
        ],
    }[kind]
    if codec is not None:
        chosen = [c for c in candidates if c.codec == codec]
        if not chosen:
            raise ValueError(
                f"{kind} codec {codec!r} not supported; choose one of {[c.codec for c in candidates]}"
            )
        if not _has_encoder(codec):
            raise RecorderError(f"{kind} codec {codec!r}: no such encoder in this PyAV build")
        return chosen[0]
    for spec in candidates:
        if _has_encoder(spec.codec):
            return spec
    raise RecorderError(
        f"no {kind} video encoder available in this PyAV build; tried {[c.codec for c in candidates]}"
    )


# --------------------------------------------------------------------------------------------------
# Statistics (LeRobot stats.json layout: per feature min/max/mean/std/count/q01..q99)
# --------------------------------------------------------------------------------------------------


def _quantile_key(q: float) -> str:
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
        stats[_quantile_key(q)] = np.quantile(data, q, axis=0)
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
        key = _quantile_key(q)
        if all(key in s for s in per_episode):
            out[key] = (stack(key) * weights.reshape(shape)).sum(axis=0)
    return out


class _ImageStats:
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
            stats[_quantile_key(q)] = np.array(
                [np.searchsorted(cumulative[c], target) for c in range(3)], dtype=np.float64
            )
        # LeRobot keeps image stats per channel as (3, 1, 1), scaled to [0, 1].
        out = {k: (v / 255.0).reshape(3, 1, 1) for k, v in stats.items()}
        out["count"] = np.array([self.frames], dtype=np.int64)
        return out


# --------------------------------------------------------------------------------------------------
# Video writing
# --------------------------------------------------------------------------------------------------


class _VideoWriter:
    def __init__(self, path: Path, key: str, height: int, width: int, fps: int, spec: EncoderSpec):
        import av

        if spec.pix_fmt == "yuv420p" and (height % 2 or width % 2):
            raise RecorderError(
                f"{key}: {spec.codec} with yuv420p needs even height and width, got {height}x{width}"
            )
        self.path = path
        self.key = key
        self.shape = (height, width, 3)
        self.time_base = Fraction(1, fps)
        self.container = av.open(str(path), "w", format="mp4")
        self.stream = self.container.add_stream(spec.codec, rate=fps)
        self.stream.width = width
        self.stream.height = height
        self.stream.pix_fmt = spec.pix_fmt
        self.stream.options = dict(spec.options)
        self.stream.codec_context.gop_size = int(spec.options["g"])
        self.frames = 0
        self.stats = _ImageStats()

    def add(self, image: np.ndarray) -> None:
        import av

        frame = av.VideoFrame.from_ndarray(image, format="rgb24")
        frame.pts = self.frames
        frame.time_base = self.time_base
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.stats.add(image)
        self.frames += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


class _EncodeWorker:
    """Encodes frames on a background thread so ``add_frame`` does not block the control loop."""

    def __init__(self, writers: dict[str, _VideoWriter], max_queue: int):
        self.writers = writers
        self.queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="episode-video-encoder", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            item = self.queue.get()
            if item is None:
                return
            if self.error is not None:
                continue  # drain; the error is reported to the caller
            try:
                for key, image in item.items():
                    self.writers[key].add(image)
            except BaseException as exc:
                self.error = exc

    def raise_if_failed(self) -> None:
        if self.error is not None:
            raise RecorderError(f"video encoding failed: {self.error}") from self.error

    def put(self, images: dict[str, np.ndarray]) -> None:
        self.raise_if_failed()
        self.queue.put(images)

    def finish(self) -> None:
        self.queue.put(None)
        self.thread.join()
        self.raise_if_failed()
        for writer in self.writers.values():
            writer.close()

    def abandon(self) -> None:
        self.queue.put(None)
        self.thread.join()
        for writer in self.writers.values():
            with contextlib.suppress(Exception):  # files are deleted next; a broken stream is expected
                writer.container.close()


# --------------------------------------------------------------------------------------------------
# Atomic file helpers
# --------------------------------------------------------------------------------------------------


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every platform can open directories
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _replace_into(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    _fsync_file(src)
    os.replace(src, dst)
    _fsync_dir(dst.parent)


def write_json_atomic(path: Path, payload: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(payload, f, indent=4)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _stats_to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {key: {name: np.asarray(v).tolist() for name, v in s.items()} for key, s in stats.items()}


def _tasks_table(tasks: list[str]):
    """meta/tasks.parquet as pandas would write a frame indexed by 'task' (LeRobot reads it with pandas)."""
    import pyarrow as pa

    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())}
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            },
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


# --------------------------------------------------------------------------------------------------
# Recorder
# --------------------------------------------------------------------------------------------------


@dataclass
class _EpisodeBuffer:
    index: int
    task: str
    staging: Path
    worker: _EncodeWorker | None
    started_at: float
    state: list[np.ndarray] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
    chunks: dict[int, np.ndarray] = field(default_factory=dict)
    intervention: list[bool] = field(default_factory=list)

    @property
    def length(self) -> int:
        return len(self.state)


class EpisodeRecorder:
    """Append deployment episodes to a LeRobot v3.0 dataset at ``root`` (created or resumed).

    ``cameras`` maps camera name -> (height, width); ``tactile`` maps tactile view -> (height, width) at
    the sensor's native resolution. Reopening an existing dataset resumes appending; any argument left
    ``None`` is taken from the dataset, any given one must match it.
    """

    def __init__(
        self,
        root: Path | str,
        fps: int | None = None,
        cameras: Mapping[str, tuple[int, int]] | None = None,
        tactile: Mapping[str, tuple[int, int]] | None = None,
        state_dim: int | None = None,
        action_dim: int = 32,
        robot: str | None = None,
        chunk_horizon: int | None = None,
        *,
        gop: int = MAX_GOP,
        camera_codec: str | None = None,
        tactile_codec: str | None = None,
        chunk_representation: str = "chunk_relative",
        chunk_convention: str | None = None,
        max_queued_frames: int = 64,
    ):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock_fd = self._acquire_lock()
        self._episode: _EpisodeBuffer | None = None
        self._exact_values: dict[str, list[np.ndarray]] | None = None
        self._max_queued_frames = max_queued_frames
        try:
            if (self.root / INFO_PATH).is_file():
                self._resume(fps, cameras, tactile, state_dim, action_dim, robot, chunk_horizon)
            else:
                if (self.root / "meta").exists() or (self.root / "data").exists():
                    raise RecorderError(
                        f"{self.root}: has meta/ or data/ but no {INFO_PATH}; refusing to write"
                    )
                if fps is None or state_dim is None:
                    raise RecorderError("a new dataset needs fps and state_dim")
                self._create(
                    int(fps),
                    dict(cameras or {}),
                    dict(tactile or {}),
                    int(state_dim),
                    int(action_dim),
                    robot,
                    50 if chunk_horizon is None else int(chunk_horizon),
                    gop,
                    camera_codec,
                    tactile_codec,
                    chunk_representation,
                    chunk_convention,
                )
        except BaseException:
            self._release_lock()
            raise

    # -- setup ---------------------------------------------------------------------------------------

    def _acquire_lock(self) -> int | None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - no advisory locks on this platform
            return None
        fd = os.open(self.root / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RecorderError(f"{self.root}: another recorder is writing to this dataset") from None
        return fd

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            with contextlib.suppress(OSError):
                (self.root / LOCK_FILE).unlink()
            os.close(self._lock_fd)
            self._lock_fd = None

    def _create(
        self,
        fps: int,
        cameras: dict[str, tuple[int, int]],
        tactile: dict[str, tuple[int, int]],
        state_dim: int,
        action_dim: int,
        robot: str | None,
        chunk_horizon: int,
        gop: int,
        camera_codec: str | None,
        tactile_codec: str | None,
        chunk_representation: str,
        chunk_convention: str | None = None,
    ) -> None:
        if fps <= 0 or state_dim <= 0 or action_dim <= 0 or chunk_horizon <= 0:
            raise ValueError("fps, state_dim, action_dim and chunk_horizon must be positive")
        camera_spec = choose_encoder("camera", gop, camera_codec)
        tactile_spec = choose_encoder("tactile", gop, tactile_codec)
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
        for names, key_of, spec in ((cameras, camera_key, camera_spec), (tactile, tactile_key, tactile_spec)):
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
        self.info: dict[str, Any] = {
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
        self._load_config()
        self.tasks: list[str] = []
        self._episode_rows: list[dict[str, Any]] = []
        self._episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        write_json_atomic(self.root / INFO_PATH, self.info)

    def _load_config(self) -> None:
        features = self.info["features"]
        n0 = self.info["n0"]
        self.fps = int(self.info["fps"])
        self.robot = self.info.get("robot_type")
        self.state_dim = int(features[STATE_KEY]["shape"][0])
        self.action_dim = int(features[ACTION_KEY]["shape"][0])
        self.chunk_horizon = int(features[CHUNK_KEY]["shape"][0])
        self.camera_keys = dict(n0["cameras"])
        self.tactile_keys = dict(n0["tactile"])
        self.cameras = {n: tuple(features[k]["shape"][:2]) for n, k in self.camera_keys.items()}
        self.tactile = {v: tuple(features[k]["shape"][:2]) for v, k in self.tactile_keys.items()}
        self._encoders = {
            key: EncoderSpec(
                e["codec"],
                e["pix_fmt"],
                {k: v for k, v in e.items() if k not in ("codec", "pix_fmt")},
                e["codec"] == "libx264rgb",
            )
            for key, e in n0["encoders"].items()
        }
        for key, spec in self._encoders.items():
            if not _has_encoder(spec.codec):
                raise RecorderError(
                    f"{key}: dataset was encoded with {spec.codec}, not available in this PyAV build"
                )

    def _resume(self, fps, cameras, tactile, state_dim, action_dim, robot, chunk_horizon) -> None:
        with open(self.root / INFO_PATH, encoding="utf-8") as f:
            self.info = json.load(f)
        if self.info.get("codebase_version") != CODEBASE_VERSION or "n0" not in self.info:
            raise RecorderError(
                f"{self.root / INFO_PATH}: not a v3.0 dataset written by this recorder; cannot append to it"
            )
        self._load_config()
        expected = {
            "fps": (fps, self.fps),
            "state_dim": (state_dim, self.state_dim),
            "action_dim": (action_dim, self.action_dim),
            "chunk_horizon": (chunk_horizon, self.chunk_horizon),
            "cameras": (None if cameras is None else {n: tuple(s) for n, s in cameras.items()}, self.cameras),
            "tactile": (None if tactile is None else {n: tuple(s) for n, s in tactile.items()}, self.tactile),
        }
        for name, (given, stored) in expected.items():
            if given is not None and given != stored:
                raise RecorderError(
                    f"{self.root}: resuming with {name}={given!r}, but the dataset has {stored!r}"
                )
        if robot is not None and robot != self.robot:
            raise RecorderError(
                f"{self.root}: resuming with robot={robot!r}, but the dataset has {self.robot!r}"
            )
        self._discard_staging()
        self._load_committed()
        self._remove_uncommitted_files()
        self._write_info_and_stats()  # repairs a crash between the commit and the info update

    def _discard_staging(self) -> None:
        staging = self.root / STAGING_DIR
        if staging.exists():
            leftovers = sorted(p.name for p in staging.iterdir())
            if leftovers:
                log.warning(
                    "%s: discarding unfinished episode staging left by an interrupted recording: %s",
                    self.root,
                    leftovers,
                )
            shutil.rmtree(staging)

    def _load_committed(self) -> None:
        import pyarrow.parquet as pq

        self._episode_rows = []
        self._episode_stats = []
        for path in sorted((self.root / EPISODES_DIR).glob("*/*.parquet")):
            for row in pq.read_table(path).to_pylist():
                stats: dict[str, dict[str, np.ndarray]] = {}
                plain = {}
                for column, value in row.items():
                    if column.startswith("stats/"):
                        _, feature, name = column.split("/", 2)
                        stats.setdefault(feature, {})[name] = np.asarray(value)
                    else:
                        plain[column] = value
                self._episode_rows.append(plain)
                self._episode_stats.append(stats)
        order = np.argsort([r["episode_index"] for r in self._episode_rows])
        self._episode_rows = [self._episode_rows[i] for i in order]
        self._episode_stats = [self._episode_stats[i] for i in order]
        self.tasks = []
        tasks_path = self.root / TASKS_PARQUET_PATH
        if tasks_path.is_file():
            table = pq.read_table(tasks_path)
            pairs = sorted(
                zip(table.column("task_index").to_pylist(), table.column("task").to_pylist(), strict=True)
            )
            self.tasks = [t for _, t in pairs]

    def _exact_stats_values(self) -> dict[str, np.ndarray]:
        """State and action of every committed episode (read once, then extended in memory)."""
        if self._exact_values is None:
            import pyarrow.parquet as pq

            from episodes.dataset import _column_to_numpy

            self._exact_values = {key: [] for key in EXACT_STATS_KEYS}
            for row in self._episode_rows:
                path = self.root / DATA_PATH.format(
                    chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
                )
                table = pq.read_table(path, columns=list(EXACT_STATS_KEYS))
                for key in EXACT_STATS_KEYS:
                    self._exact_values[key].append(_column_to_numpy(table.column(key), key, str(path)))
        return {key: np.concatenate(parts) for key, parts in self._exact_values.items() if parts}

    def _remove_uncommitted_files(self) -> None:
        referenced = {(r["data/chunk_index"], r["data/file_index"]) for r in self._episode_rows}
        candidates = list((self.root / "data").glob("chunk-*/file-*.parquet"))
        candidates += list((self.root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
        for key in self._encoders:
            candidates += list((self.root / "videos" / key).glob("chunk-*/file-*.mp4"))
        for path in candidates:
            chunk = int(path.parent.name.split("-")[1])
            file = int(path.stem.split("-")[1])
            if (chunk, file) not in referenced:
                log.warning("%s: removing %s, left by an episode that was never committed", self.root, path)
                path.unlink()

    # -- public API ----------------------------------------------------------------------------------

    @property
    def num_episodes(self) -> int:
        return len(self._episode_rows)

    @property
    def recording(self) -> bool:
        return self._episode is not None

    def start_episode(self, task: str) -> int:
        """Begin a new episode; returns its episode index."""
        if self._closed:
            raise RecorderError("recorder is closed")
        if self._episode is not None:
            raise RecorderError(
                f"episode {self._episode.index} is still being recorded; call end_episode first"
            )
        if not isinstance(task, str) or not task.strip():
            raise ValueError("task must be a non-empty string")
        index = self.num_episodes
        staging = self.root / STAGING_DIR / f"episode_{index:06d}"
        if staging.exists():
            shutil.rmtree(staging)
        staging.mkdir(parents=True)
        chunk, file = divmod(index, CHUNKS_SIZE)
        writers = {}
        try:
            for key, spec in self._encoders.items():
                h, w, _ = self.info["features"][key]["shape"]
                path = staging / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writers[key] = _VideoWriter(path, key, h, w, self.fps, spec)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        worker = _EncodeWorker(writers, self._max_queued_frames) if writers else None
        self._episode = _EpisodeBuffer(index, task.strip(), staging, worker, time.time())
        return index

    def add_frame(
        self,
        state: Any,
        action: Any,
        cameras: Mapping[str, np.ndarray] | None = None,
        tactile: Mapping[str, np.ndarray] | None = None,
        chunk: Any = None,
        intervention: bool = False,
    ) -> int:
        """Append one frame; returns its frame index within the episode.

        ``action`` is the commanded absolute action; ``chunk`` the (H, action_dim) chunk received on this
        frame, if any; ``intervention`` is True when a human correction produced the action.
        """
        episode = self._require_episode()
        frame_index = episode.length
        state_vec = self._vector(state, self.state_dim, "state")
        action_vec = self._vector(action, self.action_dim, "action")
        if self.action_dim == 32 and np.any(action_vec[20:] != 0):
            raise ValueError("action: canonical container dims 20-31 must be zero, got nonzero values")
        images = {}
        for kind, given, keys, sizes in (
            ("camera", cameras, self.camera_keys, self.cameras),
            ("tactile view", tactile, self.tactile_keys, self.tactile),
        ):
            given = dict(given or {})
            unknown = sorted(set(given) - set(keys))
            if unknown:
                raise ValueError(f"unknown {kind}(s) {unknown}; this dataset records {sorted(keys)}")
            for name, key in keys.items():
                if name not in given:
                    raise ValueError(f"{kind} {name!r} missing from frame {frame_index}")
                images[key] = self._image(given[name], sizes[name], f"{kind} {name!r}")
        if chunk is not None:
            chunk_arr = np.asarray(chunk, dtype=np.float32)
            if chunk_arr.shape != (self.chunk_horizon, self.action_dim):
                raise ValueError(
                    f"chunk: expected shape ({self.chunk_horizon}, {self.action_dim}), got {chunk_arr.shape}"
                )
            if not np.all(np.isfinite(chunk_arr)):
                raise ValueError("chunk: contains NaN or infinite values")
            episode.chunks[frame_index] = chunk_arr.copy()
        if episode.worker is not None:
            episode.worker.put(images)
        episode.state.append(state_vec)
        episode.action.append(action_vec)
        episode.intervention.append(bool(intervention))
        return frame_index

    def end_episode(self, outcome: str, notes: str = "") -> int:
        """Finish the episode and publish it atomically; returns its episode index."""
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
        episode = self._require_episode()
        if episode.length == 0:
            raise RecorderError(f"episode {episode.index} has no frames; call discard_episode instead")
        try:
            if episode.worker is not None:
                episode.worker.finish()
            self._publish(episode, outcome, str(notes))
        except BaseException:
            self._episode = None
            shutil.rmtree(episode.staging, ignore_errors=True)
            raise
        self._episode = None
        shutil.rmtree(episode.staging, ignore_errors=True)
        return episode.index

    def discard_episode(self) -> None:
        """Drop the episode being recorded; nothing of it reaches the dataset."""
        episode = self._require_episode()
        if episode.worker is not None:
            episode.worker.abandon()
        shutil.rmtree(episode.staging, ignore_errors=True)
        self._episode = None

    _closed = False

    def close(self) -> None:
        """Release the dataset. An episode still open is saved with outcome 'aborted'."""
        if self._closed:
            return
        try:
            if self._episode is not None:
                if self._episode.length:
                    log.warning(
                        "%s: closing during episode %d; saving it as aborted", self.root, self._episode.index
                    )
                    self.end_episode("aborted", "recorder closed before end_episode")
                else:
                    self.discard_episode()
        finally:
            self._closed = True
            with contextlib.suppress(OSError):
                (self.root / STAGING_DIR).rmdir()
            self._release_lock()

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def open_dataset(self) -> LeRobotDataset:
        """The dataset as written so far (committed episodes only)."""
        return LeRobotDataset(self.root)

    # -- internals -----------------------------------------------------------------------------------

    def _require_episode(self) -> _EpisodeBuffer:
        if self._closed:
            raise RecorderError("recorder is closed")
        if self._episode is None:
            raise RecorderError("no episode is being recorded; call start_episode first")
        return self._episode

    @staticmethod
    def _vector(value: Any, dim: int, name: str) -> np.ndarray:
        vec = np.asarray(value, dtype=np.float32).reshape(-1) if value is not None else None
        if vec is None or vec.shape != (dim,):
            raise ValueError(f"{name}: expected {dim} floats, got {None if vec is None else vec.shape}")
        if not np.all(np.isfinite(vec)):
            raise ValueError(f"{name}: contains NaN or infinite values")
        return vec

    @staticmethod
    def _image(value: Any, size: tuple[int, int], name: str) -> np.ndarray:
        image = np.asarray(value)
        expected = (int(size[0]), int(size[1]), 3)
        if image.dtype != np.uint8 or image.shape != expected:
            raise ValueError(
                f"{name}: expected {expected[0]}x{expected[1]}x3 uint8, got {image.shape} {image.dtype}"
            )
        return np.ascontiguousarray(image)

    def _frame_columns(self, episode: _EpisodeBuffer) -> dict[str, np.ndarray]:
        n = episode.length
        start = int(self.info["total_frames"])
        chunks = np.zeros((n, self.chunk_horizon, self.action_dim), dtype=np.float32)
        valid = np.zeros(n, dtype=bool)
        for i, c in episode.chunks.items():
            chunks[i] = c
            valid[i] = True
        task_index = self.tasks.index(episode.task) if episode.task in self.tasks else len(self.tasks)
        return {
            STATE_KEY: np.stack(episode.state),
            ACTION_KEY: np.stack(episode.action),
            CHUNK_KEY: chunks,
            CHUNK_VALID_KEY: valid,
            INTERVENTION_KEY: np.asarray(episode.intervention, dtype=bool),
            "timestamp": (np.arange(n, dtype=np.float64) / self.fps).astype(np.float32),
            "frame_index": np.arange(n, dtype=np.int64),
            "episode_index": np.full(n, episode.index, dtype=np.int64),
            "index": np.arange(start, start + n, dtype=np.int64),
            "task_index": np.full(n, task_index, dtype=np.int64),
        }

    def _publish(self, episode: _EpisodeBuffer, outcome: str, notes: str) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        columns = self._frame_columns(episode)
        n = episode.length
        chunk, file = divmod(episode.index, CHUNKS_SIZE)
        staging = episode.staging

        # Data parquet: fixed-size lists for vectors, nested lists for the (H, D) chunk (as HF Array2D).
        arrays = {}
        for key, values in columns.items():
            if values.ndim == 1:
                arrays[key] = pa.array(values)
            elif values.ndim == 2:
                arrays[key] = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
            else:
                inner = pa.ListArray.from_arrays(
                    pa.array(
                        np.arange(0, values.shape[0] * values.shape[1] + 1) * values.shape[2], pa.int32()
                    ),
                    pa.array(values.reshape(-1)),
                )
                arrays[key] = pa.ListArray.from_arrays(
                    pa.array(np.arange(0, values.shape[0] + 1) * values.shape[1], pa.int32()), inner
                )
        data_rel = DATA_PATH.format(chunk_index=chunk, file_index=file)
        (staging / data_rel).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(arrays), staging / data_rel, compression="snappy")

        # Per-episode stats, as LeRobot keeps them in the episode rows.
        stats: dict[str, dict[str, np.ndarray]] = {}
        for key, values in columns.items():
            stats[key] = feature_stats(values)
        writers = episode.worker.writers if episode.worker is not None else {}
        for key, writer in writers.items():
            if writer.frames != n:
                raise RecorderError(f"{key}: encoded {writer.frames} frames for an episode of {n}")
            stats[key] = writer.stats.result()

        new_tasks = [*self.tasks, episode.task] if episode.task not in self.tasks else list(self.tasks)
        row: dict[str, Any] = {
            "episode_index": episode.index,
            "tasks": [episode.task],
            "length": n,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": int(columns["index"][0]),
            "dataset_to_index": int(columns["index"][-1]) + 1,
        }
        for key in writers:
            row[f"videos/{key}/chunk_index"] = chunk
            row[f"videos/{key}/file_index"] = file
            row[f"videos/{key}/from_timestamp"] = 0.0
            row[f"videos/{key}/to_timestamp"] = n / self.fps
        row["meta/episodes/chunk_index"] = chunk
        row["meta/episodes/file_index"] = file
        row["outcome"] = outcome
        row["notes"] = notes
        row["robot_type"] = self.robot or ""
        row["started_at"] = episode.started_at
        row["ended_at"] = time.time()
        row["num_chunks"] = len(episode.chunks)
        row["num_interventions"] = int(np.sum(columns[INTERVENTION_KEY]))
        stat_columns = {f"stats/{k}/{name}": v for k, s in stats.items() for name, v in s.items()}
        episodes_rel = EPISODES_PATH.format(chunk_index=chunk, file_index=file)
        (staging / episodes_rel).parent.mkdir(parents=True, exist_ok=True)
        table = pa.table(
            {
                **{k: [v] for k, v in row.items()},
                **{k: [np.asarray(v).tolist()] for k, v in stat_columns.items()},
            }
        )
        pq.write_table(table, staging / episodes_rel)

        # Publish: media and data first, then tasks, then the episode row (the commit point).
        _replace_into(staging / data_rel, self.root / data_rel)
        for writer in writers.values():
            rel = writer.path.relative_to(staging)
            _replace_into(writer.path, self.root / rel)
        if new_tasks != self.tasks:
            tmp = staging / "tasks.parquet"
            pq.write_table(_tasks_table(new_tasks), tmp)
            _replace_into(tmp, self.root / TASKS_PARQUET_PATH)
        _replace_into(staging / episodes_rel, self.root / episodes_rel)

        self.tasks = new_tasks
        self._episode_rows.append(row)
        self._episode_stats.append(stats)
        if self._exact_values is not None:
            for key in EXACT_STATS_KEYS:
                self._exact_values[key].append(columns[key])
        self._write_info_and_stats()

    def _write_info_and_stats(self) -> None:
        self.info["total_episodes"] = len(self._episode_rows)
        self.info["total_frames"] = int(sum(r["length"] for r in self._episode_rows))
        self.info["total_tasks"] = len(self.tasks)
        self.info["splits"] = {"train": f"0:{len(self._episode_rows)}"} if self._episode_rows else {}
        if self._episode_stats:
            keys = [k for k in self._episode_stats[0] if all(k in s for s in self._episode_stats)]
            dataset_stats = {k: aggregate_stats([s[k] for s in self._episode_stats]) for k in keys}
            # The normalization inputs get exact dataset-wide quantiles, not averages of per-episode ones.
            for key, values in self._exact_stats_values().items():
                dataset_stats[key] = feature_stats(values)
            write_json_atomic(self.root / STATS_PATH, _stats_to_json(dataset_stats))
        write_json_atomic(self.root / INFO_PATH, self.info)
