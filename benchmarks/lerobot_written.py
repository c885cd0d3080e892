"""Round trip through LeRobot's own dataset writer: copy episodes of a dataset into a new one that
`lerobot.datasets.lerobot_dataset.LeRobotDataset` writes (create, add_frame, save_episode,
finalize), then read it back with `episodes.dataset` and run n0-check on it.

    python benchmarks/lerobot_written.py SRC OUT [--vcodec libsvtav1|h264 | --images] [--episodes 2]

Needs `lerobot` installed (it is not a dependency of this project). Prints, per episode, whether
state and actions came back bit for bit, and the mean absolute pixel difference of sampled frames
against the source (the writer's lossy video encoding); then n0-check's verdict.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from episodes.check import check_dataset
from episodes.dataset import open_dataset


def stream(frame: dict, name: str) -> np.ndarray:
    """A camera's or a tactile view's image in an `episodes.dataset` frame."""
    return frame["cameras"][name] if name in frame["cameras"] else frame["tactile"][name]


def write_with_lerobot(src_root: Path, out: Path, vcodec: str, episodes: int, images: bool = False) -> None:
    """`images`: every stream as dtype `image` (PNG in the parquet files, LeRobot's use_videos=False)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = open_dataset(src_root)
    streams = {**src.feature_map.cameras, **src.feature_map.tactile}
    sample = src.episode(src.episodes[0])
    first = sample.frame(0)
    features: dict = {
        "observation.state": {"dtype": "float32", "shape": (sample.state.shape[1],), "names": None},
        "action": {"dtype": "float32", "shape": (sample.actions.shape[1],), "names": None},
    }
    for name, key in streams.items():
        image = stream(first, name)
        features[key] = {"dtype": "image" if images else "video", "shape": image.shape,
                         "names": ["height", "width", "channels"]}
    shutil.rmtree(out, ignore_errors=True)
    ds = LeRobotDataset.create("local/round-trip", fps=int(src.fps), features=features, root=out,
                               robot_type=src.info.get("robot_type"), use_videos=not images, vcodec=vcodec)
    for index in src.episodes[:episodes]:
        ep = src.episode(index)
        for t in range(ep.length):
            frame = ep.frame(t)
            row = {"observation.state": np.asarray(ep.state[t], np.float32),
                   "action": np.asarray(ep.actions[t], np.float32), "task": ep.task}
            for name, key in streams.items():
                row[key] = stream(frame, name)
            ds.add_frame(row)
        ds.save_episode()
    ds.finalize()


def compare(src_root: Path, out: Path) -> None:
    src, got = open_dataset(src_root), open_dataset(out)
    print(f"{out}: {got.version}, {got.fps:g} fps, episodes {got.episodes}, streams "
          f"{sorted({**got.feature_map.cameras, **got.feature_map.tactile})}")
    for index in got.episodes:
        a, b = src.episode(index), got.episode(index)
        exact = (a.length == b.length and np.array_equal(a.state, b.state)
                 and np.array_equal(a.actions, b.actions))
        diffs = []
        for t in sorted({0, 1, 29, 30, 31, b.length // 2, b.length - 1}):
            fa, fb = a.frame(t), b.frame(t)
            for kind in ("cameras", "tactile"):
                diffs += [float(np.abs(fa[kind][k].astype(int) - fb[kind][k].astype(int)).mean())
                          for k in fa[kind]]
        print(f"  episode {index}: {b.length} frames, state and actions {'equal' if exact else 'DIFFER'}, "
              f"mean |pixel difference| up to {max(diffs):.2f}")
    violations = check_dataset(out)
    print(f"n0-check: {'OK' if not violations else f'{len(violations)} violation(s)'}")
    for v in violations:
        print(f"  {v.code}: {v.message}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("src", type=Path, help="a dataset this project reads")
    parser.add_argument("out", type=Path, help="where LeRobot writes the copy (replaced)")
    parser.add_argument("--vcodec", default="libsvtav1", help="LeRobot's vcodec (its default: libsvtav1)")
    parser.add_argument("--images", action="store_true", help="streams as dtype image instead of video")
    parser.add_argument("--episodes", type=int, default=2)
    args = parser.parse_args(argv)
    write_with_lerobot(args.src, args.out, args.vcodec, args.episodes, args.images)
    compare(args.src, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
