"""Does predicted progress fall at a mistake and rise on recovery? φ̂ over held-out imperfect rollouts.

    python benchmarks/alter_heldout.py --progress-model alter/progress --annotations alter/annotations.json \\
        corpus-heldout/hil corpus-heldout/rollouts [--plot-dir docs/figures]

For every episode of the given datasets (recorded like the corpus, with seeds the progress model
never saw): φ̂_t = A(x_t, x_0) on every frame, and at each event of the episode (a correction's
start, a drop: `training.stages.corrections`, `drops`) φ̂ 3 frames before it, its lowest value in the
30 frames after, and φ̂ where the correction ends (for a drop, 30 frames on); then φ̂ on the last
frame, and the episode's outcome. The summary counts the events after which φ̂ fell, and those
after which it rose again. `--plot-dir`: one `n0-alter plot` PNG per dataset, named
`alter_progress_heldout_<category>.png` after the dataset's corpus folder (`corpus-heldout/hil/train`:
`alter_progress_heldout_hil.png`), its first six episodes with their events marked.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from episodes.dataset import open_dataset
from model.preprocess import Preprocessor
from training.alter import main as alter
from training.progress import Observations, load_progress_model, score_pairs
from training.stages import EpisodeSignals, corrections, drops

AFTER = 30  # frames looked at after an event
BEFORE = 3


def plot_name(root: str | Path) -> str:
    """The category a dataset's figure is named after: its corpus folder (a split's parent)."""
    root = Path(root)
    return root.parent.name if root.name in ("train", "holdout") else root.name


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", nargs="+")
    p.add_argument("--progress-model", required=True)
    p.add_argument("--annotations", required=True)
    p.add_argument("--plot-dir", type=Path, default=None)
    args = p.parse_args()
    model = load_progress_model(args.progress_model)
    pre = Preprocessor.from_checkpoint(args.progress_model, model.backbone.config, model.backbone.deploy)
    fell = rose = events = 0
    for root in args.data:
        ds = open_dataset(root)
        obs = Observations([ds], pre, model.cameras)
        print(f"{root}:")
        for i in ds.episodes:
            ep = ds.episode(i)
            n = ep.length
            phi = score_pairs(model, obs, 0, i, np.arange(n), np.zeros(n, int))
            signals = EpisodeSignals.from_episode(ep)
            found = [("correction", a, b) for a, b in corrections(signals)]
            found += [("drop", t, min(n - 1, t + AFTER)) for t in drops(signals)]
            parts = []
            for kind, start, end in sorted(found, key=lambda e: e[1]):
                before = float(phi[max(0, start - BEFORE)])
                low = float(phi[start:min(n, start + AFTER)].min())
                after = float(phi[min(end, n - 1)])
                events += 1
                fell += low < before - 0.02
                rose += after > low + 0.02
                parts.append(f"{kind} at {start}: {before:.2f} -> min {low:.2f} -> {after:.2f} at {end}")
            outcome = ds.episode_meta(i).get("outcome", "?")
            print(f"  episode {i} ({outcome}): φ̂ max {phi.max():.2f}, last {phi[-1]:.2f}; "
                  + ("; ".join(parts) if parts else "no event"))
        if args.plot_dir is not None:
            args.plot_dir.mkdir(parents=True, exist_ok=True)
            alter(["plot", root, "--progress-model", args.progress_model, "--annotations", args.annotations,
                   "--episodes", ",".join(str(e) for e in ds.episodes[:6]),
                   "--title", f"predicted progress, held-out {plot_name(root)} episodes "
                              f"({'/'.join(Path(root).parts[-3:])})",
                   "--out", str(args.plot_dir / f"alter_progress_heldout_{plot_name(root)}.png"),
                   "--no-progress"])
    print(json.dumps({"events": events, "fell": fell, "rose_again": rose}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
