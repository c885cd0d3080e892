"""What the recorder writes files with: the video encoder choice, video writers on a background
thread, atomic file moves, directory swaps and JSON, the tasks table, and the directory lock."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import queue
import shutil
import threading
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from episodes.layout import MAX_GOP
from episodes.stats import ImageStats


class RecorderError(RuntimeError):
    """The recorder was used out of order or given data that does not match its configuration."""


class EpisodeLostError(RecorderError):
    """The episode being recorded could not be written (e.g. the disk is full); it was discarded and the
    dataset is as it was before the episode started."""


class EpisodeKeptWarning(UserWarning):
    """The episode was committed (it is in the dataset), but a step after its commit point failed
    (cleaning up, making the commit durable)."""


@dataclass(frozen=True)
class EncoderSpec:
    codec: str
    pix_fmt: str
    options: dict[str, str]
    lossless: bool


def has_encoder(name: str) -> bool:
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
        if not has_encoder(codec):
            raise RecorderError(f"{kind} codec {codec!r}: no such encoder in this PyAV build")
        return chosen[0]
    for spec in candidates:
        if has_encoder(spec.codec):
            return spec
    raise RecorderError(
        f"no {kind} video encoder available in this PyAV build; tried {[c.codec for c in candidates]}"
    )



class VideoWriter:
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
        self.frames = 0
        self.stats = ImageStats()
        self.closed = False
        # We own the file: PyAV opens a path itself only when writing the header and, when that
        # fails (a full disk), never closes it, so a deleted file's space stays taken until exit.
        self._file = open(path, "wb")  # noqa: SIM115 - closed by close() or discard()
        try:
            self.container = av.open(self._file, "w", format="mp4")
            self.stream = self.container.add_stream(spec.codec, rate=fps)
            self.stream.width = width
            self.stream.height = height
            self.stream.pix_fmt = spec.pix_fmt
            self.stream.options = dict(spec.options)
            self.stream.codec_context.gop_size = int(spec.options["g"])
        except BaseException:
            self.discard()
            raise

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
        """Flush the encoder and write the trailer; the file is closed even when that fails."""
        if self.closed:
            return
        self.closed = True
        try:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
        except BaseException:
            with contextlib.suppress(Exception):
                self._file.close()
            raise
        self._file.close()

    def discard(self) -> None:
        """Close the file without caring whether the stream is complete (it is deleted next)."""
        if self.closed:
            return
        self.closed = True
        with contextlib.suppress(Exception):  # a broken stream (a full disk) is expected here
            if hasattr(self, "container"):
                self.container.close()
        with contextlib.suppress(Exception):
            self._file.close()


class EncodeWorker:
    """Encodes frames on a background thread so ``add_frame`` does not block the control loop."""

    def __init__(self, writers: dict[str, VideoWriter], max_queue: int):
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

    def _stop(self) -> None:
        if self.thread.is_alive():
            self.queue.put(None)
            self.thread.join()

    def finish(self) -> None:
        """Encode what is queued and close every file; raises if any frame or file failed, after
        closing all of them (an open file would keep a deleted file's space taken)."""
        self._stop()
        failure = self.error
        for writer in self.writers.values():
            try:
                if failure is None:
                    writer.close()
                else:
                    writer.discard()
            except BaseException as exc:
                failure = exc
        if failure is not None:
            raise RecorderError(f"video encoding failed: {failure}") from failure

    def abandon(self) -> None:
        self._stop()
        for writer in self.writers.values():
            writer.discard()


def fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every platform can open directories
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def replace_into(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    fsync_file(src)
    os.replace(src, dst)
    fsync_dir(dst.parent)


def write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` to ``path`` and fsync it; a failed write removes the partial file."""
    try:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(payload, f, indent=4)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        with contextlib.suppress(OSError):
            path.unlink()
        raise


def write_json_atomic(path: Path, payload: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.parent.mkdir(parents=True, exist_ok=True)
    write_json(tmp, payload)
    try:
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


def link_tree(src: Path, dst: Path, skip: set[Path]) -> None:
    """Recreate the tree ``src`` at ``dst`` with hard links (no data copied, so no space needed), leaving
    out the files in ``skip`` (relative to ``src``); a file that cannot be linked is copied."""
    for path in sorted(src.rglob("*")):
        rel = path.relative_to(src)
        target = dst / rel
        if path.is_dir():
            target.mkdir(parents=True, exist_ok=True)
            continue
        if rel in skip:
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(path, target)
        except OSError:  # a filesystem without hard links (FAT, some network mounts)
            shutil.copy2(path, target)


def fsync_tree(root: Path) -> None:
    """fsync every directory under ``root`` (deepest first) and ``root``: the entries are durable."""
    for path in sorted((p for p in root.rglob("*") if p.is_dir()), key=lambda p: len(p.parts), reverse=True):
        fsync_dir(path)
    fsync_dir(root)


# errno values saying "this filesystem or kernel cannot swap two paths", not "this swap failed".
_NO_EXCHANGE = {errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV, errno.EPERM}
_RENAME_EXCHANGE = 2  # linux/fs.h


class ExchangeUnsupported(OSError):
    """``exchange_paths`` is not available here (not Linux, an old kernel, or a filesystem without it)."""


def exchange_paths(a: Path, b: Path) -> None:
    """Swap the directory entries ``a`` and ``b`` in one atomic step (Linux ``renameat2`` with
    ``RENAME_EXCHANGE``): every reader sees either the old or the new tree, never a mix or nothing."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        raise ExchangeUnsupported(errno.ENOSYS, "renameat2 is not available") from None
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd = -100
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE) != 0:
        code = ctypes.get_errno()
        kind = ExchangeUnsupported if code in _NO_EXCHANGE else OSError
        raise kind(code, os.strerror(code), str(a), None, str(b))


def tasks_table(tasks: list[str]):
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




class DirectoryLock:
    """An exclusive advisory lock on ``root`` (a lock file), so two recorders never write one dataset."""

    FILE = ".recorder.lock"

    def __init__(self, root: Path) -> None:
        self.root = root
        self._fd: int | None = None
        try:
            import fcntl
        except ImportError:  # pragma: no cover - no advisory locks on this platform
            return
        fd = os.open(root / self.FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RecorderError(f"{root}: another recorder is writing to this dataset") from None
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                (self.root / self.FILE).unlink()
            os.close(self._fd)
            self._fd = None
