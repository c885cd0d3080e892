"""Reader for LeRobot datasets (layouts v3.0 and v2.1), torch-free.

A dataset root holds ``meta/info.json``. Episodes are listed from ``meta/episodes/*/*.parquet`` (v3.0)
or ``meta/episodes.jsonl`` (v2.1). Tabular columns come from the data parquet files; camera and tactile
streams are decoded with PyAV, lazily, one frame at a time, so a long episode never has to sit in RAM.

A :class:`FeatureMap` says which dataset key feeds which protocol camera (``base_0_rgb``,
``left_wrist_0_rgb``, ``right_wrist_0_rgb``), which tactile view (``left_wrist_left`` ...) and which
column is the state and the action. Defaults are guessed from key names; every entry can be overridden.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Collection, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from episodes.features import FeatureMap, is_visual_feature
from episodes.layout import (
    EPISODES_DIR,
    INFO_PATH,
    LEGACY_EPISODES_PATH,
    LEGACY_TASKS_PATH,
    STATS_PATH,
    SUPPORTED_VERSIONS,
    TASKS_PARQUET_PATH,
    DatasetError,
)

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------------
# Small file helpers
# --------------------------------------------------------------------------------------------------

META_READ_ATTEMPTS = 50  # a recorder commits at most once per episode: a few tries see a whole state


def _meta_identity(root: Path) -> tuple[int, int, int] | None:
    """Which ``meta/`` directory ``root`` holds now, and its last change (None: there is none)."""
    try:
        st = (root / INFO_PATH).parent.stat()
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns, st.st_ctime_ns


def _load_json(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from exc


def load_jsonl(path: Path) -> list[dict]:
    rows = []
    try:
        with open(path, encoding="utf-8") as f:
            for line_number, line in enumerate(f, start=1):
                if not line.strip():
                    continue
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise DatasetError(f"{path}:{line_number}: not valid JSON ({exc})") from exc
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    return rows


def find_nested_dataset_roots(root: Path, max_depth: int = 3) -> list[Path]:
    """Directories below ``root`` (not ``root`` itself) that hold their own ``meta/info.json``."""
    found = []
    root = Path(root)
    for depth in range(1, max_depth + 1):
        pattern = "/".join(["*"] * depth) + "/" + INFO_PATH
        for info in sorted(root.glob(pattern)):
            candidate = info.parent.parent
            # Skip staging areas of an in-progress recording.
            if any(part.startswith(".") for part in candidate.relative_to(root).parts):
                continue
            found.append(candidate)
    return found


def dataset_version(info: Mapping[str, Any], where: Path | str = INFO_PATH) -> str:
    version = info.get("codebase_version")
    if not isinstance(version, str):
        raise DatasetError(f"{where}: field 'codebase_version' missing; expected one of {SUPPORTED_VERSIONS}")
    if version not in SUPPORTED_VERSIONS:
        raise DatasetError(
            f"{where}: codebase_version {version!r} is not supported; expected one of {SUPPORTED_VERSIONS}"
        )
    return version


# --------------------------------------------------------------------------------------------------
# Video decoding
# --------------------------------------------------------------------------------------------------

# Software decoders FFmpeg can use per codec; FFmpeg's native "av1" decoder needs a hardware accelerator.
_SOFTWARE_DECODERS = {"av1": ("libdav1d", "libaom-av1"), "h264": ("h264",), "hevc": ("hevc",)}


def _import_av():
    try:
        import av
    except ImportError as exc:  # pragma: no cover - av is a declared robot-side dependency
        raise DatasetError("decoding videos needs PyAV: pip install av") from exc
    return av


def require_decoder(codec_name: str, path: Path | str) -> None:
    """Raise a DatasetError naming the file when this PyAV build cannot decode ``codec_name``."""
    av = _import_av()
    candidates = _SOFTWARE_DECODERS.get(codec_name, (codec_name,))
    for name in candidates:
        try:
            av.codec.Codec(name, "r")
            return
        except Exception:  # UnknownCodecError, or a decoder registered under another name
            continue
    raise DatasetError(
        f"{path}: video codec {codec_name!r} cannot be decoded by this PyAV build (looked for decoders "
        f"{list(candidates)}); install a PyAV wheel whose FFmpeg includes one of them"
    )


class VideoStreamReader:
    """Sequential frame access to one video file, matching frames to requested timestamps."""

    def __init__(self, path: Path, tolerance_s: float | None = None):
        av = _import_av()
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: video file not found")
        try:
            self._container = av.open(str(self.path))
        except Exception as exc:
            raise DatasetError(f"{self.path}: cannot open video ({exc})") from exc
        if not self._container.streams.video:
            self._container.close()
            raise DatasetError(f"{self.path}: no video stream")
        self._stream = self._container.streams.video[0]
        require_decoder(self._stream.codec.canonical_name, self.path)
        self._time_base = float(self._stream.time_base)
        self.tolerance_s = tolerance_s if tolerance_s is not None else max(1e-4, self._time_base)
        self._frames: Iterator | None = None
        self._pending: tuple[float, Any] | None = None

    def close(self) -> None:
        self._container.close()

    def seek(self, time_s: float) -> None:
        """Position just before ``time_s`` (at the preceding keyframe); decoding then moves forward."""
        self._pending = None
        if time_s > 0:
            self._container.seek(
                max(0, int(time_s / self._time_base) - 1), stream=self._stream, backward=True, any_frame=False
            )
        else:
            self._container.seek(0, stream=self._stream, backward=True)
        self._frames = self._decode()

    def _decode(self) -> Iterator[tuple[float, Any]]:
        try:
            for frame in self._container.decode(self._stream):
                if frame.pts is None:
                    continue
                yield frame.pts * self._time_base, frame
        except Exception as exc:
            raise DatasetError(f"{self.path}: video decoding failed ({type(exc).__name__}: {exc})") from exc

    def read_at(self, time_s: float) -> np.ndarray:
        """The frame shown at ``time_s`` (HxWx3 uint8); times must be requested in increasing order."""
        if self._frames is None:
            self.seek(time_s)
        assert self._frames is not None
        while True:
            if self._pending is None:
                try:
                    self._pending = next(self._frames)
                except StopIteration:
                    raise DatasetError(
                        f"{self.path}: video ends before t={time_s:.4f}s "
                        "(truncated or shorter than the episode)"
                    ) from None
            frame_time, frame = self._pending
            if frame_time < time_s - self.tolerance_s:
                self._pending = None
                continue
            if abs(frame_time - time_s) > self.tolerance_s:
                raise DatasetError(
                    f"{self.path}: no frame within {self.tolerance_s:.2e}s of t={time_s:.4f}s "
                    f"(next frame at {frame_time:.4f}s)"
                )
            self._pending = None
            return frame.to_ndarray(format="rgb24")


# --------------------------------------------------------------------------------------------------
# Dataset and episode
# --------------------------------------------------------------------------------------------------


def _decode_image_cell(cell: Any, where: str) -> np.ndarray:
    import cv2

    if isinstance(cell, dict):
        data = cell.get("bytes")
        if data is None and cell.get("path"):
            data = Path(cell["path"]).read_bytes()
    else:
        data = cell
    if not isinstance(data, (bytes, bytearray)):
        raise DatasetError(f"{where}: expected encoded image bytes, got {type(data).__name__}")
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{where}: image bytes could not be decoded")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def column_to_numpy(column: Any, key: str, where: str) -> np.ndarray:
    """A parquet column (scalar, fixed-size list, or nested list) as a dense numpy array."""
    import pyarrow as pa

    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    depth = 0
    values = column
    shape_tail: list[int] = []
    while (
        pa.types.is_list(values.type)
        or pa.types.is_fixed_size_list(values.type)
        or pa.types.is_large_list(values.type)
    ):
        if values.null_count:
            raise DatasetError(f"{where}: column {key!r} has null entries")
        if pa.types.is_fixed_size_list(values.type):
            width = values.type.list_size
            values = values.flatten()
        else:
            offsets = np.asarray(values.offsets)
            lengths = np.diff(offsets)
            if len(lengths) and not np.all(lengths == lengths[0]):
                raise DatasetError(f"{where}: column {key!r} has rows of different lengths")
            width = int(lengths[0]) if len(lengths) else 0
            values = values.flatten()
        shape_tail.append(width)
        depth += 1
    array = values.to_numpy(zero_copy_only=False)
    return array.reshape(len(column), *shape_tail)


@dataclass
class VideoRef:
    path: Path
    from_timestamp: float


class Episode:
    """One episode: tabular columns read eagerly (they are small), images decoded lazily."""

    def __init__(self, dataset: LeRobotDataset, index: int, meta: Mapping[str, Any]):
        self.dataset = dataset
        self.index = index
        self.meta = dict(meta)
        self.length = int(meta["length"])
        self._table = dataset._read_episode_table(index, self.meta)
        self.timestamps = self._numeric("timestamp").astype(np.float64).reshape(-1)
        self.frame_indices = self._numeric("frame_index").astype(np.int64).reshape(-1)
        task_index = (
            self._numeric("task_index").astype(np.int64).reshape(-1)
            if "task_index" in (self._table.column_names)
            else np.zeros(self.length, dtype=np.int64)
        )
        self.task_indices = task_index
        tasks = meta.get("tasks")
        if isinstance(tasks, str):
            tasks = [tasks]
        if tasks:
            self.tasks = [str(t) for t in tasks]
        else:
            self.tasks = [dataset.tasks.get(int(i), "") for i in dict.fromkeys(task_index.tolist())]
        # The task of the first frame is the episode's instruction.
        first = int(task_index[0]) if self.length else 0
        self.task: str = dataset.tasks.get(first, self.tasks[0] if self.tasks else "")
        fmap = dataset.feature_map
        self.state = self._numeric(fmap.state).astype(np.float32) if fmap.state else None
        self.actions = self._numeric(fmap.action).astype(np.float32) if fmap.action else None

    def __repr__(self) -> str:
        return f"Episode(index={self.index}, length={self.length}, task={self.task!r})"

    @property
    def columns(self) -> list[str]:
        return list(self._table.column_names)

    def _numeric(self, key: str) -> np.ndarray:
        if key not in self._table.column_names:
            raise DatasetError(f"{self.dataset._data_file(self.index, self.meta)}: column {key!r} missing")
        return column_to_numpy(
            self._table.column(key), key, str(self.dataset._data_file(self.index, self.meta))
        )

    def column(self, key: str) -> np.ndarray:
        """Any non-visual column of this episode as a numpy array (T, ...)."""
        if key in self.dataset.features and is_visual_feature(self.dataset.features[key]):
            raise DatasetError(f"column {key!r} is an image/video feature; use frames() to decode it")
        return self._numeric(key)

    def video_ref(self, key: str) -> VideoRef:
        return self.dataset.video_ref(self.index, self.meta, key)

    def _visual_sources(self, keys: list[str]) -> dict[str, Any]:
        sources: dict[str, Any] = {}
        for key in keys:
            dtype = self.dataset.features[key]["dtype"]
            if dtype == "video":
                sources[key] = self.video_ref(key)
            else:  # images stored in the parquet file
                sources[key] = self.dataset._read_episode_table(self.index, self.meta, columns=[key]).column(
                    key
                )
        return sources

    def frames(
        self,
        *,
        start: int = 0,
        stop: int | None = None,
        decode: bool = True,
        tolerance_s: float | None = None,
        streams: Collection[str] | None = None,
    ) -> Iterator[dict[str, Any]]:
        """Frames ``start..stop-1`` in order, one at a time.

        Each frame is ``{"index", "timestamp", "task", "state", "action", "cameras": {camera: HxWx3 uint8},
        "tactile": {view: HxWx3 uint8}, "data": {column: value}}``; with ``decode=False`` images are skipped,
        with ``streams`` (camera and tactile view names) only those are decoded.
        """
        stop = self.length if stop is None else min(stop, self.length)
        if not 0 <= start <= stop:
            raise IndexError(f"episode {self.index}: frame range {start}:{stop} outside 0:{self.length}")
        fmap = self.dataset.feature_map
        keys = fmap.visual_keys() if decode else []
        if streams is not None:
            named = {**fmap.cameras, **fmap.tactile}
            unknown = sorted(set(streams) - set(named))
            if unknown:
                raise KeyError(f"episode {self.index}: streams {unknown} not in the dataset "
                               f"(cameras {sorted(fmap.cameras)}, tactile {sorted(fmap.tactile)})")
            wanted = {named[n] for n in streams}
            keys = [k for k in keys if k in wanted]
        sources = self._visual_sources(keys)
        readers: dict[str, VideoStreamReader] = {}
        try:
            for key, source in sources.items():
                if isinstance(source, VideoRef):
                    reader = VideoStreamReader(source.path, tolerance_s)
                    reader.seek(source.from_timestamp + float(self.timestamps[start]) if self.length else 0.0)
                    readers[key] = reader
            extra = [c for c in self._table.column_names if c not in keys]
            for i in range(start, stop):
                images: dict[str, np.ndarray] = {}
                for key, source in sources.items():
                    if isinstance(source, VideoRef):
                        images[key] = readers[key].read_at(source.from_timestamp + float(self.timestamps[i]))
                    else:
                        images[key] = _decode_image_cell(source[i].as_py(), f"{key} frame {i}")
                yield self._frame_dict(i, images, extra)
        finally:
            for reader in readers.values():
                reader.close()

    def frame(self, i: int, *, tolerance_s: float | None = None) -> dict[str, Any]:
        """One frame by index (seeks to the preceding keyframe of every video)."""
        if not 0 <= i < self.length:
            raise IndexError(f"episode {self.index}: frame {i} outside 0:{self.length}")
        return next(self.frames(start=i, stop=i + 1, tolerance_s=tolerance_s))

    def _frame_dict(self, i: int, images: dict[str, np.ndarray], extra: list[str]) -> dict[str, Any]:
        fmap = self.dataset.feature_map
        data = {}
        for column in extra:
            if column in self.dataset.features and is_visual_feature(self.dataset.features[column]):
                continue
            data[column] = self._cached_column(column)[i]
        return {
            "index": i,
            "timestamp": float(self.timestamps[i]),
            "task": self.dataset.tasks.get(int(self.task_indices[i]), self.task),
            "state": None if self.state is None else self.state[i],
            "action": None if self.actions is None else self.actions[i],
            "cameras": {name: images[key] for name, key in fmap.cameras.items() if key in images},
            "tactile": {view: images[key] for view, key in fmap.tactile.items() if key in images},
            "data": data,
        }

    def _cached_column(self, column: str) -> np.ndarray:
        cache = self.__dict__.setdefault("_column_cache", {})
        if column not in cache:
            cache[column] = self._numeric(column)
        return cache[column]


class LeRobotDataset:
    """A LeRobot dataset on disk (v3.0 or v2.1 layout)."""

    def __init__(self, root: Path | str, feature_map: FeatureMap | None = None):
        self.root = Path(root)
        info_path = self.root / INFO_PATH
        if not info_path.is_file():
            nested = find_nested_dataset_roots(self.root)
            hint = f"; datasets found nested below it: {[str(p) for p in nested]}" if nested else ""
            raise DatasetError(f"{self.root}: not a LeRobot dataset root ({INFO_PATH} missing){hint}")
        # One published state: a recorder replaces meta/ whole (a directory swap) at each episode's
        # commit, so a reader that read info.json before a swap and the episode rows after it would
        # see totals that disagree. The metadata is read again until meta/ stayed the same directory,
        # unchanged, from the first read to the last.
        for attempt in range(META_READ_ATTEMPTS):
            before = _meta_identity(self.root)
            try:
                self._read_metadata(info_path, feature_map)
            except DatasetError:
                if attempt + 1 < META_READ_ATTEMPTS and _meta_identity(self.root) != before:
                    continue  # a file vanished or changed under us: the next state is whole
                raise
            if _meta_identity(self.root) == before:
                break
        else:
            raise DatasetError(f"{info_path.parent}: changed {META_READ_ATTEMPTS} times while it was read")

    def _read_metadata(self, info_path: Path, feature_map: FeatureMap | None) -> None:
        """info.json, the tasks, the episode rows and stats.json, as one state (see __init__)."""
        self.info: dict[str, Any] = _load_json(info_path)
        self.version = dataset_version(self.info, info_path)
        fps = self.info.get("fps")
        if not isinstance(fps, (int, float)) or fps <= 0:
            raise DatasetError(f"{info_path}: field 'fps' must be a positive number, got {fps!r}")
        self.fps = float(fps)
        features = self.info.get("features")
        if not isinstance(features, dict) or not features:
            raise DatasetError(f"{info_path}: field 'features' must be a non-empty mapping")
        self.features: dict[str, dict[str, Any]] = features
        for key in ("data_path",):
            if not isinstance(self.info.get(key), str):
                raise DatasetError(f"{info_path}: field {key!r} missing")
        if self.video_keys and not isinstance(self.info.get("video_path"), str):
            raise DatasetError(f"{info_path}: video features {self.video_keys} but no 'video_path' template")
        self.chunks_size = int(self.info.get("chunks_size", 1000))
        self.feature_map = feature_map if feature_map is not None else FeatureMap.guess(features)
        self.tasks: dict[int, str] = self._load_tasks()
        self._episode_meta: dict[int, dict[str, Any]] = self._load_episode_meta()
        self.episodes: list[int] = sorted(self._episode_meta)
        stats_path = self.root / STATS_PATH
        self._stats_json: Any = _load_json(stats_path) if stats_path.is_file() else None

    def __repr__(self) -> str:
        return f"LeRobotDataset({str(self.root)!r}, version={self.version}, episodes={len(self.episodes)})"

    @property
    def is_legacy(self) -> bool:
        return self.version != "v3.0"

    @property
    def video_keys(self) -> list[str]:
        return [k for k, spec in self.features.items() if spec.get("dtype") == "video"]

    @property
    def image_keys(self) -> list[str]:
        return [k for k, spec in self.features.items() if spec.get("dtype") == "image"]

    @property
    def num_frames(self) -> int:
        return sum(int(m["length"]) for m in self._episode_meta.values())

    def episode_meta(self, index: int) -> dict[str, Any]:
        if index not in self._episode_meta:
            raise KeyError(f"{self.root}: no episode {index}; episodes are {self.episodes[:10]}...")
        return dict(self._episode_meta[index])

    def episode(self, index: int) -> Episode:
        return Episode(self, index, self.episode_meta(index))

    def load_stats(self) -> dict[str, dict[str, np.ndarray]] | None:
        """meta/stats.json as read with the rest of the metadata (None: the dataset has none)."""
        raw = self._stats_json
        if raw is None:
            return None
        if not isinstance(raw, dict):
            raise DatasetError(f"{self.root / STATS_PATH}: expected a JSON object of per-feature statistics, "
                               f"got {type(raw).__name__}")
        return {
            key: {name: np.asarray(value, dtype=np.float64) for name, value in stats.items()}
            for key, stats in raw.items()
            if isinstance(stats, dict)
        }

    # -- metadata ------------------------------------------------------------------------------------

    def _load_tasks(self) -> dict[int, str]:
        if self.is_legacy:
            rows = load_jsonl(self.root / LEGACY_TASKS_PATH)
            try:
                return {int(r["task_index"]): str(r["task"]) for r in rows}
            except KeyError as exc:
                raise DatasetError(f"{self.root / LEGACY_TASKS_PATH}: row without field {exc}") from None
        import pyarrow.parquet as pq

        path = self.root / TASKS_PARQUET_PATH
        if not path.is_file():
            raise DatasetError(f"{path}: file not found")
        table = pq.read_table(path)
        if "task_index" not in table.column_names:
            raise DatasetError(f"{path}: column 'task_index' missing")
        # pandas writes the task strings as the index column ('task' or '__index_level_0__').
        name_column = next((c for c in ("task", "__index_level_0__") if c in table.column_names), None)
        if name_column is None:
            raise DatasetError(f"{path}: no 'task' column holding the task strings")
        names = table.column(name_column).to_pylist()
        indices = table.column("task_index").to_pylist()
        return {int(i): str(t) for i, t in zip(indices, names, strict=True)}

    def _load_episode_meta(self) -> dict[int, dict[str, Any]]:
        if self.is_legacy:
            rows = load_jsonl(self.root / LEGACY_EPISODES_PATH)
            episodes = {}
            for row in rows:
                if "episode_index" not in row or "length" not in row:
                    raise DatasetError(
                        f"{self.root / LEGACY_EPISODES_PATH}: rows need episode_index and length"
                    )
                episodes[int(row["episode_index"])] = row
            return episodes
        import pyarrow.parquet as pq

        files = sorted((self.root / EPISODES_DIR).glob("*/*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / EPISODES_DIR}: no episode metadata parquet files")
        episodes: dict[int, dict[str, Any]] = {}
        required = ("episode_index", "length", "data/chunk_index", "data/file_index", "dataset_from_index")
        for path in files:
            try:
                schema = pq.read_schema(path)
                columns = [c for c in schema.names if not c.startswith("stats/")]
                table = pq.read_table(path, columns=columns)
            except Exception as exc:
                raise DatasetError(f"{path}: cannot read episode metadata ({exc})") from exc
            missing = [c for c in required if c not in table.column_names]
            if missing:
                raise DatasetError(f"{path}: episode metadata columns missing: {missing}")
            for row in table.to_pylist():
                episodes[int(row["episode_index"])] = row
        return episodes

    # -- file locations ------------------------------------------------------------------------------

    def _data_file(self, index: int, meta: Mapping[str, Any]) -> Path:
        template = self.info["data_path"]
        if self.is_legacy:
            rel = template.format(episode_chunk=index // self.chunks_size, episode_index=index)
        else:
            rel = template.format(
                chunk_index=int(meta["data/chunk_index"]), file_index=int(meta["data/file_index"])
            )
        return self.root / rel

    def video_ref(self, index: int, meta: Mapping[str, Any], key: str) -> VideoRef:
        if key not in self.video_keys:
            raise DatasetError(f"{key!r} is not a video feature of {self.root}")
        template = self.info["video_path"]
        if self.is_legacy:
            rel = template.format(episode_chunk=index // self.chunks_size, episode_index=index, video_key=key)
            return VideoRef(self.root / rel, 0.0)
        try:
            chunk = int(meta[f"videos/{key}/chunk_index"])
            file = int(meta[f"videos/{key}/file_index"])
            start = float(meta[f"videos/{key}/from_timestamp"])
        except KeyError as exc:
            raise DatasetError(f"{self.root / EPISODES_DIR}: episode {index} has no column {exc}") from None
        rel = template.format(video_key=key, chunk_index=chunk, file_index=file)
        return VideoRef(self.root / rel, start)

    def video_path(self, index: int, key: str) -> Path:
        return self.video_ref(index, self.episode_meta(index), key).path

    def _read_episode_table(self, index: int, meta: Mapping[str, Any], columns: list[str] | None = None):
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        path = self._data_file(index, meta)
        if not path.is_file():
            raise DatasetError(f"{path}: data file of episode {index} not found")
        if columns is None:
            schema = pq.read_schema(path)
            visual = {k for k in self.features if is_visual_feature(self.features[k])}
            columns = [c for c in schema.names if c not in visual and not c.startswith("__")]
        wanted = [*columns, "episode_index"]
        if "frame_index" in self.features:
            wanted.append("frame_index")
        try:
            table = pq.read_table(path, columns=list(dict.fromkeys(wanted)))
        except Exception as exc:
            raise DatasetError(f"{path}: cannot read data parquet ({exc})") from exc
        if not self.is_legacy:
            table = table.filter(pc.equal(table.column("episode_index"), index))
        if table.num_rows != int(meta["length"]):
            raise DatasetError(
                f"{path}: episode {index} has {table.num_rows} rows, "
                f"its metadata says length {meta['length']}"
            )
        if "frame_index" in table.column_names:
            order = np.argsort(np.asarray(table.column("frame_index")), kind="stable")
            if not np.all(order == np.arange(len(order))):
                table = table.take(order)
        return table


def open_dataset(root: Path | str, feature_map: FeatureMap | None = None) -> LeRobotDataset:
    """Open a LeRobot dataset root (v3.0 or v2.1)."""
    return LeRobotDataset(root, feature_map=feature_map)
