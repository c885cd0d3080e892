"""`n0-replay`: replay logged LeRobot episodes against a running `n0-serve`.

Per episode: `reset`, then `predict` at frames 0, H, 2H, ... (the full-chunk contract: the next
chunk is asked for only when the previous one has been executed). Each chunk is mapped back to
absolute end-effector poses through the state pose it was asked at, and compared with the logged
absolute actions of the next H frames: position error (mm), rotation error (degrees), gripper
error (container units). Latency statistics come from the client's and the server's timing.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from client.cli import HelpFormatter, OneLineParser, fail, interrupted, server_address
from client.n0_client import N0Client, N0ClientError
from kinematics.layout import CONTAINER_DIM, infer_num_arms, slot_gripper, slot_poses
from kinematics.relative import parse_convention, to_absolute
from kinematics.se3 import rotation_error

log = logging.getLogger(__name__)


@dataclass
class ChunkErrors:
    """Errors of one predicted chunk against the logged actions it covers (per step, per arm)."""

    frame: int
    steps: int  # logged frames the chunk covers (H, fewer at the episode end)
    pos_err_mm: np.ndarray  # (steps, arms); empty for a joint-space checkpoint
    rot_err_deg: np.ndarray  # (steps, arms); empty for a joint-space checkpoint
    gripper_err: np.ndarray  # (steps, arms), or (steps, gripper dims) in joint space
    joint_err_deg: np.ndarray | None = None  # joint space: (steps, joint dims)


def compare_chunk(predicted_abs: np.ndarray, logged_abs: np.ndarray, num_arms: int,
                  frame: int) -> ChunkErrors:
    """Predicted absolute chunk (H, 32) against logged absolute actions (steps <= H, 32)."""
    steps = len(logged_abs)
    pred = predicted_abs[:steps]
    pos, rot, grip = [], [], []
    for slot in range(num_arms):
        tp, tl = slot_poses(pred, slot), slot_poses(logged_abs, slot)
        pos.append(np.linalg.norm(tp[:, :3, 3] - tl[:, :3, 3], axis=-1) * 1e3)
        rot.append(np.degrees(rotation_error(tp[:, :3, :3], tl[:, :3, :3])))
        grip.append(np.abs(slot_gripper(pred, slot) - slot_gripper(logged_abs, slot)))
    return ChunkErrors(frame, steps, np.stack(pos, 1), np.stack(rot, 1), np.stack(grip, 1))


def compare_joint_chunk(predicted_abs: np.ndarray, logged_abs: np.ndarray, action_dims: int,
                        gripper_dims: Sequence[int], frame: int) -> ChunkErrors:
    """Joint-space chunk against the logged joint targets: per joint dim (degrees) and per gripper
    dim (container units), over the dataset's `action_dims` leading dims."""
    steps = len(logged_abs)
    err = np.abs(predicted_abs[:steps, :action_dims] - logged_abs[:, :action_dims])
    grippers = [d for d in gripper_dims if d < action_dims]
    joints = [d for d in range(action_dims) if d not in grippers]
    empty = np.zeros((steps, 0))
    return ChunkErrors(frame, steps, empty, empty, err[:, grippers], np.degrees(err[:, joints]))


def _summary(values: Iterable[float]) -> dict[str, float]:
    v = np.asarray(list(values), dtype=np.float64)
    if v.size == 0:
        return {"count": 0}
    return {"count": int(v.size), "mean": float(v.mean()), "median": float(np.median(v)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max())}


ERROR_NAMES = ("pos_err_mm", "rot_err_deg", "gripper_err", "joint_err_deg")


@dataclass
class EpisodeReport:
    episode: int
    task: str
    frames: int
    chunks: list[ChunkErrors] = field(default_factory=list)
    latency_ms: dict[str, list[float]] = field(default_factory=dict)
    error: str | None = None

    def errors(self, name: str) -> np.ndarray:
        parts = [getattr(c, name).ravel() for c in self.chunks if getattr(c, name) is not None]
        return np.concatenate(parts) if parts else np.zeros(0)

    def to_dict(self) -> dict[str, Any]:
        return {
            "episode": self.episode, "task": self.task, "frames": self.frames, "chunks": len(self.chunks),
            "per_chunk": [{"frame": c.frame, "steps": c.steps, **{
                name: float(getattr(c, name).mean()) for name in ERROR_NAMES
                if getattr(c, name) is not None and getattr(c, name).size}} for c in self.chunks],
            **{name: _summary(self.errors(name)) for name in ERROR_NAMES},
            "latency_ms": {k: _summary(v) for k, v in self.latency_ms.items()},
            "error": self.error,
        }


def _reference_pose(state: np.ndarray, episode: int, frame: int) -> np.ndarray:
    """The state as a 32-d pose container: the pose each chunk is relative to."""
    if state.shape[-1] > CONTAINER_DIM:
        raise ValueError(f"episode {episode} frame {frame}: state has {state.shape[-1]} dims, "
                         f"expected at most {CONTAINER_DIM}")
    ref = np.zeros(CONTAINER_DIM, np.float64)
    ref[: state.shape[-1]] = state
    return ref


def chunk_noise(seed: int, episode: int, frame: int, horizon: int) -> np.ndarray:
    """The sampling noise of one replayed chunk: reproducible from (seed, episode, frame)."""
    rng = np.random.default_rng([seed, episode, frame])
    return rng.standard_normal((horizon, CONTAINER_DIM)).astype(np.float32)


def replay_episode(client: N0Client, dataset: Any, index: int, *, horizon: int, convention: str,
                   robot: str | None = None, prompt: str | None = None, probe: bool = False,
                   seed: int | None = None, inspector: Any = None,
                   accepted: tuple[Sequence[str], Sequence[str]] | None = None,
                   action_space: str = "ee_pose") -> EpisodeReport:
    """Replay one episode; protocol errors end the episode and are recorded in the report.

    With `seed`, each chunk's noise is `chunk_noise(seed, episode, frame)`: the replay is
    reproducible and comparable across checkpoints. `accepted`: the (cameras, tactile views) the
    server takes (its `info`); other streams of the dataset are not sent, so a dataset recorded
    with touch replays against a model without it."""
    episode = dataset.episode(index)
    if episode.state is None or episode.actions is None:
        raise ValueError(f"episode {index}: the dataset has no state or action column "
                         f"(feature map: {dataset.feature_map})")
    task = prompt if prompt is not None else episode.task
    report = EpisodeReport(index, task, episode.length)
    num_arms = infer_num_arms(_reference_pose(episode.state[0], index, 0)) if action_space != "joint" else 0
    # Joint space: an element-wise mask's absolute dims are the grippers (openpi's 6,-1,6,-1).
    conv = parse_convention(convention)
    gripper_dims = list(np.flatnonzero(~conv.delta_dims)) if conv.kind == "elementwise" else []
    baselines: dict[str, np.ndarray] = {}  # first frame of each tactile view, for the Rerun picture
    try:
        client.reset(prompt=task, robot=robot)
        for i in range(0, episode.length, horizon):
            # Only the frames a chunk is asked at are decoded (from the preceding keyframe, GOP <= 30),
            # not the H - 1 executed in between.
            frame = episode.frame(i)
            state = np.asarray(frame["state"], np.float32)
            noise = None if seed is None else chunk_noise(seed, index, i, horizon)
            cameras, tactile = frame["cameras"], frame["tactile"]
            if accepted is not None:
                cameras = {k: v for k, v in cameras.items() if k in accepted[0]}
                tactile = {k: v for k, v in tactile.items() if k in accepted[1]}
            result = client.predict(cameras, tactile or None, state, prompt=task, noise=noise,
                                    probe=probe and bool(tactile))
            for key in ("roundtrip_ms", "total_ms", "infer_ms", "queue_ms"):
                if key in result.timing:
                    report.latency_ms.setdefault(key, []).append(result.timing[key])
            reference = _reference_pose(state, index, i)
            logged = np.zeros((min(horizon, episode.length - i), CONTAINER_DIM))
            logged[:, : episode.actions.shape[1]] = episode.actions[i : i + horizon]
            if action_space == "joint":
                predicted = to_absolute(result.actions, reference, convention)
                report.chunks.append(compare_joint_chunk(predicted, logged, episode.actions.shape[1],
                                                         gripper_dims, i))
            else:
                predicted = to_absolute(result.actions, reference, convention, num_arms=num_arms)
                report.chunks.append(compare_chunk(predicted, logged, num_arms, i))
            if inspector is not None:
                for view, image in tactile.items():
                    baselines.setdefault(view, image.astype(np.float32))
                diffs = {view: np.transpose((image - baselines[view]) / 127.5, (2, 0, 1))
                         for view, image in tactile.items()}
                inspector.submit(_inspection_record(client.session, result, frame, diffs, reference,
                                                    convention, task, action_space))
    except N0ClientError as exc:
        report.error = f"{type(exc).__name__}: {exc}"
        log.error("episode %d: %s", index, report.error)
    return report


def _inspection_record(session: str, result: Any, frame: dict, diffs: dict[str, np.ndarray],
                       state: np.ndarray, convention: str, task: str, action_space: str = "ee_pose") -> Any:
    from client.inspection import InspectionRecord

    return InspectionRecord(
        session=session, step=result.step, wall_time=time.time(), cameras=frame["cameras"],
        tactile_diff=diffs, state=state.astype(np.float32), actions=result.actions,
        action_convention=convention, timing=result.timing, prompt=task, probe=result.probe,
        action_space=action_space)


def replay(dataset_root: str | Path, server: str, *, episodes: Sequence[int] | None = None,
           robot: str | None = None, prompt: str | None = None, timeout_s: float = 30.0,
           probe: bool = False, seed: int | None = None, rerun: str | None = None,
           progress: bool | None = None, curve: tuple[Any, bytes] | None = None) -> dict[str, Any]:
    """Replay episodes of a dataset against `server`; returns the JSON-ready report.

    progress: a bar on stderr (None: on a terminal only).
    curve: (client keys, server public key) for a CURVE server, as N0Client takes them."""
    from client.cli import progress as bar
    from episodes.dataset import open_dataset

    dataset = open_dataset(dataset_root)
    chosen = list(dataset.episodes if episodes is None else episodes)
    missing = sorted(set(chosen) - set(dataset.episodes))
    if missing:
        raise ValueError(f"--episodes: {missing} not in the dataset (it has {dataset.episodes})")
    inspector = None
    if rerun:
        from client.inspection import Inspector

        inspector = Inspector(rerun, app_id="n0-replay")
    reports: list[EpisodeReport] = []
    started = time.perf_counter()
    try:  # an error or Ctrl-C still closes the session (the client's exit) and the recordings
        with N0Client(server, timeout_s=timeout_s, robot=robot, curve=curve) as client:
            spec = client.describe()
            horizon, convention, action_space = spec.action_horizon, spec.action_convention, spec.action_space
            accepted = (list(spec.cameras), list(spec.tactile_views))
            features = dataset.feature_map
            not_sent = sorted({*features.cameras, *features.tactile} - {*accepted[0], *accepted[1]})
            if not_sent:
                log.info("not sent (the served model does not take them): %s", ", ".join(not_sent))
            for index in bar(chosen, "episodes", progress, unit="ep"):
                reports.append(replay_episode(client, dataset, index, horizon=horizon, convention=convention,
                                              robot=robot, prompt=prompt, probe=probe, seed=seed,
                                              inspector=inspector, accepted=accepted,
                                              action_space=action_space))
    finally:
        if inspector is not None:
            inspector.close()
    wall_s = time.perf_counter() - started
    frames = sum(r.frames for r in reports)
    merged = EpisodeReport(-1, "", frames, [c for r in reports for c in r.chunks])
    for r in reports:
        for k, v in r.latency_ms.items():
            merged.latency_ms.setdefault(k, []).extend(v)
    overall = merged.to_dict()
    overall.pop("episode"), overall.pop("task"), overall.pop("error")
    return {
        "dataset": str(dataset_root), "server": server, "model": spec.model,
        "action_convention": convention, "action_space": action_space, "action_horizon": horizon,
        "episodes": [r.to_dict() for r in reports], "overall": overall,
        "wall_s": wall_s, "frames_per_s": frames / wall_s if wall_s > 0 else 0.0, "not_sent": not_sent,
        "errors": [r.error for r in reports if r.error],
    }


def _episode_list(text: str) -> list[int]:
    """'0,2,5-7' -> [0, 2, 5, 6, 7]."""
    out: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            out.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"expected e.g. '0,2,5-7', got {text!r}") from exc
    return out


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # the session was closed on the way out (replay's `with`)
        interrupted("n0-replay", "stopped; no report written")


def _main(argv: list[str] | None) -> int:
    parser = OneLineParser(
        prog="n0-replay", description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter,
        epilog="exit status: 0 every episode replayed; 1 some request got a protocol error (listed); 2 the "
               "arguments, the dataset or the server are unusable (e.g. nothing answers at --server: "
               "reported within a few seconds), one line on stderr")
    parser.add_argument("dataset", help="LeRobot dataset root (v3.0 or v2.1)")
    parser.add_argument("--server", type=server_address, default="tcp://127.0.0.1:5556",
                        help="n0-serve address: tcp://HOST:PORT (HOST:PORT means the same)")
    parser.add_argument("--episodes", type=_episode_list, default=None, help="e.g. '0,2,5-7' (default: all)")
    parser.add_argument("--robot", default=None, help="robot / norm-stat schema name sent to the server")
    parser.add_argument("--prompt", default=None, help="override the episodes' task prompts")
    parser.add_argument("--timeout-s", type=float, default=30.0, help="per-request timeout")
    parser.add_argument("--probe", action="store_true", help="ask for the touch-removed divergence probe")
    parser.add_argument("--seed", type=int, default=None,
                        help="reproducible sampling noise per chunk (default: the server draws it)")
    parser.add_argument("--rerun", default=None, help="log to Rerun: spawn | save:DIR | connect:URL")
    parser.add_argument("--curve-secret-key", type=Path, default=None,
                        help="this client's NAME.key_secret (from n0-keys) for a CURVE server")
    parser.add_argument("--server-key", type=Path, default=None, help="the server's public NAME.key")
    parser.add_argument("--report", type=Path, default=None, help="write the JSON report here")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (it is shown when stderr is a terminal)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if bool(args.curve_secret_key) != bool(args.server_key):
        parser.error("--curve-secret-key and --server-key go together")
    try:
        if args.rerun:
            from client.inspection import parse_rerun_spec

            parse_rerun_spec(args.rerun)  # before the dataset is opened and the server asked
        curve = None
        if args.curve_secret_key:
            from client.security import load_keys

            curve = (load_keys(args.curve_secret_key, need_secret=True), load_keys(args.server_key).public)
        report = replay(args.dataset, args.server, episodes=args.episodes, robot=args.robot,
                        prompt=args.prompt, timeout_s=args.timeout_s, probe=args.probe, seed=args.seed,
                        rerun=args.rerun, progress=False if args.no_progress else None, curve=curve)
    except (ValueError, FileNotFoundError, N0ClientError) as exc:
        fail(parser.prog, str(exc))
    text = json.dumps(report, indent=2)
    if args.report:
        args.report.write_text(text + "\n")
    o = report["overall"]
    if report["action_space"] == "joint":
        errors = f"joint error median {o['joint_err_deg'].get('median', float('nan')):.2f} deg"
    else:
        errors = (f"position error median {o['pos_err_mm'].get('median', float('nan')):.1f} mm, "
                  f"rotation {o['rot_err_deg'].get('median', float('nan')):.2f} deg")
    print(f"{len(report['episodes'])} episodes, {o['chunks']} chunks, {report['frames_per_s']:.1f} frames/s; "
          f"{errors}")
    if report["errors"]:
        print("protocol errors:\n  " + "\n  ".join(report["errors"]), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
