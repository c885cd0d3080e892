"""n0-check's video checks: decode every frame of a stream, its keyframe spacing and per-episode
spans, and the tactile invariants (native resolution, no padding; a static contact-free baseline
at each episode's start)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from episodes.dataset import LeRobotDataset


class TactileReference:
    """A contact-free tactile frame, and how far later frames have moved from it. n0-check's
    baseline test and ALTER's contact signal (training.stages) are this one test.

    Frames are compared after a 5x5 mean: lossy encoding leaves scattered pixel errors around fine
    gel texture (LeRobot's h264 at crf 30, keyframes every 2 frames: 0.6 % of the pixels of a still
    gel off by more than 25), which the mean spreads out; a touch moves a contiguous patch, which it
    keeps. A frame differs when its mean change exceeds `MAX_MEAN` grey levels or more than
    `MAX_CHANGED` of its pixels changed by more than `LEVEL`."""

    BLUR, LEVEL, MAX_MEAN, MAX_CHANGED = 5, 25, 3.0, 0.002

    def __init__(self, frame: np.ndarray) -> None:
        self._reference = self._smooth(frame)

    def _smooth(self, frame: np.ndarray) -> np.ndarray:
        return cv2.blur(np.asarray(frame, np.float32), (self.BLUR, self.BLUR))

    def change(self, frame: np.ndarray) -> tuple[float, float]:
        """(mean |difference|, the fraction of pixels changed by more than LEVEL)."""
        diff = np.abs(self._smooth(frame) - self._reference)
        return float(diff.mean()), float(np.mean(diff > self.LEVEL))

    def differs(self, frame: np.ndarray) -> bool:
        mean, changed = self.change(frame)
        return mean > self.MAX_MEAN or changed > self.MAX_CHANGED

# add(code, message, episode, file): how a check reports a violation
Report = Callable[..., None]


@dataclass
class VideoScan:
    frame_times: list[float]
    max_gop: int
    kept: dict[int, np.ndarray]
    error: str | None
    shape: tuple[int, ...] | None


def scan_video(path: Path, keep: set[int] | None = None) -> VideoScan:
    """Decode every frame; keep decoded frames whose decode position is in ``keep``."""
    import av

    keep = keep or set()
    times: list[float] = []
    kept: dict[int, np.ndarray] = {}
    gaps: list[int] = []
    since_key: int | None = None
    shape = None
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            time_base = float(stream.time_base)
            for packet in container.demux(stream):
                if packet.size == 0:
                    continue
                if packet.is_keyframe:
                    if since_key is not None:
                        gaps.append(since_key)
                    since_key = 1
                elif since_key is None:
                    since_key = 10**9  # stream does not start on a keyframe: nothing before it decodes
                else:
                    since_key += 1
                for frame in packet.decode():
                    if len(times) in keep:
                        kept[len(times)] = frame.to_ndarray(format="rgb24")
                    elif shape is None:
                        shape = (frame.height, frame.width, 3)
                    times.append(float(frame.pts * time_base) if frame.pts is not None else math.nan)
            for frame in stream.codec_context.decode(None):
                if len(times) in keep:
                    kept[len(times)] = frame.to_ndarray(format="rgb24")
                times.append(float(frame.pts * time_base) if frame.pts is not None else math.nan)
        error = None
    except Exception as exc:
        error = f"{type(exc).__name__}: {exc}"
    if since_key is not None:
        gaps.append(since_key)
    if kept and shape is None:
        shape = next(iter(kept.values())).shape
    return VideoScan(times, max(gaps) if gaps else 0, kept, error, shape)


def padded_border(frames: np.ndarray, tolerance: int = 3) -> dict[str, int]:
    """Number of constant lines (identical in every frame, one value per channel) along each edge."""

    def constant(line: np.ndarray) -> bool:  # line: (S, L, 3)
        flat = line.reshape(-1, 3).astype(np.int16)
        return bool(np.all(flat.max(axis=0) - flat.min(axis=0) <= tolerance))

    h, w = frames.shape[1:3]
    sides = {
        "top": lambda i: frames[:, i, :, :],
        "bottom": lambda i: frames[:, h - 1 - i, :, :],
        "left": lambda i: frames[:, :, i, :],
        "right": lambda i: frames[:, :, w - 1 - i, :],
    }
    result = {}
    for side, line in sides.items():
        limit = h if side in ("top", "bottom") else w
        count = 0
        while count < limit // 2 and constant(line(count)):
            count += 1
        result[side] = count
    return result


def check_video_file(add: Report, ds: LeRobotDataset, key: str, path: Path,
                     members: list[tuple[int, float, int]], is_tactile: bool, baseline_frames: int,
                     max_gop: int, baseline_s: float) -> None:
    """One video file holding ``members`` (episode, from_timestamp, length): it decodes, its
    keyframes are at most ``max_gop`` apart, its frames have the declared shape and each episode's
    span holds its frames; a tactile stream is stored unpadded and starts on a static baseline."""
    fps = ds.fps
    if not path.is_file():
        for index, _, _ in members:
            add("corrupt_video", f"video file for {key} is missing", index, path)
        return
    # Positions of the frames the tactile checks need, assuming frames are stored in order.
    keep: set[int] = set()
    offset = 0
    for _, _, length in sorted(members, key=lambda m: m[1]):
        if is_tactile:
            keep.update(range(offset, offset + min(baseline_frames, length)))
            keep.update(range(offset, offset + length, max(1, length // 16)))
        offset += length
    scan = scan_video(path, keep)
    if scan.error is not None:
        add(
            "corrupt_video",
            f"{key}: video does not decode ({scan.error}) after {len(scan.frame_times)} frames",
            members[0][0],
            path,
        )
        return
    if scan.max_gop > max_gop:
        add(
            "gop_too_large",
            f"{key}: keyframes up to {scan.max_gop} frames apart (max {max_gop})",
            members[0][0],
            path,
        )
    expected_shape = ds.features[key].get("shape")
    if scan.shape is not None and expected_shape and list(scan.shape) != list(expected_shape):
        add(
            "invalid_metadata",
            f"{key}: frames are {list(scan.shape)}, info.json declares {list(expected_shape)}",
            members[0][0],
            path,
        )
    times = np.asarray(scan.frame_times)
    half = 0.5 / fps
    offset = 0
    for index, start, length in sorted(members, key=lambda m: m[1]):
        count = int(np.sum((times >= start - half) & (times < start + length / fps - half)))
        if count != length:
            add(
                "corrupt_video",
                f"{key}: {count} frames in [{start:.3f}s, {start + length / fps:.3f}s), "
                f"the episode has {length} (truncated or misaligned video)",
                index,
                path,
            )
        elif is_tactile:
            frames = [scan.kept[i] for i in range(offset, offset + length) if i in scan.kept]
            check_tactile(add, fps, key, index, path, frames[: min(baseline_frames, length)], frames,
                          length, baseline_frames, baseline_s)
        offset += length

def check_tactile(add: Report, fps: int, key: str, index: int, path: Path, baseline: list[np.ndarray],
                  sampled: list[np.ndarray], length: int, baseline_frames: int, baseline_s: float) -> None:
    """An episode's tactile frames: no padded border, and a contact-free static first ``baseline_s``."""
    stack = np.stack(sampled)
    border = padded_border(stack)
    padded = {side: n for side, n in border.items() if n >= 2}
    if padded:
        edge_values = []
        for side, n in padded.items():
            region = {
                "top": stack[:, :n],
                "bottom": stack[:, -n:],
                "left": stack[:, :, :n],
                "right": stack[:, :, -n:],
            }[side]
            edge_values.append(int(region.max()))
        kind = "black" if max(edge_values) <= 16 else "constant"
        height, width = stack.shape[1:3]
        add(
            "tactile_padded",
            f"{key}: {kind} borders of {padded} pixels in every frame: the stream was "
            f"padded to {height}x{width} instead of stored at native resolution",
            index,
            path,
        )
    if length < baseline_frames:
        add(
            "missing_baseline",
            f"{key}: episode is {length} frames, shorter than the {baseline_s}s baseline period",
            index,
            path,
        )
        return
    reference = TactileReference(baseline[0])
    for j, frame in enumerate(baseline[1:], start=1):
        if reference.differs(frame):
            mean, changed = reference.change(frame)
            add(
                "missing_baseline",
                f"{key}: frame {j} ({j / fps:.2f}s) differs from frame 0 "
                f"(mean |diff| {mean:.1f}, {changed:.1%} of pixels changed > {reference.LEVEL}, "
                f"{reference.BLUR}x{reference.BLUR} means): no static "
                f"contact-free {baseline_s}s baseline at the episode start",
                index,
                path,
            )
            return
