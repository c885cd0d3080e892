"""Record deployment episodes as a LeRobot v3.0 dataset.

Per frame: state, the commanded absolute action (32-d canonical container, metres), camera frames,
tactile frames at native resolution, the predicted chunk (H x 32) on frames where one arrived, and a
human-intervention flag. Per episode: task, outcome (success / failure / aborted), notes.

Layout: one data parquet, one episodes-metadata parquet and one mp4 per video key per episode
(``file_index`` advances with each episode), which v3.0 metadata describes exactly: every episode row
points at its own files with ``from_timestamp = 0``.

Publishing, so that a reader never sees a broken dataset (docs/datasets.md, "Layout and atomicity"):
an episode is recorded into ``<root>/.staging/episode_XXXXXX/``. At ``end_episode`` the data parquet
is written there, and so is the *next* ``meta/``: every file of the live ``meta/`` hard-linked (no
space used) plus the new episode row, ``tasks.parquet`` if the task is new, ``stats.json`` and
``info.json``. The data and video files are then moved to their final names, where nothing references
them yet (readers reach data only through episode rows, and these sort after every committed file);
then the staged ``meta/`` and the live one are swapped in one ``renameat2(RENAME_EXCHANGE)``: **the
commit point**. Every instant shows either the old dataset or the new one. Nothing is written after
the commit (the swapped-out ``meta/`` is deleted), so a full disk can cost the episode being recorded
but never an earlier one, and a committed episode is never reported as lost.

Reopening writes nothing unless the metadata needs repair: it deletes data and video files no
committed row references and the leftover staging. Where the kernel or filesystem cannot swap
directories, the metadata files are replaced one by one (row, stats, info: readers can then see
stale totals for an instant, which reopening repairs) and a warning says so.

Split by job: the layout's names and the new dataset's ``info.json`` are in ``episodes.layout``, the
statistics in ``episodes.stats``, the encoders, video threads, atomic file moves and the lock in
``episodes.writing``; this module is the episode's life (create or resume, frames, publish), one
class because each of those steps reads and updates the same committed state.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from episodes.dataset import LeRobotDataset
from episodes.layout import (
    ACTION_KEY,
    CHUNK_KEY,
    CHUNK_VALID_KEY,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_PATH,
    EPISODES_DIR,
    EPISODES_PATH,
    INFO_PATH,
    INTERVENTION_KEY,
    MAX_GOP,
    OUTCOMES,
    STATE_KEY,
    STATS_PATH,
    TASKS_PARQUET_PATH,
    VIDEO_PATH,
    recorder_info,
)
from episodes.stats import aggregate_stats, feature_stats, stats_to_json
from episodes.writing import (
    DirectoryLock,
    EncoderSpec,
    EncodeWorker,
    EpisodeKeptWarning,
    EpisodeLostError,
    ExchangeUnsupported,
    RecorderError,
    VideoWriter,
    choose_encoder,
    exchange_paths,
    fsync_dir,
    fsync_file,
    fsync_tree,
    has_encoder,
    link_tree,
    replace_into,
    tasks_table,
    write_json,
)

__all__ = ["EpisodeKeptWarning", "EpisodeLostError", "EpisodeRecorder", "RecorderError"]

log = logging.getLogger(__name__)

STAGING_DIR = ".staging"
META_DIR = "meta"
EXACT_STATS_KEYS = (STATE_KEY, ACTION_KEY)  # stats over every frame, not aggregated per episode

# Called with the name of each publishing step right after it happened ("staged", "placed <file>",
# "committed", "cleaned"), so a test can pause, kill or fail the recorder at a chosen step
# (tests/test_recorder_faults.py). None outside tests.
step_hook: Callable[[str], None] | None = None


def _step(name: str) -> None:
    if step_hook is not None:
        step_hook(name)


@dataclass
class _EpisodeBuffer:
    index: int
    task: str
    staging: Path
    worker: EncodeWorker | None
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
    ``None`` is taken from the dataset, any given one must match it. A new dataset appears on disk with
    its first episode (a dataset without episodes is not one a reader can open).

    Failures: ``add_frame`` or ``end_episode`` raising ``EpisodeLostError`` / ``RecorderError`` /
    ``OSError`` (a full disk, a failed encoder) means the episode is not in the dataset and nothing of
    it is left on disk; the recorder can start the next one. A failure after an episode's commit is
    an ``EpisodeKeptWarning`` (and an entry in ``kept_with_problems``): the episode is in the dataset.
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
        self._lock = DirectoryLock(self.root)
        self._episode: _EpisodeBuffer | None = None
        self._exact_values: dict[str, list[np.ndarray]] | None = None
        self._max_queued_frames = max_queued_frames
        self._exchange = True  # swap meta/ atomically until the filesystem says it cannot
        self.kept_with_problems: dict[int, str] = {}  # episode -> what failed after its commit
        try:
            if (self.root / INFO_PATH).is_file():
                self._resume(fps, cameras, tactile, state_dim, action_dim, robot, chunk_horizon)
            else:
                self._clear_unpublished_first_episode()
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
            self._lock.release()
            raise

    # -- setup ---------------------------------------------------------------------------------------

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
        self.info: dict[str, Any] = recorder_info(
            fps, cameras, tactile, state_dim, action_dim, robot, chunk_horizon, gop,
            {"camera": camera_spec, "tactile": tactile_spec}, chunk_representation, chunk_convention)
        self._load_config()
        self.tasks: list[str] = []
        self._episode_rows: list[dict[str, Any]] = []
        self._episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        # Nothing is written yet: meta/ appears whole with the first episode's commit.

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
            if not has_encoder(spec.codec):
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
        # Opening writes nothing (a full disk must not keep a recorder from opening): it only deletes
        # what an interrupted recording left, and rewrites the metadata only when it is inconsistent.
        self._load_committed()
        self._remove_uncommitted_files()
        self._discard_staging()
        for tmp in (self.root / META_DIR).glob(".*.tmp"):  # an older recorder's interrupted JSON write
            log.warning("%s: removing %s, left by an interrupted write", self.root, tmp)
            tmp.unlink()
        if self._metadata_stale():
            log.warning("%s: info.json/stats.json do not match the committed episodes (a recording was "
                        "interrupted right after a commit); rewriting them", self.root)
            try:
                self._repair_meta()
            except OSError as exc:  # e.g. a full disk: the next episode's publish rewrites them anyway
                log.warning("%s: could not repair the metadata (%s); the next episode will", self.root, exc)

    def _clear_unpublished_first_episode(self) -> None:
        """A root without ``meta/info.json``: refuse one holding anything but what our own first episode
        leaves when killed before its commit (its data and video files, next to its staging), and
        delete that."""
        leftovers = [p for tree in ("data", "videos") for p in (self.root / tree).rglob("*")
                     if not p.is_dir()]
        ours = {Path("data/chunk-000/file-000.parquet")}
        ours |= {p.relative_to(self.root) for p in (self.root / "videos").glob("*/chunk-000/file-000.mp4")}
        foreign = [p for p in leftovers if p.relative_to(self.root) not in ours]
        staged = (self.root / STAGING_DIR).is_dir()
        if (self.root / META_DIR).exists() or foreign or (leftovers and not staged):
            raise RecorderError(f"{self.root}: has meta/ or data/ but no {INFO_PATH}; refusing to write")
        for path in leftovers:
            log.warning("%s: removing %s, left by an episode that was never committed", self.root, path)
            path.unlink()
        for tree in ("data", "videos"):
            for path in sorted((self.root / tree).rglob("*"), key=lambda p: len(p.parts), reverse=True):
                path.rmdir()
            with contextlib.suppress(FileNotFoundError):
                (self.root / tree).rmdir()
        self._discard_staging()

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

    def _exact_stats_values(self, extra: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """State and action of every committed episode (read once, then extended in memory), and
        ``extra`` (an episode being published)."""
        if self._exact_values is None:
            import pyarrow.parquet as pq

            from episodes.dataset import column_to_numpy

            self._exact_values = {key: [] for key in EXACT_STATS_KEYS}
            for row in self._episode_rows:
                path = self.root / DATA_PATH.format(
                    chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
                )
                table = pq.read_table(path, columns=list(EXACT_STATS_KEYS))
                for key in EXACT_STATS_KEYS:
                    self._exact_values[key].append(column_to_numpy(table.column(key), key, str(path)))
        parts = {key: [*values, *([extra[key]] if extra else [])]
                 for key, values in self._exact_values.items()}
        return {key: np.concatenate(values) for key, values in parts.items() if values}

    def _remove_uncommitted_files(self) -> None:
        referenced = {(r["data/chunk_index"], r["data/file_index"]) for r in self._episode_rows}
        candidates = list((self.root / "data").glob("chunk-*/file-*.parquet"))
        for key in self._encoders:
            candidates += list((self.root / "videos" / key).glob("chunk-*/file-*.mp4"))
        for path in candidates:
            chunk = int(path.parent.name.split("-")[1])
            file = int(path.stem.split("-")[1])
            if (chunk, file) not in referenced:
                log.warning("%s: removing %s, left by an episode that was never committed", self.root, path)
                path.unlink()

    def _metadata_stale(self) -> bool:
        """Whether info.json's totals or stats.json disagree with the committed rows. Our publishing
        writes them with (or, without directory swaps, after) the rows, so totals tell."""
        expected = self._next_info()
        fields = ("total_episodes", "total_frames", "total_tasks", "splits")
        if any(self.info.get(f) != expected[f] for f in fields):
            return True
        return bool(self._episode_rows) and not (self.root / STATS_PATH).is_file()

    # -- public API ----------------------------------------------------------------------------------

    @property
    def num_episodes(self) -> int:
        return len(self._episode_rows)

    @property
    def recording(self) -> bool:
        return self._episode is not None

    @property
    def episode_length(self) -> int:
        """Frames of the episode being recorded (0 when none is)."""
        return 0 if self._episode is None else self._episode.length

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
        chunk, file = divmod(index, CHUNKS_SIZE)
        writers: dict[str, VideoWriter] = {}
        try:
            staging.mkdir(parents=True)
            for key, spec in self._encoders.items():
                h, w, _ = self.info["features"][key]["shape"]
                path = staging / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writers[key] = VideoWriter(path, key, h, w, self.fps, spec)
        except BaseException:
            for writer in writers.values():  # an open file keeps its space taken after the delete
                writer.discard()
            shutil.rmtree(staging, ignore_errors=True)
            raise
        worker = EncodeWorker(writers, self._max_queued_frames) if writers else None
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
            try:
                episode.worker.put(images)
            except RecorderError as exc:  # the encoder failed (e.g. the disk is full): the episode is lost
                self._drop(episode)
                raise EpisodeLostError(
                    f"episode {episode.index} cannot be recorded ({exc}); it was discarded and the "
                    "dataset is unchanged"
                ) from exc
        episode.state.append(state_vec)
        episode.action.append(action_vec)
        episode.intervention.append(bool(intervention))
        return frame_index

    def end_episode(self, outcome: str, notes: str = "") -> int:
        """Finish the episode and publish it atomically; returns its episode index.

        Raises (``RecorderError``, ``OSError``) only when the episode did not reach the dataset, which
        is then unchanged and holds nothing of it. A failure after the commit is an
        ``EpisodeKeptWarning``: the episode is in the dataset and its index is returned.
        """
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
        episode = self._require_episode()
        if episode.length == 0:
            raise RecorderError(f"episode {episode.index} has no frames; call discard_episode instead")
        try:
            if episode.worker is not None:
                episode.worker.finish()
            pending = self._publish(episode, outcome, str(notes))
        except BaseException:
            self._drop(episode)
            raise
        self._episode = None
        self._after_commit(episode.staging, episode.index, pending)
        return episode.index

    def discard_episode(self) -> None:
        """Drop the episode being recorded; nothing of it reaches the dataset."""
        self._drop(self._require_episode())

    def _drop(self, episode: _EpisodeBuffer) -> None:
        """Forget ``episode`` and free what it holds on disk: its video files closed, its staging gone."""
        self._episode = None
        if episode.worker is not None:
            episode.worker.abandon()
        shutil.rmtree(episode.staging, ignore_errors=True)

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
            self._lock.release()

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
        start = int(sum(r["length"] for r in self._episode_rows))  # not info.json: it may await repair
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

    def _publish(self, episode: _EpisodeBuffer, outcome: str, notes: str) -> list[tuple[Path, Path]]:
        """Write the episode's files and commit it; returns what is left after the commit point."""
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
        table = pa.table(
            {
                **{k: [v] for k, v in row.items()},
                **{k: [np.asarray(v).tolist()] for k, v in stat_columns.items()},
            }
        )

        # The next meta/: what changes, in the order the file-by-file fallback replaces them (the row,
        # its commit point there, before the stats and totals that count it).
        rows, all_stats = [*self._episode_rows, row], [*self._episode_stats, stats]
        exact = self._exact_stats_values(extra={key: columns[key] for key in EXACT_STATS_KEYS})
        info = self._next_info(rows, new_tasks)
        writes: dict[str, Callable[[Path], None]] = {}
        if new_tasks != self.tasks:
            writes[_in_meta(TASKS_PARQUET_PATH)] = lambda path: pq.write_table(tasks_table(new_tasks), path)
        writes[_in_meta(EPISODES_PATH.format(chunk_index=chunk, file_index=file))] = (
            lambda path: pq.write_table(table, path))
        stats_json = self._stats_json(all_stats, exact)
        writes[_in_meta(STATS_PATH)] = lambda path: write_json(path, stats_json)
        writes[_in_meta(INFO_PATH)] = lambda path: write_json(path, info)
        media = [(staging / data_rel, data_rel)]
        media += [(w.path, w.path.relative_to(staging).as_posix()) for w in writers.values()]
        pending = self._stage_and_commit(staging, writes, media)

        # Committed: the in-memory state follows what readers now see.
        self.info = info
        self.tasks = new_tasks
        self._episode_rows.append(row)
        self._episode_stats.append(stats)
        if self._exact_values is not None:
            for key in EXACT_STATS_KEYS:
                self._exact_values[key].append(columns[key])
        return pending

    # -- publishing ----------------------------------------------------------------------------------

    def _stage_and_commit(self, staging: Path, writes: Mapping[str, Callable[[Path], None]],
                          media: list[tuple[Path, str]]) -> list[tuple[Path, Path]]:
        """Stage the next ``meta/`` in ``staging/meta`` (the live files hard-linked, ``writes`` written:
        names relative to ``meta/``), move ``media`` (staged file, dataset-relative name) to their final
        names, then commit. Raises only before the commit point, having removed the media it moved.
        Returns the metadata replaces left after the commit point (only without directory swaps)."""
        live, staged = self.root / META_DIR, staging / META_DIR
        placed: list[Path] = []
        try:
            staged.mkdir(parents=True)
            if self._exchange and live.is_dir():
                link_tree(live, staged, skip={Path(rel) for rel in writes})
            for rel, write in writes.items():
                path = staged / rel
                path.parent.mkdir(parents=True, exist_ok=True)
                write(path)
                fsync_file(path)
            fsync_tree(staged)
            _step("staged")
            # Nothing references these names until the commit: readers reach data through episode rows,
            # and the names sort after every committed file (LeRobot reads rows up to total_frames).
            for src, rel in media:
                replace_into(src, self.root / rel)
                placed.append(self.root / rel)
                _step(f"placed {rel}")
            return self._commit_meta(staged, list(writes))
        except BaseException:
            for path in placed:
                with contextlib.suppress(OSError):
                    path.unlink()
            raise

    def _commit_meta(self, staged: Path, changed: list[str]) -> list[tuple[Path, Path]]:
        """Make ``staged`` the live ``meta/`` in one step; returns nothing left to do, or, where the
        filesystem cannot swap directories, the replaces that follow the row's (the commit there)."""
        live = self.root / META_DIR
        if not live.exists():  # the first episode: meta/ appears whole
            os.rename(staged, live)
            return []
        if self._exchange:
            try:
                exchange_paths(staged, live)
                return []
            except ExchangeUnsupported as exc:
                self._exchange = False
                log.warning("%s: this filesystem cannot swap directories atomically (%s); publishing the "
                            "metadata file by file, so a reader can see stale totals for an instant",
                            self.root, exc)
        moves = [(staged / rel, live / rel) for rel in changed]
        rows = [i for i, rel in enumerate(changed) if Path(rel).parts[0] == Path(EPISODES_DIR).name]
        commit = rows[-1] + 1 if rows else 0
        for src, dst in moves[:commit]:
            replace_into(src, dst)
        return moves[commit:]

    def _after_commit(self, staging: Path, index: int, pending: list[tuple[Path, Path]]) -> None:
        """What follows an episode's commit point: never reported as the episode being lost."""
        try:
            _step("committed")
            for src, dst in pending:
                replace_into(src, dst)
            fsync_dir(self.root)  # the swap of meta/ is durable
            shutil.rmtree(staging)  # holds the swapped-out meta/ now
            _step("cleaned")
        except Exception as exc:
            shutil.rmtree(staging, ignore_errors=True)
            message = (f"{self.root}: episode {index} is in the dataset, but a step after its commit "
                       f"failed ({exc}); metadata left stale is rewritten by the next episode or reopening")
            self.kept_with_problems[index] = message
            log.warning("%s", message)
            warnings.warn(message, EpisodeKeptWarning, stacklevel=3)

    def _repair_meta(self) -> None:
        """Rewrite info.json and stats.json from the committed rows, through the same commit."""
        staging = self.root / STAGING_DIR / "repair"
        shutil.rmtree(staging, ignore_errors=True)
        info, stats_json = self._next_info(), self._stats_json()
        writes: dict[str, Callable[[Path], None]] = {}
        if stats_json is not None:
            writes[_in_meta(STATS_PATH)] = lambda path: write_json(path, stats_json)
        writes[_in_meta(INFO_PATH)] = lambda path: write_json(path, info)
        try:
            for src, dst in self._stage_and_commit(staging, writes, []):
                replace_into(src, dst)
            self.info = info
            fsync_dir(self.root)
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def _next_info(self, rows: list[dict[str, Any]] | None = None,
                   tasks: list[str] | None = None) -> dict[str, Any]:
        """info.json describing ``rows`` and ``tasks`` (default: the committed ones)."""
        rows = self._episode_rows if rows is None else rows
        tasks = self.tasks if tasks is None else tasks
        info = dict(self.info)
        info["total_episodes"] = len(rows)
        info["total_frames"] = int(sum(r["length"] for r in rows))
        info["total_tasks"] = len(tasks)
        info["splits"] = {"train": f"0:{len(rows)}"} if rows else {}
        return info

    def _stats_json(self, per_episode: list[dict[str, dict[str, np.ndarray]]] | None = None,
                    exact: dict[str, np.ndarray] | None = None) -> dict[str, Any] | None:
        """stats.json over ``per_episode`` stats and the ``exact`` state/action values (default: the
        committed episodes); None without episodes."""
        per_episode = self._episode_stats if per_episode is None else per_episode
        if not per_episode:
            return None
        keys = [k for k in per_episode[0] if all(k in s for s in per_episode)]
        dataset_stats = {k: aggregate_stats([s[k] for s in per_episode]) for k in keys}
        # The normalization inputs get exact dataset-wide quantiles, not averages of per-episode ones.
        for key, values in (self._exact_stats_values() if exact is None else exact).items():
            dataset_stats[key] = feature_stats(values)
        return stats_to_json(dataset_stats)


def _in_meta(path: str) -> str:
    """A dataset-relative path under meta/, relative to meta/."""
    return Path(path).relative_to(META_DIR).as_posix()
