"""ALTER's progress model on the grasp task, a first look at small scale: how well φ̂ tracks the
annotated progress of held-out demonstrations, and what it does over staged-recovery episodes.

    python benchmarks/alter_progress.py --out /tmp/alter-first-look --steps 400

Records 20 expert demonstrations (seeds 0-19), 5 held out (20-24) and 10 staged-recovery episodes
(100-109, missed and dropped in turn), annotates the demonstrations, trains the pairwise progress
model from `grasp-tiny` with the recovery episodes' corrections as event pairs, then prints, per
held-out demonstration, the Spearman correlation of φ̂_t = A(x_t, x_0) with the annotation's φ_t
and their mean absolute difference, and φ̂ at five points of each of four recovery episodes; the
plot goes to OUT/recovery.png.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from episodes.dataset import open_dataset
from model.preprocess import Preprocessor
from tasks.make_dataset import write_dataset
from training.alter import main as alter
from training.progress import Observations, load_progress_model, score_pairs
from training.stages import EpisodeSignals, TaskTemplate, annotate
from training.stages import progress as stage_progress

REPO = Path(__file__).resolve().parent.parent
TEMPLATE = REPO / "tasks" / "grasp" / "stages.json"


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--init", default=str(REPO / "model" / "assets" / "grasp-tiny"))
    args = parser.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    if not (out / "demos" / "meta" / "info.json").exists():
        write_dataset(out / "demos", seeds=range(20), progress=False)
        write_dataset(out / "heldout", seeds=range(20, 25), progress=False)
        write_dataset(out / "recovery", seeds=range(100, 110), recovery="mixed", progress=False)
    print(f"corpus: {time.perf_counter() - started:.0f} s")
    alter(["annotate", str(out / "demos"), "--template", str(TEMPLATE), "--out", str(out / "ann.json"),
           "--no-progress"])
    alter(["train-progress", "--annotations", str(out / "ann.json"), "--events", str(out / "recovery"),
           "--init", args.init, "--out", str(out / "pm"), "--steps", str(args.steps), "--batch-size", "16",
           "--lr", "3e-4", "--no-progress"])
    model = load_progress_model(out / "pm")
    pre = Preprocessor.from_checkpoint(out / "pm", model.backbone.config, model.backbone.deploy)
    weights = np.asarray(json.loads((out / "ann.json").read_text())["weights"])
    template = TaskTemplate.load(TEMPLATE)
    held = open_dataset(out / "heldout")
    obs = Observations([held], pre, model.cameras)
    rows = []
    for i in held.episodes:
        n = held.episode(i).length
        t = np.arange(n)
        phi_hat = score_pairs(model, obs, 0, i, t, np.zeros(n, int))
        phi = stage_progress(annotate(EpisodeSignals.from_episode(held.episode(i)), template), weights, n)
        rows.append((spearman(phi_hat, phi), float(np.mean(np.abs(phi_hat - phi)))))
    print("held-out demonstrations: Spearman(φ̂, φ)", [round(r[0], 3) for r in rows],
          "mean |φ̂ - φ|", [round(r[1], 3) for r in rows])
    recovery = open_dataset(out / "recovery")
    obs = Observations([recovery], pre, model.cameras)
    for i in recovery.episodes[:4]:
        n = recovery.episode(i).length
        t = np.arange(n)
        phi_hat = score_pairs(model, obs, 0, i, t, np.zeros(n, int))
        notes = json.loads(recovery.episode_meta(i)["notes"])
        points = [round(float(phi_hat[int(q * (n - 1))]), 3) for q in (0, 0.25, 0.5, 0.75, 1)]
        print(f"recovery episode {i} ({notes['error']}, {recovery.episode_meta(i)['outcome']}): φ̂ at 0, 25, "
              f"50, 75, 100 % of the episode: {points}")
    alter(["plot", str(out / "recovery"), "--episodes", "0,1,2,3", "--progress-model", str(out / "pm"),
           "--annotations", str(out / "ann.json"), "--out", str(out / "recovery.png"), "--no-progress"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
