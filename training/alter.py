"""`n0-alter`: ALTER end to end on LeRobot datasets (docs/training.md, "ALTER").

    n0-alter annotate DEMOS --template tasks/grasp/stages.json --out alter/annotations.json
    n0-alter train-progress --annotations alter/annotations.json --events ROLLOUTS HIL \\
        --init model/assets/grasp-tiny --out alter/progress --steps 2000
    n0-alter label DEMOS ROLLOUTS HIL --progress-model alter/progress --annotations alter/annotations.json
    n0-alter plot ROLLOUTS --episodes 0,3 --progress-model alter/progress \\
        --annotations alter/annotations.json --out alter/progress.png [--rerun save:alter/rrd]

then `n0-train --data DEMOS --data ROLLOUTS --data HIL --advantage ...` trains the policy on the
labels, and the checkpoint asks `n0-serve` for the positive tag.

`annotate` segments every episode of the clean demonstrations (`training.stages`) and writes the
intervals and the duration-calibrated stage weights; `train-progress` trains the pairwise progress
model (`training.progress`) on demonstration pairs and the events (drops, corrections) found in the
`--events` datasets; `label` scores every frame of every given dataset and writes the label sidecar
(`episodes.labels`) into each; `plot` draws φ̂ over chosen episodes.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from client.cli import HelpFormatter, fail, progress
from episodes.layout import category_from_notes

# ---------------------------------------------------------------------------------------------
# annotate


def annotate_command(args: argparse.Namespace) -> int:
    from episodes.dataset import open_dataset
    from training.stages import AnnotationError, EpisodeSignals, TaskTemplate, annotate, stage_weights

    template = TaskTemplate.load(args.template)
    out: dict[str, Any] = {"template": template.names, "template_file": str(args.template), "datasets": {}}
    annotated = []
    failed = {}
    for root in args.data:
        ds = open_dataset(root)
        per_episode = {}
        for index in progress(
            ds.episodes, f"annotating {Path(root).name}", None if args.bar else False, unit="ep"
        ):
            signals = EpisodeSignals.from_episode(ds.episode(index))
            try:
                intervals = annotate(signals, template)
            except AnnotationError as exc:
                failed[f"{root}:{index}"] = str(exc)
                continue
            per_episode[str(index)] = [[iv.stage, iv.start, iv.end] for iv in intervals]
            annotated.append(intervals)
        out["datasets"][str(Path(root).resolve())] = per_episode
    if not annotated:
        fail(
            "n0-alter annotate",
            f"no episode could be annotated ({len(failed)} failed: {next(iter(failed.values()), '')})",
        )
    weights = stage_weights(annotated, len(template.stages))
    out["weights"] = weights.tolist()
    out["failed"] = failed
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    durations = np.array([[iv.end - iv.start for iv in a] for a in annotated])
    print(f"{len(annotated)} demonstrations annotated, {len(failed)} refused; stage weights:")
    for k, name in enumerate(template.names):
        print(
            f"  {name:12s} w {weights[k]:.3f}  mean {durations[:, k].mean():6.1f} frames "
            f"(min {durations[:, k].min()}, max {durations[:, k].max()})"
        )
    return 0


def _load_annotations(path: str | Path) -> dict[str, Any]:
    data = json.loads(Path(path).read_text())
    for key in ("template", "weights", "datasets"):
        if key not in data:
            raise ValueError(f"{path}: not an n0-alter annotation file (no {key!r})")
    return data


# ---------------------------------------------------------------------------------------------
# train-progress


def stage_weights_for(annotations: dict[str, Any], targets: str) -> np.ndarray:
    """The stage weights progress targets use: ALTER's duration-calibrated ones, or (the χ0-style
    stage-advantage baseline) every stage an equal share."""
    weights = np.asarray(annotations["weights"], np.float64)
    if targets == "chi0":
        return np.full(weights.size, 1.0 / weights.size)
    return weights


def _pairs_sources(annotations: dict[str, Any], event_roots: Sequence[str], targets: str = "alter"
                   ) -> tuple[list, list, list]:
    """(datasets, demonstration pairs' sources (dataset, episode, φ), events (dataset, episode, a, b, y))."""
    from episodes.dataset import open_dataset
    from training.stages import EpisodeSignals, StageInterval, event_pairs
    from training.stages import progress as stage_progress

    weights = stage_weights_for(annotations, targets)
    datasets, demos, events = [], [], []
    for root, episodes in annotations["datasets"].items():
        ds = open_dataset(root)
        datasets.append(ds)
        for index, intervals in episodes.items():
            ivs = [StageInterval(*iv) for iv in intervals]
            demos.append(
                (len(datasets) - 1, int(index), stage_progress(ivs, weights, ds.episode(int(index)).length))
            )
    for root in event_roots if targets == "alter" else ():  # the χ0-style baseline has no events
        ds = open_dataset(root)
        datasets.append(ds)
        for index in ds.episodes:
            for pair in event_pairs(EpisodeSignals.from_episode(ds.episode(index))):
                events.append((len(datasets) - 1, index, pair.a, pair.b, pair.y))
    return datasets, demos, events


def train_progress_command(args: argparse.Namespace) -> int:
    import model as n0
    from model.preprocess import Preprocessor
    from training.progress import Observations, PairwiseProgress, save_progress_model, train_progress_model

    annotations = _load_annotations(args.annotations)
    datasets, demos, events = _pairs_sources(annotations, args.events or [], args.targets)
    policy = n0.load(args.init)
    pre = Preprocessor.from_checkpoint(policy.checkpoint_dir, policy.config, policy.deploy)
    model = PairwiseProgress.from_policy(policy)
    obs = Observations(datasets, pre, policy.config.cameras, args.cache_dir)
    print(
        f"progress model from {args.init}: {sum(p.numel() for p in model.parameters()):,} parameters; "
        f"{len(demos)} demonstrations, {len(events)} event pairs"
    )
    log = train_progress_model(
        model,
        obs,
        demos,
        events,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        progress=None if args.bar else False,
    )
    info = {
        "init": str(args.init),
        "annotations": str(args.annotations),
        "events": list(args.events or []),
        "targets": args.targets,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "demonstrations": len(demos),
        "event_pairs": len(events),
        "final_loss": float(np.mean([r["loss"] for r in log[-20:]])),
    }
    save_progress_model(model, args.out, info)
    (Path(args.out) / "train_log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))
    print(
        f"saved {args.out}: loss {log[0]['loss']:.4f} -> {info['final_loss']:.4f} (mean of the last 20 "
        f"steps), {log[-1]['s']:.0f} s"
    )
    return 0


# ---------------------------------------------------------------------------------------------
# label


def label_command(args: argparse.Namespace) -> int:
    from episodes.dataset import open_dataset
    from model.preprocess import Preprocessor
    from training.advantage import (
        HORIZON,
        RECOVERY_REFERENCES,
        recovery_offset,
        score_episode,
        thresholds,
        write_advantage_labels,
    )
    from training.progress import Observations, load_progress_model, score_pairs

    annotations = _load_annotations(args.annotations)
    info = json.loads((Path(args.progress_model) / "progress.json").read_text())
    weights = stage_weights_for(annotations, info.get("targets", "alter"))
    names = annotations["template"]
    model = load_progress_model(args.progress_model)
    cfg = model.backbone.config
    pre = Preprocessor.from_checkpoint(args.progress_model, cfg, model.backbone.deploy)
    datasets = [open_dataset(root) for root in args.data]
    obs = Observations(datasets, pre, cfg.cameras, args.cache_dir)
    references = _clean_references(annotations, datasets)
    all_scores = []
    per_dataset = []
    for d, ds in enumerate(datasets):
        scores = []
        for index in progress(
            ds.episodes, f"labelling {ds.root.name}", None if args.bar else False, unit="ep"
        ):
            length = ds.episode(index).length

            def score(a, b, d=d, index=index):
                return score_pairs(model, obs, d, index, np.asarray(a), np.asarray(b))

            offset = 0.0
            if category_from_notes(ds.episode_meta(index).get("notes")) == "recovery" and references:
                starts = [
                    float(_cross_score(model, obs, (d, index), ref))
                    for ref in references[:RECOVERY_REFERENCES]
                ]
                offset = recovery_offset(starts)
            scores.append(score_episode(index, length, score, weights, offset, args.horizon or HORIZON))
        per_dataset.append(scores)
        all_scores.extend(scores)
    q = thresholds(all_scores, len(names), args.rho)
    for ds, scores in zip(datasets, per_dataset, strict=True):
        meta = {
            "rho": args.rho,
            "horizon": args.horizon or HORIZON,
            "stages": names,
            "weights": weights.tolist(),
            "progress_model": str(Path(args.progress_model).resolve()),
            "annotations": str(args.annotations),
        }
        write_advantage_labels(ds.root, scores, q, meta)
    stage = np.concatenate([s.stage for s in all_scores])
    from training.advantage import labels as label_of

    positive = np.concatenate([label_of(s, q) for s in all_scores])
    print(f"labelled {sum(len(s) for s in per_dataset)} episodes, {stage.size} frames; per stage:")
    for k, name in enumerate(names):
        n = int(np.sum(stage == k))
        share = float(positive[stage == k].mean()) if n else float("nan")
        print(f"  {name:12s} {n:7d} frames  positive {share:.2f}  threshold {q[k]:.4f}")
    print("per dataset:")
    for ds, scores in zip(datasets, per_dataset, strict=True):
        frames = np.concatenate([label_of(s, q) for s in scores]) if scores else np.zeros(0, bool)
        print(f"  {ds.root}: {len(scores)} episodes, {frames.size} frames, positive {frames.mean():.2f}")
    return 0


def _clean_references(annotations: dict[str, Any], datasets: Sequence[Any]) -> list[tuple[int, int]]:
    """(dataset index, episode) of annotated clean demonstrations among `datasets`."""
    roots = {str(ds.root.resolve()): d for d, ds in enumerate(datasets)}
    out = []
    for root, episodes in annotations["datasets"].items():
        if root in roots:
            out.extend((roots[root], int(e)) for e in episodes)
    return out


def _cross_score(model: Any, obs: Any, a: tuple[int, int], b: tuple[int, int]) -> float:
    """A(first frame of episode a, first frame of episode b), the two possibly of other datasets."""
    import torch

    ia, ma = obs.images(a[0], a[1], [0])
    ib, mb = obs.images(b[0], b[1], [0])
    tokens, mask = obs.tokens(*a)
    with torch.no_grad():
        return float(model(ia, ma, ib, mb, torch.from_numpy(tokens[None]), torch.from_numpy(mask[None]))[0])


# ---------------------------------------------------------------------------------------------
# plot


def plot_command(args: argparse.Namespace) -> int:
    import cv2

    from episodes.dataset import open_dataset
    from model.preprocess import Preprocessor
    from training.progress import Observations, load_progress_model, score_pairs

    annotations = _load_annotations(args.annotations)
    edges = np.cumsum(annotations["weights"])[:-1]
    model = load_progress_model(args.progress_model)
    cfg = model.backbone.config
    pre = Preprocessor.from_checkpoint(args.progress_model, cfg, model.backbone.deploy)
    ds = open_dataset(args.data)
    obs = Observations([ds], pre, cfg.cameras, None)
    curves = {}
    for index in args.episodes or ds.episodes[:4]:
        length = ds.episode(index).length
        t = np.arange(length)
        curves[index] = score_pairs(model, obs, 0, index, t, np.zeros(length, int))
    image = _progress_figure(curves, edges, {i: str(ds.episode_meta(i).get("outcome", "?")) for i in curves},
                             title=f"predicted progress, {_dataset_name(ds.root)}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if args.rerun:
        import rerun as rr

        kind, _, target = args.rerun.partition(":")
        rec = rr.RecordingStream("n0-alter", recording_id=f"progress-{ds.root.name}")
        if kind == "save":
            Path(target).mkdir(parents=True, exist_ok=True)
            rec.save(str(Path(target) / f"progress-{ds.root.name}.rrd"))
        else:
            rec.spawn()
        for index, curve in curves.items():
            for t, value in enumerate(curve):
                rec.set_time("frame", sequence=t)
                rec.log(f"progress/episode_{index}", rr.Scalars([float(value)]))
        rec.flush()
    print(f"wrote {args.out}: predicted progress of episodes {list(curves)}")
    return 0


# ---------------------------------------------------------------------------------------------


def _dataset_name(root: Path) -> str:
    """A dataset's name for a title: its folder, with the parent's where the folder is a split."""
    return f"{root.parent.name}/{root.name}" if root.name in ("train", "holdout") else root.name


def _progress_figure(curves: dict[int, np.ndarray], edges: np.ndarray, outcomes: dict[int, str],
                     title: str) -> np.ndarray:
    """An RGB image of φ̂ over frames per episode, stage boundaries as grey lines, 0 and 1 marked."""
    import cv2

    width, height, left, right, top, bottom = 960, 420, 60, 20, 40, 40
    image = np.full((height, width, 3), 255, np.uint8)
    values = np.concatenate(list(curves.values()))
    low, high = min(-0.1, float(values.min())), max(1.0, float(values.max()))
    longest = max(c.size for c in curves.values())

    def y_of(v: float | np.ndarray) -> np.ndarray:
        return height - bottom - (np.asarray(v) - low) / (high - low) * (height - top - bottom)

    for edge in edges:
        y = int(y_of(edge))
        cv2.line(image, (left, y), (width - right, y), (225, 225, 225), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for v in (0.0, 1.0):
        y = int(y_of(v))
        cv2.line(image, (left, y), (width - right, y), (120, 120, 120), 1)
        cv2.putText(image, f"{v:.0f}", (left - 20, y + 4), font, 0.45, (80, 80, 80), 1, cv2.LINE_AA)
    colours = [(200, 80, 40), (40, 140, 40), (40, 60, 200), (160, 40, 160), (20, 160, 170), (120, 120, 120),
               (230, 160, 0), (0, 0, 0)]
    for k, (index, curve) in enumerate(curves.items()):
        colour = colours[k % len(colours)]
        x = left + np.arange(curve.size) * (width - left - right) / max(1, longest - 1)
        pts = np.stack([x, y_of(curve)], axis=1).astype(np.int32)
        cv2.polylines(image, [pts], False, colour, 2, cv2.LINE_AA)
        cv2.putText(image, f"episode {index} ({outcomes[index]})", (width - right - 220, top + 18 + 18 * k),
                    font, 0.45, colour, 1, cv2.LINE_AA)
    cv2.rectangle(image, (left, top), (width - right, height - bottom), (0, 0, 0), 1)
    cv2.putText(image, title, (left, top - 12), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(image, f"frame (0..{longest - 1}); grey lines: stage boundaries", (left, height - 12), font,
                0.45, (80, 80, 80), 1, cv2.LINE_AA)
    return image


def _episodes(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--episodes: expected e.g. '0,3', got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="n0-alter", description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    a = sub.add_parser("annotate", help="stage-annotate clean demonstrations", formatter_class=HelpFormatter)
    a.add_argument("data", nargs="+", help="datasets of clean demonstrations")
    a.add_argument("--template", required=True, help="the task's stage template (JSON)")
    a.add_argument("--out", required=True, help="the annotation file to write (JSON)")
    t = sub.add_parser(
        "train-progress", help="train the pairwise progress model", formatter_class=HelpFormatter
    )
    t.add_argument("--annotations", required=True)
    t.add_argument(
        "--events", nargs="*", default=[], help="datasets whose drops and corrections give event pairs"
    )
    t.add_argument("--init", required=True, help="the policy checkpoint whose prefix starts the encoder")
    t.add_argument("--out", required=True)
    t.add_argument("--steps", type=int, default=1000)
    t.add_argument("--batch-size", type=int, default=16)
    t.add_argument("--lr", type=float, default=1e-4)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--targets", choices=("alter", "chi0"), default="alter",
                   help="progress targets: ALTER's (duration-calibrated stages and event pairs) or the "
                        "chi0-style stage-advantage baseline's (every stage an equal share, elapsed time "
                        "within it, no events); label uses the same stage spans")
    lab = sub.add_parser(
        "label", help="write advantage labels beside datasets", formatter_class=HelpFormatter
    )
    lab.add_argument("data", nargs="+")
    lab.add_argument("--progress-model", required=True, help="the trained progress model's directory")
    lab.add_argument("--annotations", required=True)
    lab.add_argument("--rho", type=float, default=0.3, help="share of each stage's frames labelled positive")
    lab.add_argument("--horizon", type=int, default=None, help="H of the local change (default 50)")
    pl = sub.add_parser("plot", help="plot predicted progress over episodes", formatter_class=HelpFormatter)
    pl.add_argument("data")
    pl.add_argument("--episodes", type=_episodes, default=None)
    pl.add_argument("--progress-model", required=True)
    pl.add_argument("--annotations", required=True)
    pl.add_argument("--out", required=True, help="PNG to write")
    pl.add_argument("--rerun", default=None, help="also log the curves to Rerun: spawn | save:DIR")
    for sp in (a, t, lab, pl):
        sp.add_argument("--cache-dir", default=None, help="decoded-frame cache (default: memory)")
        sp.add_argument(
            "--no-progress", dest="bar", action="store_false", help="no progress bar (shown on a terminal)"
        )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    commands = {
        "annotate": annotate_command,
        "train-progress": train_progress_command,
        "label": label_command,
        "plot": plot_command,
    }
    try:
        return commands[args.command](args)
    except (ValueError, FileNotFoundError) as exc:
        fail(f"n0-alter {args.command}", str(exc))
    return 2


if __name__ == "__main__":
    sys.exit(main())
