"""Training samples from LeRobot datasets, and the normalization statistics they need.

One sample is one frame τ of one episode (see docs/training.md for the full layout):

    images          (C, 3, S, S) float32 in [-1, 1], one per config camera (zeros + mask False if absent)
    tokens, token_mask   pi0.5 prompt "Task: ..., State: <256-bin state>;\\nAction: " (Preprocessor.tokens)
    actions         (H, 32) target "executed": the next H absolute actions a_τ..a_{τ+H-1} made
                    chunk-relative to state_τ (kinematics.relative.to_relative); target "recorded": the
                    chunk recorded on frame τ (``action.chunk``, only frames that carry one are samples),
                    in the training convention; then quantile-normalized
    action_is_pad   (H,) True where τ+k is past the episode end (the chunk repeats the last action there;
                    a recorded chunk is never padded)
    tactile         (V, 3, St, St) contact difference tac_τ − tac_0 in [-2, 2]; tactile_mask (V,)
    tactile_future  (V, 3, St, St) tac_{τ+F} − tac_τ (F = future_offset, index clamped at the episode end)
    future_valid    True when τ+F lies inside the episode (Stage 1 drops clamped rows)
    recon_target    (8, 8) coarse future contact-change field, see `contact_change_field`

Decoding video is by far the slowest step, so every camera/tactile stream of an episode is decoded
once, resized (with padding) to the model's input size and kept as uint8 (T, S, S, 3): in memory, or
as .npy files under a cache directory that later runs (and DataLoader workers, DDP ranks) memory-map.
The cache folder name is a fingerprint of the dataset's files (paths, sizes, mtimes), so editing the
dataset in place never serves stale frames.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from episodes.dataset import DatasetError, Episode, LeRobotDataset, open_dataset
from episodes.labels import LABELS_JSON, LABELS_PARQUET, check_labels, read_labels
from episodes.layout import CHUNK_KEY, CHUNK_VALID_KEY
from kinematics.relative import DEFAULT_CONVENTION, check_convention, to_absolute, to_relative
from model.preprocess import NormStats, Preprocessor, resize_with_pad
from training.cli import ADVANTAGE_DROPOUT, RECON_MODES, TARGETS, targets_for


# ------------------------------------------------------------------------------ frame cache
def dataset_fingerprint(root: str | Path) -> str:
    """Hash of every file's relative path, size and mtime under meta/, data/, videos/ and images/.

    The advantage labels (n0-alter label) are left out: they change no frame, so labelling a
    dataset, or a hard-linked copy labelled by another model, keeps its decoded-frame cache."""
    root = Path(root)
    labels = {root / LABELS_PARQUET, root / LABELS_JSON}
    h = hashlib.sha1()
    for sub in ("meta", "data", "videos", "images"):
        for path in sorted((root / sub).rglob("*")):
            if path.is_file() and path not in labels:
                st = path.stat()
                h.update(f"{path.relative_to(root)}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


class FrameCache:
    """Decoded, resized uint8 frames per (episode, stream): in memory, or as .npy files on disk."""

    def __init__(self, dataset: LeRobotDataset, directory: str | Path | None = None):
        self.dataset = dataset
        self.directory = None
        if directory is not None:
            self.directory = Path(directory) / f"{dataset.root.name}-{dataset_fingerprint(dataset.root)}"
            self.directory.mkdir(parents=True, exist_ok=True)
        self._memory: dict[tuple[int, str, int], np.ndarray] = {}

    def _path(self, episode: int, name: str, size: int) -> Path:
        return self.directory / f"ep{episode:06d}_{name}_{size}.npy"

    def has(self, episode: int, names: Sequence[tuple[str, int]]) -> bool:
        if self.directory is None:
            return all((episode, n, s) in self._memory for n, s in names)
        return all(self._path(episode, n, s).is_file() for n, s in names)

    def decode(self, episode: int, names: Sequence[tuple[str, int]]) -> None:
        """Decode every requested stream of an episode in one sequential pass (fast: no seeking).

        `names` are (camera or tactile view, size) pairs of the dataset's feature map.
        """
        ep = self.dataset.episode(episode)
        out: dict[tuple[str, int], np.ndarray] = {
            (n, s): np.zeros((ep.length, s, s, 3), np.uint8) for n, s in names}
        for i, frame in enumerate(ep.frames(streams=[n for n, _ in names])):
            images = {**frame["cameras"], **frame["tactile"]}
            for n, s in names:
                out[(n, s)][i] = resize_with_pad(images[n], s)
        for (n, s), array in out.items():
            if self.directory is None:
                self._memory[(episode, n, s)] = array
            else:  # write then rename: concurrent ranks never see half a file
                path = self._path(episode, n, s)
                tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
                np.save(tmp, array)
                os.replace(tmp, path)

    def get(self, episode: int, name: str, size: int) -> np.ndarray:
        """(T, size, size, 3) uint8 (memory-mapped when cached on disk)."""
        if self.directory is None:
            return self._memory[(episode, name, size)]
        return np.load(self._path(episode, name, size), mmap_mode="r")


# ------------------------------------------------------------------------------ chunks and stats
def chunk_indices(t: int, length: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices of the chunk starting at t (clamped to the last frame) and its padding mask."""
    steps = t + np.arange(horizon)
    return np.minimum(steps, length - 1), steps >= length


def relative_chunk(actions: np.ndarray, state: np.ndarray, t: int, horizon: int,
                   convention: str) -> tuple[np.ndarray, np.ndarray]:
    """Absolute actions (T, 32) of an episode -> chunk-relative (H, 32) chunk at frame t, is_pad (H,)."""
    idx, is_pad = chunk_indices(t, len(actions), horizon)
    return to_relative(actions[idx], state[t], convention).astype(np.float32), is_pad


def used_dims(*arrays: np.ndarray) -> int:
    """1 + the last container dim that is ever non-zero: 10 for single-arm, 20 for dual-arm data.

    Statistics cover only these dims, so the always-zero rest of the 32-d container passes
    normalization unchanged and stays a zero target (the paper's unmasked 32-d objective).
    """
    nonzero = np.zeros(arrays[0].shape[-1], bool)
    for a in arrays:
        nonzero |= np.any(a.reshape(-1, a.shape[-1]) != 0, axis=0)
    where = np.flatnonzero(nonzero)
    return int(where[-1]) + 1 if where.size else 1


def stats_of(values: np.ndarray) -> NormStats:
    """Per-dim mean/std/q01/q99 of (N, D) values (exact quantiles)."""
    values = np.asarray(values, np.float64)
    return NormStats(q01=np.quantile(values, 0.01, axis=0), q99=np.quantile(values, 0.99, axis=0),
                     mean=values.mean(axis=0), std=values.std(axis=0))


def recorded_chunk_convention(ds: LeRobotDataset) -> str:
    """The convention the dataset's recorded ``action.chunk`` is relative in (info.json
    ``n0.chunk_convention``); a dataset that does not say cannot be trained on its chunks."""
    n0 = ds.info.get("n0") or {}
    if n0.get("chunk_representation", "chunk_relative") != "chunk_relative" or "chunk_convention" not in n0:
        raise DatasetError(f"{ds.root}: info.json n0 does not give the recorded chunks' convention "
                           f"(chunk_representation {n0.get('chunk_representation')!r}, chunk_convention "
                           f"{n0.get('chunk_convention')!r}); target 'recorded' needs chunk-relative chunks "
                           "in a kinematics.relative convention (world_delta, body, absolute, "
                           "elementwise:MASK)")
    return check_convention(str(n0["chunk_convention"]))


def recorded_chunks(ep: Episode, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """An episode's recorded chunks (T, H, D) and the frames that carry one."""
    where = f"{ep.dataset.root}: episode {ep.index}"
    missing = [k for k in (CHUNK_KEY, CHUNK_VALID_KEY) if k not in ep.columns]
    if missing:
        raise DatasetError(f"{where} has no {missing} column(s); training on recorded chunks needs "
                           "episodes recorded with them")
    chunks = np.asarray(ep.column(CHUNK_KEY), np.float32)
    if chunks.ndim != 3 or chunks.shape[:2] != (ep.length, horizon):
        raise DatasetError(f"{where} {CHUNK_KEY!r} has shape {chunks.shape}; expected "
                           f"({ep.length}, {horizon}, D) for the model's action horizon {horizon}")
    frames = np.flatnonzero(np.asarray(ep.column(CHUNK_VALID_KEY), bool).reshape(ep.length))
    return chunks, frames


def convert_chunk(chunk: np.ndarray, state: np.ndarray, source: str, target: str) -> np.ndarray:
    """A chunk relative to ``state`` in convention ``source`` -> the same motion in ``target``."""
    if source == target:
        return chunk.astype(np.float32)
    return to_relative(to_absolute(chunk, state, source), state, target).astype(np.float32)


def compute_norm_stats(dataset: LeRobotDataset | str | Path | Sequence[LeRobotDataset | str | Path],
                       horizon: int, convention: str = DEFAULT_CONVENTION,
                       episodes: Sequence[int] | Sequence[Sequence[int]] | None = None,
                       max_frames: int | None = None, seed: int = 0,
                       target: str | Sequence[str] = "executed") -> dict[str, NormStats]:
    """{"state", "actions"} statistics, actions taken in the chunk-relative representation.

    Every chunk start τ contributes its H relative actions (padding steps excluded) and its state;
    with target "recorded" the chunk starts are the frames carrying a recorded chunk, and that chunk
    (in ``convention``) is what they contribute. `max_frames` subsamples chunk starts (seeded) to
    bound memory on large datasets. Given several datasets (then `episodes` is one list per dataset,
    or None), the statistics are those of their union; `target` is then one for all, or a list or
    comma-separated string with one per dataset.
    """
    check_convention(convention)
    several = isinstance(dataset, (list, tuple))
    datasets = [d if isinstance(d, LeRobotDataset) else open_dataset(d)
                for d in (dataset if several else [dataset])]
    targets = targets_for(target if isinstance(target, str) else ",".join(target), len(datasets))
    if episodes is None:
        chosen = [list(d.episodes) for d in datasets]
    elif several:
        chosen = [list(e) for e in episodes]  # type: ignore[arg-type]
        if len(chosen) != len(datasets):
            raise ValueError(f"episodes: expected one list per dataset ({len(datasets)}), got {len(chosen)}")
    else:
        chosen = [list(episodes)]  # type: ignore[arg-type]
    numeric, recorded, sources, kinds = [], [], [], []
    for ds, eps, kind in zip(datasets, chosen, targets, strict=True):
        if kind == "recorded":
            sources += [recorded_chunk_convention(ds)] * len(eps)
            recorded += [recorded_chunks(ds.episode(e), horizon) for e in eps]
        else:
            sources += [None] * len(eps)
            recorded += [None] * len(eps)
        kinds += [kind] * len(eps)
        numeric += [_episode_numeric(ds, e) for e in eps]
    starts = []
    for k, (state, _) in enumerate(numeric):
        if kinds[k] == "recorded":
            starts += [(k, int(t)) for t in recorded[k][1]]
        else:
            starts += [(k, t) for t in range(len(state))]
    if not starts:
        raise DatasetError(f"{', '.join(str(d.root) for d in datasets)}: no frames to compute action "
                           f"statistics from (target {target!r})")
    if max_frames is not None and len(starts) > max_frames:
        pick = np.random.default_rng(seed).choice(len(starts), max_frames, replace=False)
        starts = [starts[i] for i in sorted(pick)]
    states = np.concatenate([s for s, _ in numeric])
    rel = []
    for k, t in starts:
        state, actions = numeric[k]
        if kinds[k] == "recorded":
            rel.append(convert_chunk(recorded[k][0][t], state[t], sources[k], convention))
        else:
            chunk, is_pad = relative_chunk(actions, state, t, horizon, convention)
            rel.append(chunk[~is_pad])
    rel = np.concatenate(rel)
    n = used_dims(states, np.concatenate([a for _, a in numeric]))
    return {"state": stats_of(states[:, :n]), "actions": stats_of(rel[:, :n])}


def _episode_numeric(ds: LeRobotDataset, index: int) -> tuple[np.ndarray, np.ndarray]:
    ep = ds.episode(index)
    if ep.state is None or ep.actions is None:
        raise DatasetError(f"{ds.root}: episode {index} lacks a state or action column "
                           f"(feature map state={ds.feature_map.state!r}, action={ds.feature_map.action!r})")
    return ep.state.reshape(ep.length, -1), ep.actions.reshape(ep.length, -1)


# ------------------------------------------------------------------------------ recon target
def contact_change_field(future: np.ndarray, mask: np.ndarray, size: int = 8,
                         mode: str = "magnitude") -> np.ndarray:
    """The Stage-1 reconstruction target D̄: a (size, size) coarse future contact-change field.

    future (V, 3, S, S) = tac_{τ+F} − tac_τ per view (model input scale, in [-2, 2]); mask (V,).
    Per pixel the change is reduced over the 3 channels — mean |Δ| ("magnitude", in [0, 2]) or mean Δ
    ("signed", the reference implementation's grayscale field) — then averaged over the present
    views and area-averaged (adaptive average pooling) down to size x size. No present view: zeros.
    """
    if mode not in RECON_MODES:
        raise ValueError(f"recon mode: expected one of {RECON_MODES}, got {mode!r}")
    if not mask.any():
        return np.zeros((size, size), np.float32)
    views = future[mask]
    per_pixel = np.abs(views).mean(axis=1) if mode == "magnitude" else views.mean(axis=1)  # (V', S, S)
    field = torch.from_numpy(np.ascontiguousarray(per_pixel.mean(axis=0)))[None, None]
    return F.adaptive_avg_pool2d(field, size)[0, 0].numpy().astype(np.float32)


# ------------------------------------------------------------------------------ dataset
@dataclass
class _Episode:
    index: int
    length: int
    state: np.ndarray  # (T, 32)
    actions: np.ndarray  # (T, 32) absolute
    tasks: list[str]  # per frame
    planned: np.ndarray | None = None  # frames with a recorded action.chunk (read when needed)
    chunks: np.ndarray | None = None  # (T, H, D) recorded chunks in the training convention ("recorded")


def chunk_starts(ds: LeRobotDataset, episode: int) -> set[int]:
    """The frames of an episode where a chunk started (its notes' ``chunk_starts``: the recording of a
    policy-driven episode writes them)."""
    import json

    try:
        notes = json.loads(ds.episode_meta(episode).get("notes") or "{}")
    except json.JSONDecodeError:
        notes = {}
    starts = notes.get("chunk_starts") if isinstance(notes, dict) else None
    if not isinstance(starts, list) or not all(isinstance(t, int) for t in starts):
        raise DatasetError(f"{ds.root}: episode {episode}: its notes list no chunk_starts (frames "
                           "chunk-starts needs episodes recorded by n0-make-task-data since it writes them)")
    return set(starts)


class TrainingData(torch.utils.data.Dataset):
    """Frames of a LeRobot dataset as training samples (a dict of numpy arrays per frame).

    `pre` supplies the image/tactile preprocessing, the prompt tokenizer and the robot's
    normalization statistics (which must already hold `robot`). Camera and tactile streams are
    decoded up front into the frame cache (`cache_dir` None: in memory).
    """

    def __init__(self, dataset: LeRobotDataset | str | Path, pre: Preprocessor, robot: str, *,
                 convention: str = DEFAULT_CONVENTION, episodes: Sequence[int] | None = None,
                 tactile: bool = True, future: bool = False, future_offset: int | None = None,
                 recon_mode: str = "magnitude", cache_dir: str | Path | None = None, decode: bool = True,
                 progress: bool = False, chunk_weight: int = 1, target: str = "executed",
                 advantage: bool = False, advantage_dropout: float = ADVANTAGE_DROPOUT,
                 frames: str = "all"):
        self.ds = dataset if isinstance(dataset, LeRobotDataset) else open_dataset(dataset)
        self.pre = pre
        self.cfg = pre.cfg
        self.robot = robot
        self.stats = pre.stats(robot)
        if self.stats is None:
            raise ValueError(f"TrainingData: the preprocessor has no normalization stats for robot {robot!r}")
        self.convention = check_convention(convention)
        self.horizon = self.cfg.action_horizon
        self.tactile = tactile and self.cfg.tactile.enabled
        self.future = future and self.tactile
        self.future_offset = self.horizon if future_offset is None else int(future_offset)
        if self.future_offset < 1:
            raise ValueError(f"future_offset: expected >= 1, got {self.future_offset}")
        if recon_mode not in RECON_MODES:
            raise ValueError(f"recon mode: expected one of {RECON_MODES}, got {recon_mode!r}")
        self.recon_mode = recon_mode
        fmap = self.ds.feature_map
        self.cameras = [c for c in self.cfg.cameras if c in fmap.cameras]
        self.views = [v for v in self.cfg.tactile_views if v in fmap.tactile] if self.tactile else []
        self.camera_size = self.cfg.vision.image_size
        self.tactile_size = self.cfg.tactile.encoder.image_size
        self.streams = ([(c, self.camera_size) for c in self.cameras]
                        + [(v, self.tactile_size) for v in self.views])
        if chunk_weight < 1:
            raise ValueError(f"chunk_weight: expected >= 1, got {chunk_weight}")
        if target not in TARGETS:
            raise ValueError(f"target: expected one of {TARGETS}, got {target!r}")
        if target == "recorded" and chunk_weight > 1:
            raise ValueError("chunk_weight > 1 repeats the frames carrying a recorded chunk; with target "
                             "'recorded' those are every sample already")
        self.target = target
        # The convention the recorded chunks are stored in (checked once, before any episode is read).
        self.recorded_convention = recorded_chunk_convention(self.ds) if target == "recorded" else None
        self.cache = FrameCache(self.ds, cache_dir)
        self.episodes = [self._load_episode(e, planned=chunk_weight > 1)
                         for e in (self.ds.episodes if episodes is None else episodes)]
        if target == "recorded":
            self.index = [(k, int(t)) for k, ep in enumerate(self.episodes) for t in ep.planned]
            if not self.index:
                raise DatasetError(f"{self.ds.root}: no frame of the chosen episodes carries a "
                                   "recorded chunk")
        else:
            self.index = [(k, t) for k, ep in enumerate(self.episodes) for t in range(ep.length)]
        if chunk_weight > 1:
            self.index += [(k, int(t)) for k, ep in enumerate(self.episodes)
                           for t in ep.planned] * (chunk_weight - 1)
        if frames not in ("all", "chunk-starts"):
            raise ValueError(f"frames: expected 'all' or 'chunk-starts', got {frames!r}")
        if frames == "chunk-starts":
            starts = {k: chunk_starts(self.ds, ep.index) for k, ep in enumerate(self.episodes)}
            self.index = [(k, t) for k, t in self.index if t in starts[k]]
            if not self.index:
                raise DatasetError(f"{self.ds.root}: frames chunk-starts: no sample left")
        # ALTER: each sample's prompt ends with its advantage tag (meta/n0_advantage.parquet), left off
        # with probability `advantage_dropout` so the policy also sees the plain prompt.
        if not 0.0 <= advantage_dropout < 1.0:
            raise ValueError(f"advantage_dropout: expected a probability in [0, 1), got {advantage_dropout}")
        self.advantage_dropout = advantage_dropout
        self.advantage: dict[tuple[int, int], bool] | None = None
        if advantage:
            self.advantage = _advantage_labels(self.ds)
        if decode:
            self.prepare(progress)

    def _load_episode(self, index: int, planned: bool = False) -> _Episode:
        """An episode's numeric columns; with `planned`, also the frames that carry a recorded
        ``action.chunk`` (where its policy, or planner, was queried)."""
        state, actions = _episode_numeric(self.ds, index)
        ep = self.ds.episode(index)
        tasks = [self.ds.tasks.get(int(i), ep.task) for i in ep.task_indices]
        if self.target == "recorded":
            chunks, frames = recorded_chunks(ep, self.horizon)
            converted = np.zeros((ep.length, self.horizon, chunks.shape[-1]), np.float32)
            for t in frames:
                converted[t] = convert_chunk(chunks[t], state[t], self.recorded_convention, self.convention)
            return _Episode(index, ep.length, state.astype(np.float32), actions.astype(np.float32), tasks,
                            frames, converted)
        frames = None
        if planned:
            if CHUNK_VALID_KEY not in ep.columns:
                raise DatasetError(f"{self.ds.root}: episode {index} has no {CHUNK_VALID_KEY!r} column; "
                                   "chunk_weight > 1 needs episodes recorded with their chunks")
            frames = np.flatnonzero(np.asarray(ep.column(CHUNK_VALID_KEY), bool).reshape(ep.length))
        return _Episode(index, ep.length, state.astype(np.float32), actions.astype(np.float32), tasks,
                        frames)

    def prepare(self, progress: bool = False) -> None:
        """Decode every episode that the cache lacks (call on one process first under DDP)."""
        todo = [(ep.index, missing) for ep in self.episodes
                if (missing := [s for s in self.streams if not self.cache.has(ep.index, [s])])]
        hidden = True if not progress or not todo else None  # None: shown on a terminal only
        for index, streams in tqdm(todo, desc="decoding episodes", disable=hidden):
            self.cache.decode(index, streams)  # only the streams this episode lacks

    def __len__(self) -> int:
        return len(self.index)

    def _tactile(self, ep: _Episode, t: int) -> np.ndarray:
        s = self.tactile_size
        out = np.zeros((len(self.cfg.tactile_views), 3, s, s), np.float32)
        for view in self.views:
            out[self.cfg.tactile_views.index(view)] = self.pre.tactile(self.cache.get(ep.index, view, s)[t])
        return out

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        k, t = self.index[i]
        ep = self.episodes[k]
        cfg = self.cfg
        s = self.camera_size
        images = np.zeros((len(cfg.cameras), 3, s, s), np.float32)
        image_masks = np.zeros(len(cfg.cameras), bool)
        for cam in self.cameras:
            c = cfg.cameras.index(cam)
            images[c] = self.pre.camera(self.cache.get(ep.index, cam, s)[t])
            image_masks[c] = True
        state = ep.state[t]
        tag: bool | str = False  # no tag: a plain supervised sample
        if self.advantage is not None and float(torch.rand(())) >= self.advantage_dropout:
            tag = "positive" if self.advantage[(ep.index, t)] else "negative"
        tokens, token_mask = self.pre.tokens(ep.tasks[t], state, self.robot, advantage=tag)
        if ep.chunks is not None:
            chunk, is_pad = ep.chunks[t], np.zeros(self.horizon, bool)
        else:
            chunk, is_pad = relative_chunk(ep.actions, ep.state, t, self.horizon, self.convention)
        sample = {
            "images": images, "image_masks": image_masks, "tokens": tokens, "token_mask": token_mask,
            "state": state, "actions": self.stats["actions"].normalize(chunk).astype(np.float32),
            "action_is_pad": is_pad, "episode": np.int64(ep.index), "frame": np.int64(t),
        }
        if self.tactile:
            mask = np.array([v in self.views for v in cfg.tactile_views], bool)
            current = self._tactile(ep, t)
            sample["tactile"] = current - self._tactile(ep, 0)
            sample["tactile_mask"] = mask
            if self.future:
                tf = min(t + self.future_offset, ep.length - 1)
                future = self._tactile(ep, tf) - current
                sample["tactile_future"] = future
                sample["future_valid"] = np.bool_(t + self.future_offset <= ep.length - 1 and mask.any())
                sample["recon_target"] = contact_change_field(future, mask, cfg.tactile.recon_field,
                                                              self.recon_mode)
        return sample


def _advantage_labels(ds: LeRobotDataset) -> dict[tuple[int, int], bool]:
    """Every frame's advantage label, from the dataset's label sidecar (checked against it)."""
    if not (ds.root / LABELS_PARQUET).is_file():
        raise DatasetError(f"{ds.root}: no {LABELS_PARQUET}; label the dataset first (n0-alter label)")
    problems = check_labels(ds.root, {i: int(ds.episode_meta(i)["length"]) for i in ds.episodes})
    if problems:
        raise DatasetError(f"{ds.root}: {problems[0]}")
    return read_labels(ds.root)[0]


def split_episodes(episodes: Sequence[int], holdout: float) -> tuple[list[int], list[int]]:
    """(train, held-out): the last round(holdout * N) episodes are held out (at least one if holdout > 0)."""
    episodes = list(episodes)
    if holdout <= 0:
        return episodes, []
    n = max(1, round(holdout * len(episodes)))
    if n >= len(episodes):
        raise ValueError(f"holdout {holdout}: would hold out all {len(episodes)} episodes")
    return episodes[:-n], episodes[-n:]
