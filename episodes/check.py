"""``n0-check DATASET``: the data-quality invariants a LeRobot repository must meet before training.

Each violation names the episode and file where it was found and the symptom it causes downstream
(the invariants and symptoms of the N0-VTLA report's data-engineering appendix):

- dataset root not nested (``meta/info.json`` directly under the root, no dataset inside a dataset);
- actions are absolute end-effector poses in the 32-d canonical container (not deltas, not chunk-relative);
- one coordinate frame and unit convention (metres) for state and action;
- group-of-pictures size at most 30 frames in every video;
- tactile frames at native resolution (no constant padding borders);
- a static, contact-free baseline period of at least 0.5 s at the start of every episode;
- no corrupt or truncated videos (every video decodes fully, frame counts match episode lengths);
- ``stats.json`` consistent with the data, under the chunk-relative transform when the dataset says
  its statistics are chunk-relative.

Exit status: 0 when no violation was found, 1 otherwise. ``--json`` prints a machine-readable report.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from client.cli import HelpFormatter, OneLineParser, interrupted
from episodes.check_video import check_video_file
from episodes.dataset import DatasetError, LeRobotDataset, find_nested_dataset_roots, load_jsonl
from episodes.labels import LABELS_PARQUET, check_labels
from episodes.layout import INFO_PATH, MAX_GOP, STATS_PATH
from kinematics.relative import DEFAULT_CONVENTION, check_convention, to_relative

BASELINE_S = 0.5
MAX_POSITION_M = 3.0  # no arm reaches 3 m from its base: larger magnitudes mean millimetres

SYMPTOMS = {
    "not_a_dataset": "The training data loader finds no dataset at the configured root.",
    "nested_root": "The repository sits at a nested path and is undiscoverable by the training data loader.",
    "invalid_metadata": "The training data loader fails on the repository or reads frames that do not "
    "belong together.",
    "non_canonical_actions": "Actions do not fit the 32-d canonical container (slot 0 = dims 0-9, slot 1 = "
    "dims 10-19, dims 20-31 zero), so the policy reads the wrong channels.",
    "delta_actions": "Training loss converges normally, but the resulting policy is unusable on hardware "
    "(actions must be stored as absolute end-effector poses).",
    "mm_units": "The normalization sanity check on the mean position channel fails, well above its "
    "expected near-zero value (positions must be in metres).",
    "frame_mismatch": "The normalization sanity check on the mean position channel fails, well above its "
    "expected near-zero value (state and action must share one coordinate frame).",
    "gop_too_large": "Training throughput collapses under periodic stalls that starve the trainer of data, "
    "since every random read decodes from the nearest keyframe.",
    "tactile_padded": "Spurious fixed content is baked into every tactile frame (tactile must be stored at "
    "native sensor resolution, never padded or upsampled).",
    "missing_baseline": "The zero-contact reference frame used by contact-difference tactile processing is "
    "no longer valid.",
    "corrupt_video": "A single corrupt file can silently kill a data-loading worker mid-run.",
    "stats_missing": "Normalization cannot be computed as the training pipeline expects (pi0.5 uses "
    "q01/q99 quantile normalization).",
    "stats_inconsistent": "Training silently uses statistics that no longer describe the data (as after an "
    "in-place data change without purging cached artefacts): the model learns at the wrong scale and the "
    "loss starts anomalously high.",
    "stats_not_relative": "Training proceeds and the loss looks healthy, but the model learns at the wrong "
    "action scale (statistics must be computed under the chunk-relative action transform).",
    "labels_invalid": "Advantage-conditioned training (ALTER) reads labels that do not describe this "
    "dataset's frames: frames go untagged or tagged from another episode.",
}


@dataclass
class Violation:
    code: str
    message: str
    episode: int | None = None
    file: str | None = None

    @property
    def symptom(self) -> str:
        return SYMPTOMS[self.code]

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "symptom": self.symptom}

    def __str__(self) -> str:
        where = []
        if self.episode is not None:
            where.append(f"episode {self.episode}")
        if self.file:
            where.append(self.file)
        location = f" [{', '.join(where)}]" if where else ""
        return f"{self.code}{location}: {self.message}\n    symptom: {self.symptom}"


# --------------------------------------------------------------------------------------------------
# Pose helpers (rot6d = first two rotation columns, column-major)
# --------------------------------------------------------------------------------------------------


def _unit_rot6d_fraction(slot: np.ndarray) -> float:
    norms = np.linalg.norm(slot[:, 3:6], axis=1), np.linalg.norm(slot[:, 6:9], axis=1)
    ok = (np.abs(norms[0] - 1) < 0.05) & (np.abs(norms[1] - 1) < 0.05)
    return float(ok.mean()) if len(ok) else 1.0


def _active_slots(values: np.ndarray) -> list[int]:
    return [
        s for s in (0, 1) if values.shape[1] >= 10 * (s + 1) and np.any(values[:, 10 * s : 10 * s + 10] != 0)
    ]


def _is_canonical_pose(values: np.ndarray | None) -> bool:
    return (
        values is not None
        and values.ndim == 2
        and values.shape[1] >= 10
        and _unit_rot6d_fraction(values[:, :10]) > 0.9
    )


def chunk_relative_actions(
    actions: np.ndarray, reference: np.ndarray, horizon: int, convention: str = DEFAULT_CONVENTION
) -> np.ndarray:
    """Every chunk of ``horizon`` actions rewritten relative to the pose at its first frame.

    Uses the same transform as training and serving (:func:`kinematics.relative.to_relative`).
    Returns (N, 32): one row per (start frame, step) pair that lies inside the episode.
    """
    check_convention(convention)
    rows = [
        to_relative(actions[start : start + horizon], reference[start], convention)
        for start in range(len(actions))
    ]
    return np.concatenate(rows) if rows else np.zeros((0, actions.shape[-1]))


# --------------------------------------------------------------------------------------------------
# Video scan: one pass per file gives keyframe spacing, frame times, and the frames the tactile checks need
# --------------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------------
# The check
# --------------------------------------------------------------------------------------------------


class _Checker:
    def __init__(self, root: Path, max_gop: int, baseline_s: float, decode_videos: bool):
        self.root = root
        self.max_gop = max_gop
        self.baseline_s = baseline_s
        self.decode_videos = decode_videos
        self.violations: list[Violation] = []

    def add(
        self, code: str, message: str, episode: int | None = None, file: Path | str | None = None
    ) -> None:
        if file is not None:
            file = (
                str(Path(file).relative_to(self.root)) if Path(file).is_relative_to(self.root) else str(file)
            )
        self.violations.append(Violation(code, message, episode, file))

    def run(self) -> list[Violation]:
        if not self._check_root():
            return self.violations
        try:
            dataset = LeRobotDataset(self.root)
        except DatasetError as exc:
            self.add("invalid_metadata", str(exc))
            return self.violations
        self.dataset = dataset
        self._check_totals()
        episodes = {}
        for index in dataset.episodes:
            try:
                episodes[index] = dataset.episode(index)
            except DatasetError as exc:
                self.add("invalid_metadata", str(exc), index)
        for episode in episodes.values():
            self._check_timestamps(episode)
            self._check_actions(episode)
        if self.decode_videos:
            self._check_videos(episodes)
        self._check_stats(episodes)
        lengths = {index: int(dataset.episode_meta(index)["length"]) for index in dataset.episodes}
        for problem in check_labels(self.root, lengths):
            self.add("labels_invalid", problem, file=self.root / LABELS_PARQUET)
        return self.violations

    def _check_root(self) -> bool:
        nested = find_nested_dataset_roots(self.root)
        has_info = (self.root / INFO_PATH).is_file()
        if not has_info:
            if nested:
                for path in nested:
                    self.add(
                        "nested_root",
                        f"no {INFO_PATH} at the given root, but a dataset is nested at "
                        f"{path.relative_to(self.root)}/; point the loader (and the writer) at that "
                        "directory or move it up",
                        file=path / INFO_PATH,
                    )
            else:
                self.add("not_a_dataset", f"{self.root}: no {INFO_PATH}")
            return False
        for path in nested:
            self.add(
                "nested_root",
                f"a dataset is nested inside this dataset at {path.relative_to(self.root)}/",
                file=path / INFO_PATH,
            )
        return True

    def _check_totals(self) -> None:
        info, ds = self.dataset.info, self.dataset
        for field, actual in (("total_episodes", len(ds.episodes)), ("total_frames", ds.num_frames)):
            declared = info.get(field)
            if declared is not None and int(declared) != actual:
                self.add(
                    "invalid_metadata",
                    f"info.json {field}={declared} but the episode metadata holds {actual}",
                    file=self.root / INFO_PATH,
                )
        expected = list(range(len(ds.episodes)))
        if ds.episodes != expected:
            self.add(
                "invalid_metadata", f"episode indices are not 0..{len(ds.episodes) - 1}: {ds.episodes[:10]}"
            )

    def _check_timestamps(self, episode) -> None:
        expected = episode.frame_indices / self.dataset.fps
        bad = np.flatnonzero(np.abs(episode.timestamps - expected) > 1e-3)
        if len(bad):
            i = int(bad[0])
            self.add(
                "invalid_metadata",
                f"timestamp of frame {i} is {episode.timestamps[i]:.4f}s, expected "
                f"frame_index/fps = {expected[i]:.4f}s ({len(bad)} frames off)",
                episode.index,
            )

    # -- actions and units ---------------------------------------------------------------------------

    def _check_actions(self, episode) -> None:
        actions, state = episode.actions, episode.state
        ep = episode.index
        if actions is None:
            self.add("non_canonical_actions", "no action column found (expected 'action')", ep)
            return
        if actions.shape[1] != 32:
            self.add(
                "non_canonical_actions",
                f"actions have {actions.shape[1]} dims, expected the 32-d container",
                ep,
            )
            if actions.shape[1] < 10:
                return
        elif np.any(actions[:, 20:] != 0):
            dims = sorted(set(np.nonzero(actions[:, 20:])[1] + 20))
            self.add(
                "non_canonical_actions", f"container dims 20-31 must be zero; nonzero in dims {dims[:6]}", ep
            )
        canonical_state = _is_canonical_pose(state)
        for slot in _active_slots(actions):
            s = slice(10 * slot, 10 * slot + 10)
            a_xyz = actions[:, s][:, :3].astype(np.float64)
            names = f"slot {slot} (dims {10 * slot}-{10 * slot + 2})"
            biggest = float(np.abs(a_xyz).max())
            state_big = (
                float(np.abs(state[:, s][:, :3]).max()) if canonical_state and state.shape[1] >= s.stop else 0
            )
            if biggest > MAX_POSITION_M or state_big > MAX_POSITION_M:
                which = "action" if biggest > MAX_POSITION_M else "state"
                self.add(
                    "mm_units",
                    f"{which} positions of {names} reach {max(biggest, state_big):.1f}, "
                    f"beyond any arm's reach in metres: values look like millimetres",
                    ep,
                )
                continue
            unit = _unit_rot6d_fraction(actions[:, s])
            a_mag = float(np.median(np.linalg.norm(a_xyz, axis=1)))
            if unit < 0.5:
                self.add(
                    "delta_actions",
                    f"rotation channels of {names} are unit rot6d columns in only "
                    f"{unit:.0%} of frames: actions are not absolute poses (deltas?)",
                    ep,
                )
                continue
            if canonical_state and state.shape[1] >= s.stop:
                s_xyz = state[:, s][:, :3].astype(np.float64)
                scale = float(np.median(np.linalg.norm(s_xyz, axis=1)))
                track = float(np.median(np.linalg.norm(a_xyz - s_xyz, axis=1)))
                if scale > 0.05 and a_mag < 0.25 * scale:
                    self.add(
                        "delta_actions",
                        f"action positions of {names} stay near zero (median |p| = "
                        f"{a_mag:.3f} m) while the state pose is {scale:.3f} m from the base: actions look "
                        "like deltas or chunk-relative offsets, not absolute poses",
                        ep,
                    )
                elif track > max(0.2, 0.5 * scale):
                    self.add(
                        "frame_mismatch",
                        f"action positions of {names} are a median {track:.3f} m from "
                        "the state pose: state and action are not in the same frame",
                        ep,
                    )
            elif a_mag < 0.02:
                self.add(
                    "delta_actions",
                    f"action positions of {names} stay within {a_mag:.3f} m of the origin: "
                    "actions look like deltas, not absolute poses",
                    ep,
                )

    # -- videos --------------------------------------------------------------------------------------

    def _check_videos(self, episodes: dict) -> None:
        ds = self.dataset
        fps = ds.fps
        baseline_frames = round(self.baseline_s * fps) + 1
        tactile_keys = set(ds.feature_map.tactile.values())
        for key in ds.video_keys:
            by_file: dict[Path, list[tuple[int, float, int]]] = {}
            for index in ds.episodes:
                try:
                    ref = ds.video_ref(index, ds.episode_meta(index), key)
                except DatasetError as exc:
                    self.add("invalid_metadata", str(exc), index)
                    continue
                by_file.setdefault(ref.path, []).append(
                    (index, ref.from_timestamp, ds.episode_meta(index)["length"])
                )
            for path, members in by_file.items():
                check_video_file(self.add, ds, key, path, members, key in tactile_keys, baseline_frames,
                                 self.max_gop, self.baseline_s)

    # -- statistics ----------------------------------------------------------------------------------

    def _load_stats(self) -> dict[str, dict[str, np.ndarray]] | None:
        ds = self.dataset
        stats = ds.load_stats()
        if stats is not None or not ds.is_legacy:
            return stats
        path = self.root / "meta" / "episodes_stats.jsonl"
        if not path.is_file():
            return None
        from episodes.stats import aggregate_stats

        rows = load_jsonl(path)
        per_key: dict[str, list] = {}
        for row in rows:
            for key, s in row.get("stats", {}).items():
                per_key.setdefault(key, []).append({k: np.asarray(v, dtype=np.float64) for k, v in s.items()})
        return {key: aggregate_stats(items) for key, items in per_key.items()}

    def _check_stats(self, episodes: dict) -> None:
        ds = self.dataset
        stats = self._load_stats()
        stats_file = self.root / STATS_PATH
        if ds.is_legacy and not stats_file.is_file():
            stats_file = self.root / "meta" / "episodes_stats.jsonl"
        if stats is None:
            self.add("stats_missing", "no normalization statistics (meta/stats.json)", file=stats_file)
            return
        if not episodes:
            return
        fmap = ds.feature_map
        n0 = ds.info.get("n0") or {}
        relative = n0.get("action_stats") == "chunk_relative"
        horizon = int(n0.get("chunk_horizon", 50))
        convention = str(n0.get("chunk_convention", DEFAULT_CONVENTION))
        for key in (fmap.state, fmap.action):
            if key is None:
                continue
            if key not in stats:
                self.add("stats_missing", f"stats.json has no entry for {key!r}", file=stats_file)
                continue
            missing = [n for n in ("mean", "std", "min", "max", "q01", "q99") if n not in stats[key]]
            if missing:
                self.add("stats_missing", f"{stats_file.name} {key!r} lacks {missing}", file=stats_file)
            is_action = key == fmap.action
            if is_action:
                values = np.concatenate([e.actions for e in episodes.values()]).astype(np.float64)
            else:
                values = np.concatenate([e.state for e in episodes.values()]).astype(np.float64)
            if is_action and relative:
                rel = self._relative_actions(episodes, horizon, convention)
                problem = _stats_mismatch(stats[key], rel)
                if problem:
                    hint = (
                        " (they match the absolute actions)"
                        if not _stats_mismatch(stats[key], values)
                        else ""
                    )
                    self.add(
                        "stats_not_relative",
                        f"info.json says action stats are chunk-relative (H={horizon}, "
                        f"{convention}), but stats.json {key!r} disagrees: {problem}{hint}",
                        file=stats_file,
                    )
                continue
            problem = _stats_mismatch(stats[key], values)
            if problem:
                if is_action and not _stats_mismatch(
                    stats[key], self._relative_actions(episodes, horizon, convention)
                ):
                    self.add(
                        "stats_not_relative",
                        f"{stats_file.name} {key!r} are chunk-relative but info.json does not "
                        "declare n0.action_stats = 'chunk_relative'",
                        file=stats_file,
                    )
                else:
                    self.add(
                        "stats_inconsistent",
                        f"{stats_file.name} {key!r} do not match the data: {problem}",
                        file=stats_file,
                    )

    def _relative_actions(self, episodes: dict, horizon: int, convention: str) -> np.ndarray:
        parts = []
        for e in episodes.values():
            reference = (
                e.state
                if _is_canonical_pose(e.state) and e.state.shape[1] >= e.actions.shape[1]
                else e.actions
            )
            parts.append(
                chunk_relative_actions(
                    e.actions.astype(np.float64), reference.astype(np.float64), horizon, convention
                )
            )
        return np.concatenate(parts)


def _stats_mismatch(stored: dict[str, np.ndarray], values: np.ndarray) -> str | None:
    """Why ``stored`` does not describe ``values`` (T, D), or None when it does."""
    exact = {
        "min": values.min(axis=0),
        "max": values.max(axis=0),
        "mean": values.mean(axis=0),
        "std": values.std(axis=0),
        "q01": np.quantile(values, 0.01, axis=0),
        "q99": np.quantile(values, 0.99, axis=0),
    }
    spread = exact["max"] - exact["min"]
    tolerances = {
        "min": 1e-5 + 1e-5 * np.abs(exact["min"]),
        "max": 1e-5 + 1e-5 * np.abs(exact["max"]),
        "mean": 1e-5 + 1e-3 * spread,
        "std": 1e-5 + 0.02 * exact["std"],
        # LeRobot aggregates quantiles approximately (count-weighted per-episode quantiles).
        "q01": 1e-4 + 0.5 * spread,
        "q99": 1e-4 + 0.5 * spread,
    }
    for name, truth in exact.items():
        if name not in stored:
            continue
        value = np.asarray(stored[name], dtype=np.float64).reshape(-1)
        if value.shape != truth.shape:
            return f"{name} has {value.size} entries, the data has {truth.size} dims"
        bad = np.flatnonzero(~(np.abs(value - truth) <= tolerances[name]))
        if len(bad):
            d = int(bad[0])
            return f"{name}[{d}] = {value[d]:.6g}, data gives {truth[d]:.6g} ({len(bad)} dims differ)"
    return None


def check_dataset(
    root: Path | str, *, max_gop: int = MAX_GOP, baseline_s: float = BASELINE_S, decode_videos: bool = True
) -> list[Violation]:
    """All invariant violations of the dataset at ``root`` (empty list: the dataset passes)."""
    return _Checker(Path(root).resolve(), max_gop, baseline_s, decode_videos).run()


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:
        interrupted("n0-check", "stopped before the check finished (no verdict)")


def _main(argv: Sequence[str] | None) -> int:
    parser = OneLineParser(
        prog="n0-check", description="Check a LeRobot dataset against the N0-VTLA data-quality invariants.",
        epilog="exit status: 0 the dataset passes, 1 it has violations (listed; no dataset there is one)",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("dataset", type=Path, help="dataset root (the directory holding meta/info.json)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument(
        "--max-gop", type=int, default=MAX_GOP, help="largest allowed keyframe spacing (frames)"
    )
    parser.add_argument("--baseline-s", type=float, default=BASELINE_S, help="required static baseline (s)")
    parser.add_argument(
        "--no-decode", action="store_true", help="skip decoding videos (faster, fewer checks)"
    )
    args = parser.parse_args(argv)
    violations = check_dataset(
        args.dataset, max_gop=args.max_gop, baseline_s=args.baseline_s, decode_videos=not args.no_decode
    )
    if args.json:
        report = {
            "dataset": str(args.dataset),
            "ok": not violations,
            "violations": [v.to_dict() for v in violations],
        }
        print(json.dumps(report, indent=2))
    else:
        for violation in violations:
            print(violation)
        print(f"{args.dataset}: {'OK' if not violations else f'{len(violations)} violation(s)'}")
    return 1 if violations else 0


if __name__ == "__main__":
    sys.exit(main())
