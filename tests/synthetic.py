"""Synthetic LeRobot episodes for tests and replay: scripted smooth end-effector motion in the 32-d
canonical container, camera frames that follow the pose, tactile frames with a static baseline period
followed by contact blobs.

``write_synthetic_dataset`` records v3.0 datasets through :class:`episodes.recorder.EpisodeRecorder`;
``write_v21_dataset`` writes the older v2.1 layout directly (one parquet and one mp4 per episode).
Fault switches (millimetre units, delta actions, padded tactile, no baseline) produce datasets that
``n0-check`` must reject.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from episodes.layout import DEFAULT_COLUMNS
from episodes.recorder import EpisodeRecorder
from episodes.stats import feature_stats
from kinematics.relative import to_relative
from kinematics.se3 import rot6d_from_matrix

TACTILE_VIEW_ORDER = ("left_wrist_left", "left_wrist_right", "right_wrist_left", "right_wrist_right")
ARM_BASE_XYZ = (np.array([0.45, 0.10, 0.30]), np.array([0.45, -0.10, 0.30]))


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_GRIPPER_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z axis pointing at the table


@dataclass
class SyntheticConfig:
    fps: int = 30
    length: int = 40
    dual_arm: bool = False
    tactile_views: int = 2
    camera_size: tuple[int, int] = (64, 64)
    tactile_size: tuple[int, int] = (32, 40)
    baseline_s: float = 0.6
    chunk_horizon: int = 10
    chunk_every: int = 10
    units: str = "m"  # "mm" writes positions scaled by 1000 (a fault)
    actions: str = "absolute"  # "delta" writes frame-to-frame differences (a fault)
    pad_tactile: int = 0  # rows/cols of black padding around each tactile frame (a fault)
    intervention_frames: tuple[int, int] | None = None  # [start, stop) of a human correction

    @property
    def cameras(self) -> dict[str, tuple[int, int]]:
        names = ["base_0_rgb", "left_wrist_0_rgb"] + (["right_wrist_0_rgb"] if self.dual_arm else [])
        return {name: self.camera_size for name in names}

    @property
    def tactile(self) -> dict[str, tuple[int, int]]:
        h, w = self.tactile_size
        size = (h + 2 * self.pad_tactile, w + 2 * self.pad_tactile)
        return {view: size for view in TACTILE_VIEW_ORDER[: self.tactile_views]}


class SyntheticEpisode:
    """Deterministic episode generator: ``frame(i)`` gives everything the recorder takes for frame i."""

    def __init__(self, config: SyntheticConfig, seed: int = 0):
        self.config = config
        self.seed = seed
        rng = np.random.default_rng(seed)
        self.phase = rng.uniform(0, 2 * np.pi)
        self.speed = rng.uniform(0.8, 1.2)
        self.textures = {
            view: self._texture(np.random.default_rng(seed * 100 + k))
            for k, view in enumerate(config.tactile)
        }
        self.blob_centres = {view: rng.uniform(0.3, 0.7, size=2) for view in config.tactile}

    def _texture(self, rng: np.random.Generator) -> np.ndarray:
        h, w = self.config.tactile_size
        noise = rng.normal(size=(h, w, 3)).astype(np.float32)
        smooth = cv2.GaussianBlur(noise, (0, 0), 2.0)
        smooth = (smooth - smooth.min()) / (np.ptp(smooth) + 1e-6)
        return (70 + 120 * smooth).astype(np.float32)

    def motion_time(self, i: int) -> float:
        """Seconds since the end of the baseline period (0 during it)."""
        return max(0.0, i / self.config.fps - self.config.baseline_s)

    def pose(self, i: int) -> np.ndarray:
        """Absolute 32-d canonical pose container at frame i (metres)."""
        t = self.motion_time(i) * self.speed
        container = np.zeros(32, dtype=np.float64)
        arms = 2 if self.config.dual_arm else 1
        for arm in range(arms):
            sign = 1.0 if arm == 0 else -1.0
            xyz = ARM_BASE_XYZ[arm] + np.array(
                [
                    0.08 * np.sin(2.0 * t + self.phase) - 0.08 * np.sin(self.phase),
                    sign * 0.06 * (1 - np.cos(1.5 * t)),
                    -0.05 * np.sin(1.0 * t),
                ]
            )
            rotation = _rot_z(0.4 * np.sin(1.2 * t) * sign) @ _GRIPPER_DOWN
            gripper = float(np.clip(t / 0.8, 0.0, 1.0))  # 0 open -> 1 closed
            slot = np.concatenate([xyz, rot6d_from_matrix(rotation), [gripper]])
            container[arm * 10 : arm * 10 + 10] = slot
        return container

    def state(self, i: int) -> np.ndarray:
        return self._units(self.pose(i))

    def action(self, i: int) -> np.ndarray:
        if self.config.actions == "delta":
            delta = self.pose(i + 1) - self.pose(i)
            for arm in range(2):
                delta[arm * 10 + 9] = self.pose(i + 1)[arm * 10 + 9]  # gripper stays absolute
            return self._units(delta)
        return self._units(self.pose(i + 1))  # commanded pose: where the arm goes next

    def _units(self, container: np.ndarray) -> np.ndarray:
        out = container.copy()
        if self.config.units == "mm":
            for arm in range(2):
                out[arm * 10 : arm * 10 + 3] *= 1000.0
        return out.astype(np.float32)

    def chunk(self, i: int) -> np.ndarray | None:
        """The chunk-relative (world_delta) chunk a server would have returned at frame i, or None."""
        if i % self.config.chunk_every:
            return None
        targets = np.stack([self.pose(i + 1 + k) for k in range(self.config.chunk_horizon)])
        return to_relative(targets, self.pose(i), "world_delta").astype(np.float32)

    def intervention(self, i: int) -> bool:
        window = self.config.intervention_frames
        return window is not None and window[0] <= i < window[1]

    def camera(self, name: str, i: int) -> np.ndarray:
        h, w = self.config.camera_size
        pose = self.pose(i)
        yy, xx = np.mgrid[0:h, 0:w]
        image = np.empty((h, w, 3), dtype=np.uint8)
        image[..., 0] = (40 + 100 * xx / w).astype(np.uint8)
        image[..., 1] = (40 + 100 * yy / h).astype(np.uint8)
        image[..., 2] = 90
        arm = 1 if name.startswith("right") else 0
        xyz = pose[arm * 10 : arm * 10 + 3]
        if name == "base_0_rgb":
            centre = (int(w * (0.5 + (xyz[1]) * 2.5)), int(h * (0.5 + (xyz[0] - 0.45) * 3.0)))
            radius = max(2, int(h * (0.08 + (xyz[2] - 0.25) * 0.5)))
        else:
            centre = (int(w * (0.5 + (xyz[0] - 0.45) * 3.0)), int(h * 0.6))
            radius = max(2, int(h * (0.25 - (xyz[2] - 0.25) * 1.5)))
        colour = (230, int(200 * (1 - pose[arm * 10 + 9])), 40)
        cv2.circle(image, centre, radius, colour, thickness=-1)
        return image

    def tactile_frame(self, view: str, i: int) -> np.ndarray:
        texture = self.textures[view]
        h, w = self.config.tactile_size
        noise = np.random.default_rng(self.seed * 100_003 + i * 7 + hash(view) % 997).integers(
            -1, 2, size=texture.shape
        )
        frame = texture + noise
        t = self.motion_time(i)
        if t > 0:
            arm = 1 if view.startswith("right") else 0
            grip = self.pose(i)[arm * 10 + 9]
            cy, cx = self.blob_centres[view] * np.array([h, w])
            yy, xx = np.mgrid[0:h, 0:w]
            sigma = 0.15 * min(h, w) + 0.1 * min(h, w) * grip
            blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * sigma**2))
            frame = frame - 60.0 * grip * blob[..., None]
        frame = np.clip(frame, 0, 255).astype(np.uint8)
        if self.config.pad_tactile:
            p = self.config.pad_tactile
            frame = np.pad(frame, ((p, p), (p, p), (0, 0)))
        return frame

    def frame(self, i: int) -> dict[str, Any]:
        return {
            "state": self.state(i),
            "action": self.action(i),
            "cameras": {name: self.camera(name, i) for name in self.config.cameras},
            "tactile": {view: self.tactile_frame(view, i) for view in self.config.tactile},
            "chunk": self.chunk(i),
            "intervention": self.intervention(i),
        }


def record_synthetic_episode(
    recorder: EpisodeRecorder,
    config: SyntheticConfig,
    seed: int,
    task: str = "pick up the sponge",
    outcome: str = "success",
    notes: str = "",
    keep_frames: bool = False,
) -> dict[str, Any]:
    """Record one synthetic episode; returns what was written (images only with ``keep_frames``)."""
    episode = SyntheticEpisode(config, seed)
    recorder.start_episode(task)
    written: dict[str, Any] = {
        "state": [],
        "action": [],
        "chunks": {},
        "intervention": [],
        "cameras": [],
        "tactile": [],
    }
    for i in range(config.length):
        frame = episode.frame(i)
        recorder.add_frame(**frame)
        written["state"].append(frame["state"])
        written["action"].append(frame["action"])
        written["intervention"].append(frame["intervention"])
        if frame["chunk"] is not None:
            written["chunks"][i] = frame["chunk"]
        if keep_frames:
            written["cameras"].append(frame["cameras"])
            written["tactile"].append(frame["tactile"])
    written["episode_index"] = recorder.end_episode(outcome, notes)
    written["state"] = np.stack(written["state"])
    written["action"] = np.stack(written["action"])
    written["intervention"] = np.asarray(written["intervention"])
    return written


def make_recorder(root: Path | str, config: SyntheticConfig, robot: str = "synthetic_arm") -> EpisodeRecorder:
    return EpisodeRecorder(
        root,
        fps=config.fps,
        cameras=config.cameras,
        tactile=config.tactile,
        state_dim=32,
        action_dim=32,
        robot=robot,
        chunk_horizon=config.chunk_horizon,
        chunk_convention="world_delta",  # what SyntheticEpisode.chunk returns
    )


def write_synthetic_dataset(
    root: Path | str,
    episodes: int = 2,
    config: SyntheticConfig | None = None,
    seed: int = 0,
    **overrides: Any,
) -> Path:
    """A small v3.0 dataset recorded through the recorder; ``overrides`` set SyntheticConfig fields."""
    config = config or SyntheticConfig(**overrides)
    with make_recorder(root, config) as recorder:
        for e in range(episodes):
            record_synthetic_episode(recorder, config, seed + e, task=f"synthetic task {e % 2}")
    return Path(root)


# --------------------------------------------------------------------------------------------------
# v2.1 layout (for reader tests) and fault injection helpers
# --------------------------------------------------------------------------------------------------


def encode_video(
    path: Path,
    frames: list[np.ndarray],
    fps: int,
    codec: str = "libx264",
    pix_fmt: str = "yuv420p",
    options: dict[str, str] | None = None,
) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = pix_fmt
        stream.options = dict(options or {})
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts = i
            frame.time_base = Fraction(1, fps)
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def decode_video(path: Path) -> list[np.ndarray]:
    import av

    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(container.streams.video[0])]


def reencode_video(path: Path, gop: int, fps: int = 30) -> None:
    """Rewrite a video in place with keyframes ``gop`` frames apart (lossless for RGB input)."""
    frames = decode_video(path)
    encode_video(
        path,
        frames,
        fps,
        "libx264rgb",
        "rgb24",
        {"qp": "0", "g": str(gop), "keyint_min": str(gop), "sc_threshold": "0"},
    )


def write_v21_dataset(
    root: Path | str,
    episodes: int = 2,
    config: SyntheticConfig | None = None,
    camera_codec: str = "libsvtav1",
    seed: int = 0,
) -> Path:
    """A LeRobot v2.1 dataset: per-episode parquet and mp4 files, jsonl metadata, LeRobot-style key names."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    config = config or SyntheticConfig()
    root = Path(root)
    camera_keys = {
        "base_0_rgb": "observation.images.cam_high",
        "left_wrist_0_rgb": "observation.images.cam_left_wrist",
    }
    tactile_keys = {
        "left_wrist_left": "observation.images.tactile_left",
        "left_wrist_right": "observation.images.tactile_right",
    }
    fps = config.fps
    features: dict[str, Any] = {
        "observation.state": {"dtype": "float32", "shape": [32], "names": None},
        "action": {"dtype": "float32", "shape": [32], "names": None},
    }
    for key, size in [(k, config.camera_size) for k in camera_keys.values()] + [
        (k, config.tactile_size) for k in tactile_keys.values()
    ]:
        codec = "av1" if key in camera_keys.values() and camera_codec == "libsvtav1" else "h264"
        features[key] = {
            "dtype": "video",
            "shape": [size[0], size[1], 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.fps": fps,
                "video.height": size[0],
                "video.width": size[1],
                "video.channels": 3,
                "video.codec": codec,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "has_audio": False,
            },
        }
    for key, dtype in DEFAULT_COLUMNS:
        features[key] = {"dtype": dtype, "shape": [1], "names": None}

    data_path = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    video_path = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    task = "stack the cups"
    total = 0
    episode_rows = []
    stats_rows = []
    for e in range(episodes):
        generator = SyntheticEpisode(config, seed + e)
        n = config.length
        state = np.stack([generator.state(i) for i in range(n)])
        action = np.stack([generator.action(i) for i in range(n)])
        table = pa.table(
            {
                "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), 32),
                "action": pa.FixedSizeListArray.from_arrays(pa.array(action.reshape(-1)), 32),
                "timestamp": pa.array((np.arange(n) / fps).astype(np.float32)),
                "frame_index": pa.array(np.arange(n, dtype=np.int64)),
                "episode_index": pa.array(np.full(n, e, dtype=np.int64)),
                "index": pa.array(np.arange(total, total + n, dtype=np.int64)),
                "task_index": pa.array(np.zeros(n, dtype=np.int64)),
            }
        )
        path = root / data_path.format(episode_chunk=0, episode_index=e)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for name, key in camera_keys.items():
            frames = [generator.camera(name, i) for i in range(n)]
            opts = {"crf": "30", "preset": "10", "g": "30"} if camera_codec == "libsvtav1" else {"g": "30"}
            encode_video(
                root / video_path.format(episode_chunk=0, video_key=key, episode_index=e),
                frames,
                fps,
                camera_codec,
                "yuv420p",
                opts,
            )
        for view, key in tactile_keys.items():
            frames = [generator.tactile_frame(view, i) for i in range(n)]
            encode_video(
                root / video_path.format(episode_chunk=0, video_key=key, episode_index=e),
                frames,
                fps,
                "libx264",
                "yuv420p",
                {"crf": "10", "g": "30"},
            )
        episode_rows.append({"episode_index": e, "tasks": [task], "length": n})
        stats_rows.append(
            {
                "episode_index": e,
                "stats": {
                    key: {name: np.asarray(v).tolist() for name, v in feature_stats(values).items()}
                    for key, values in (("observation.state", state), ("action", action))
                },
            }
        )
        total += n
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in episode_rows))
    (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(r) + "\n" for r in stats_rows))
    (meta / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": task}) + "\n")
    info = {
        "codebase_version": "v2.1",
        "robot_type": "synthetic_arm",
        "total_episodes": episodes,
        "total_frames": total,
        "total_tasks": 1,
        "total_videos": episodes * 4,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{episodes}"},
        "data_path": data_path,
        "video_path": video_path,
        "features": features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    return root
