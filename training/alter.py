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

from client.cli import HelpFormatter, fail, interrupted, progress
from episodes.layout import category_from_notes

# L_prog's pair settings (training.progress; repeated so that --help needs no torch)
EVENT_FRACTION, MARGIN, EVENT_WEIGHT, ANCHOR_FRACTION = 0.05, 0.02, 0.1, 0.25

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
    """(datasets, demonstration pairs' sources (dataset, episode, φ), events (dataset, episode, a, b, y,
    kind))."""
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
                events.append((len(datasets) - 1, index, pair.a, pair.b, pair.y, pair.kind))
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
    kinds = sorted({kind for *_, kind in events})
    log = train_progress_model(
        model,
        obs,
        demos,
        [event[:5] for event in events],
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        event_fraction=args.event_fraction,
        margin=args.margin,
        event_weight=args.event_weight,
        anchor_fraction=args.anchor_fraction,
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
        "event_pairs_by_kind": {kind: sum(e[5] == kind for e in events) for kind in kinds},
        "event_fraction": args.event_fraction,
        "margin": args.margin,
        "event_weight": args.event_weight,
        "anchor_fraction": args.anchor_fraction,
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


def _score_datasets(args: argparse.Namespace, verb: str
                    ) -> tuple[Any, list[Any], list[list[Any]], np.ndarray]:
    """Score every frame of every episode of ``args.data`` with the progress model (φ̂, r̂, stage):
    (annotations, datasets, scores per dataset, the stage weights)."""
    from episodes.dataset import open_dataset
    from model.preprocess import Preprocessor
    from training.advantage import HORIZON, RECOVERY_REFERENCES, recovery_offset, score_episode
    from training.progress import Observations, load_progress_model, score_pairs

    annotations = _load_annotations(args.annotations)
    info = json.loads((Path(args.progress_model) / "progress.json").read_text())
    weights = stage_weights_for(annotations, info.get("targets", "alter"))
    model = load_progress_model(args.progress_model)
    cfg = model.backbone.config
    pre = Preprocessor.from_checkpoint(args.progress_model, cfg, model.backbone.deploy)
    datasets = [open_dataset(root) for root in args.data]
    obs = Observations(datasets, pre, cfg.cameras, args.cache_dir)
    references = _clean_references(annotations, datasets)
    print(f"scoring {sum(len(ds.episodes) for ds in datasets)} episodes of {len(datasets)} dataset(s) with "
          f"{args.progress_model}", flush=True)
    per_dataset = []
    for d, ds in enumerate(datasets):
        scores = []
        for index in progress(ds.episodes, f"{verb} {ds.root.name}", None if args.bar else False, unit="ep"):
            length = ds.episode(index).length

            def score(a, b, d=d, index=index):
                return score_pairs(model, obs, d, index, np.asarray(a), np.asarray(b))

            offset = 0.0
            if category_from_notes(ds.episode_meta(index).get("notes")) == "recovery" and references:
                starts = [float(_cross_score(model, obs, (d, index), ref))
                          for ref in references[:RECOVERY_REFERENCES]]
                offset = recovery_offset(starts)
            scores.append(score_episode(index, length, score, weights, offset, args.horizon or HORIZON))
        per_dataset.append(scores)
    return annotations, datasets, per_dataset, weights


def label_command(args: argparse.Namespace) -> int:
    from training.advantage import HORIZON, thresholds, write_advantage_labels

    annotations, datasets, per_dataset, weights = _score_datasets(args, "labelling")
    names = annotations["template"]
    all_scores = [s for scores in per_dataset for s in scores]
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
    for line in stage_summary(names, stage, positive, q):
        print(line)
    print("per dataset:")
    for ds, scores in zip(datasets, per_dataset, strict=True):
        frames = np.concatenate([label_of(s, q) for s in scores]) if scores else np.zeros(0, bool)
        share = f"positive {frames.mean():.2f}" if frames.size else "no samples"
        print(f"  {ds.root}: {len(scores)} episodes, {frames.size} frames, {share}")
    return 0


# ---------------------------------------------------------------------------------------------
# check


def auc(positives: Sequence[float], negatives: Sequence[float]) -> float:
    """The area under the ROC curve of a score separating `positives` from `negatives`: the chance
    that a random positive scores above a random negative (ties count half; Mann-Whitney U)."""
    p, n = np.asarray(positives, np.float64), np.asarray(negatives, np.float64)
    if p.size == 0 or n.size == 0:
        raise ValueError(f"auc: needs both classes, got {p.size} positives and {n.size} negatives")
    above = (p[:, None] > n[None, :]).sum() + 0.5 * (p[:, None] == n[None, :]).sum()
    return float(above / (p.size * n.size))


def auc_interval(positives: Sequence[float], negatives: Sequence[float], level: float = 0.95,
                 resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """A percentile bootstrap interval of `auc`, each class resampled on its own: with a few dozen
    episodes an AUC is coarse, and the interval says how coarse."""
    p, n = np.asarray(positives, np.float64), np.asarray(negatives, np.float64)
    rng = np.random.default_rng(seed)
    values = [auc(rng.choice(p, p.size), rng.choice(n, n.size)) for _ in range(resamples)]
    tail = 100 * (1 - level) / 2
    return float(np.percentile(values, tail)), float(np.percentile(values, 100 - tail))


POLICY_CATEGORIES = ("autonomous", "hil")  # episodes a policy drove: the ones success must be told from


def check_labels(rows: Sequence[dict[str, Any]], min_auc: float) -> dict[str, Any]:
    """The label check on scored held-out episodes (`rows`: category, success, positive, frames,
    final_progress, mean_local_change each): demonstrations must get a larger share of positive
    frames than failing policy episodes, and the final φ̂ of policy episodes must separate success
    from failure with an AUC of at least `min_auc`. Returns the figures and `passed`, `reasons`."""
    def share(selected: list[dict[str, Any]]) -> float | None:
        frames = sum(r["frames"] for r in selected)
        return None if not frames else sum(r["positive"] for r in selected) / frames

    demos = [r for r in rows if r["category"] == "demonstration"]
    policy = [r for r in rows if r["category"] in POLICY_CATEGORIES]
    won, lost = [r for r in policy if r["success"]], [r for r in policy if not r["success"]]
    result: dict[str, Any] = {
        "episodes": {"demonstration": len(demos), "policy_success": len(won), "policy_failure": len(lost)},
        "positive_share": {"demonstration": share(demos), "policy_success": share(won),
                           "policy_failure": share(lost)},
        "auc_final_progress": None, "auc_final_progress_95": None, "auc_mean_local_change": None,
        "auc_positive_share": None, "min_auc": min_auc,
    }
    if all("stage_frames" in r for r in rows):  # where the positives fall: each group's share per stage
        result["positive_share_by_stage"], result["frames_by_stage"] = {}, {}
        for name, group in (("demonstration", demos), ("policy_success", won), ("policy_failure", lost)):
            frames = np.sum([r["stage_frames"] for r in group], axis=0).astype(int) if group else []
            positive = np.sum([r["stage_positive"] for r in group], axis=0) if group else []
            result["frames_by_stage"][name] = [int(f) for f in frames]
            result["positive_share_by_stage"][name] = [None if not f else float(n / f)
                                                       for f, n in zip(frames, positive, strict=True)]
    reasons = []
    if won and lost:
        won_final, lost_final = [r["final_progress"] for r in won], [r["final_progress"] for r in lost]
        result["auc_final_progress"] = auc(won_final, lost_final)
        result["auc_final_progress_95"] = auc_interval(won_final, lost_final)
        result["auc_mean_local_change"] = auc([r["mean_local_change"] for r in won],
                                              [r["mean_local_change"] for r in lost])
        result["auc_positive_share"] = auc([r["positive"] / r["frames"] for r in won],
                                           [r["positive"] / r["frames"] for r in lost])
        if result["auc_final_progress"] < min_auc:
            reasons.append(f"final progress separates policy successes from failures with AUC "
                           f"{result['auc_final_progress']:.2f} < {min_auc}")
    else:
        reasons.append(f"needs policy episodes of both outcomes ({len(won)} successes, {len(lost)} failures)")
    d, f = result["positive_share"]["demonstration"], result["positive_share"]["policy_failure"]
    if d is None or f is None:
        reasons.append("needs demonstrations and failing policy episodes to compare positive shares")
    elif not d > f:
        reasons.append(f"demonstrations got fewer positives ({d:.2f}) than failing policy episodes ({f:.2f})")
    result["passed"], result["reasons"] = not reasons, reasons
    return result


def check_command(args: argparse.Namespace) -> int:
    from episodes.labels import read_labels
    from training.advantage import labels as label_of
    from training.advantage import thresholds

    annotations, datasets, per_dataset, _ = _score_datasets(args, "checking")
    names = annotations["template"]
    if args.thresholds_from:
        stored = read_labels(args.thresholds_from)[1].get("thresholds") or []
        if len(stored) != len(names):
            raise ValueError(f"--thresholds-from {args.thresholds_from}: {len(stored)} thresholds for "
                             f"{len(names)} stages; label the corpus with these annotations first")
        q = np.array([np.nan if v is None else float(v) for v in stored])
    else:
        q = thresholds([s for scores in per_dataset for s in scores], len(names), args.rho)
    rows = []
    for ds, scores in zip(datasets, per_dataset, strict=True):
        last = max(1, round(ds.fps))  # the final second
        for sc in scores:
            meta = ds.episode_meta(sc.episode)
            positive = label_of(sc, q)
            rows.append({"dataset": str(ds.root), "episode": sc.episode,
                         "category": category_from_notes(meta.get("notes")),
                         "success": meta.get("outcome") == "success",
                         "positive": int(positive.sum()), "frames": int(sc.progress.size),
                         "stage_frames": np.bincount(sc.stage, minlength=len(names)).tolist(),
                         "stage_positive": np.bincount(sc.stage, weights=positive,
                                                       minlength=len(names)).astype(int).tolist(),
                         "final_progress": float(sc.progress[-last:].mean()),
                         "mean_local_change": float(sc.local_change.mean())})
    result = check_labels(rows, args.min_auc)
    result.update(progress_model=str(args.progress_model),
                  thresholds=[None if np.isnan(v) else float(v) for v in q],
                  thresholds_from=args.thresholds_from, rows=rows)
    shares = result["positive_share"]
    print("positive share: " + ", ".join(
        f"{k} {'-' if v is None else f'{v:.2f}'} ({result['episodes'][k]} ep)" for k, v in shares.items()))
    print("positive share per stage (frames): demonstration / policy success / policy failure")
    for k, name in enumerate(names):
        cells = []
        for group in ("demonstration", "policy_success", "policy_failure"):
            share, frames = result["positive_share_by_stage"][group], result["frames_by_stage"][group]
            cells.append("-" if not frames or share[k] is None else f"{share[k]:.2f} ({frames[k]})")
        print(f"  {name:12s} " + " / ".join(cells))
    for key in ("auc_final_progress", "auc_mean_local_change", "auc_positive_share"):
        value, interval = result[key], result.get(f"{key}_95")
        span = f", 95 % bootstrap interval {interval[0]:.2f}-{interval[1]:.2f}" if interval else ""
        print(f"{key}: {'-' if value is None else f'{value:.3f}'} (policy successes vs failures{span})")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    if not result["passed"]:
        print(f"n0-alter check: failed: {'; '.join(result['reasons'])}; do not train a policy on these "
              "labels", file=sys.stderr)
        return 1
    print("passed: the labels may be trained on")
    return 0


def stage_summary(names: Sequence[str], stage: np.ndarray, positive: np.ndarray, q: np.ndarray) -> list[str]:
    """One line per stage: its frames, their positive share and threshold, or "no samples" for a stage
    no frame reached (it has neither)."""
    lines = []
    for k, name in enumerate(names):
        n = int(np.sum(stage == k))
        if n:
            lines.append(f"  {name:12s} {n:7d} frames  positive {positive[stage == k].mean():.2f}  "
                         f"threshold {q[k]:.4f}")
        else:
            lines.append(f"  {name:12s} {n:7d} frames  no samples (no frame reached this stage, "
                         "no threshold)")
    return lines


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
    missing = [i for i in args.episodes or [] if i not in ds.episodes]
    if missing:
        raise ValueError(f"--episodes: {args.data} has no episode {', '.join(map(str, missing))}; it holds "
                         f"{_span(ds.episodes)}")
    obs = Observations([ds], pre, cfg.cameras, None)
    curves = {}
    for index in args.episodes or ds.episodes[:4]:
        length = ds.episode(index).length
        t = np.arange(length)
        curves[index] = score_pairs(model, obs, 0, index, t, np.zeros(length, int))
    image = _progress_figure(curves, edges, {i: str(ds.episode_meta(i).get("outcome", "?")) for i in curves},
                             title=args.title or f"predicted progress, {_dataset_name(ds.root)}",
                             fps=float(ds.fps), events={i: episode_events(ds, i) for i in curves},
                             stage_names=annotations["template"])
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


def _span(episodes: Sequence[int]) -> str:
    """'episodes 0-4' (or the list, when not contiguous)."""
    if not episodes:
        return "no episodes"
    if list(episodes) == list(range(episodes[0], episodes[-1] + 1)):
        return f"episode {episodes[0]}" if len(episodes) == 1 else f"episodes {episodes[0]}-{episodes[-1]}"
    return "episodes " + ",".join(map(str, episodes))


def _dataset_name(root: Path) -> str:
    """A dataset's name for a title: its folder, with the two above it where the folder is a split
    (``corpus-heldout/hil/train``: the corpus says whether the episodes are held out)."""
    if root.name in ("train", "holdout"):
        return f"{root.parent.parent.name}/{root.parent.name}/{root.name}"
    return root.name


EVENT_KINDS = {  # how the figure marks each event kind, and what the legend says of it
    "correction": "filled dot: a correction starts (the expert takes over); ring: it ends",
    "drop": "cross: a drop (contact lost, gripper still closed)",
}


def episode_events(ds: Any, index: int) -> list[tuple[str, int, int]]:
    """(kind, start frame, end frame) of the corrections and drops of one episode (a drop's end is
    its own frame)."""
    from training.stages import EpisodeSignals, corrections, drops

    signals = EpisodeSignals.from_episode(ds.episode(index))
    found = [("correction", a, b) for a, b in corrections(signals)]
    found += [("drop", t, t) for t in drops(signals)]
    return sorted(found, key=lambda e: e[1])


def _nice_step(span: float, ticks: int) -> float:
    """A round tick spacing (1, 2 or 5 x 10^k) giving about `ticks` ticks over `span`."""
    raw = span / max(1, ticks)
    power = 10.0 ** np.floor(np.log10(raw))
    return float(next(m * power for m in (1, 2, 5, 10) if m * power >= raw))


def _progress_figure(curves: dict[int, np.ndarray], edges: np.ndarray, outcomes: dict[int, str],
                     title: str, fps: float = 30.0,
                     events: dict[int, list[tuple[str, int, int]]] | None = None,
                     stage_names: Sequence[str] | None = None) -> np.ndarray:
    """An RGB image of φ̂ over time per episode: ticks with values on both axes (time in seconds),
    stage boundaries as labelled grey lines, each episode's events marked on its curve, and the
    legend beside the plot, never over the curves."""
    import cv2

    events = events or {}
    plot_w, plot_h, left, top, bottom, legend_w = 820, 400, 78, 56, 64, 330
    width, height = left + plot_w + 20 + legend_w, top + plot_h + bottom
    x0, x1, y0, y1 = left, left + plot_w, top, top + plot_h  # the plot box
    image = np.full((height, width, 3), 255, np.uint8)
    values = np.concatenate(list(curves.values()))
    low = min(0.0, float(np.floor(values.min() * 10) / 10))
    high = max(1.0, float(np.ceil(values.max() * 10) / 10))
    longest = max(c.size for c in curves.values())
    duration = max(1, longest - 1) / fps
    font, ink, grey = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (90, 90, 90)

    def x_of(frame: float | np.ndarray) -> np.ndarray:
        return x0 + np.asarray(frame) / max(1, longest - 1) * plot_w

    def y_of(v: float | np.ndarray) -> np.ndarray:
        return y1 - (np.asarray(v) - low) / (high - low) * plot_h

    def text(s: str, org: tuple[float, float], scale: float = 0.45, colour=grey, right: bool = False) -> None:
        (w, _), _ = cv2.getTextSize(s, font, scale, 1)
        x = int(org[0] - w) if right else int(org[0])
        cv2.putText(image, s, (x, int(org[1])), font, scale, colour, 1, cv2.LINE_AA)

    # y ticks every 0.2 (values), x ticks in seconds
    for v in np.arange(low, high + 1e-9, 0.2):
        y = int(y_of(v))
        cv2.line(image, (x0, y), (x1, y), (235, 235, 235) if abs(v) > 1e-9 and abs(v - 1) > 1e-9
                 else (150, 150, 150), 1)
        cv2.line(image, (x0 - 5, y), (x0, y), ink, 1)
        text(f"{v:.1f}", (x0 - 8, y + 4), right=True)
    step = _nice_step(duration, 10)
    for sec in np.arange(0.0, duration + 1e-9, step):
        x = int(x_of(sec * fps))
        cv2.line(image, (x, y1), (x, y1 + 5), ink, 1)
        text(f"{sec:g}", (x - 6, y1 + 20))
    # stage boundaries, named on the plot's left inside edge
    names = list(stage_names or [])
    for k, edge in enumerate(edges):
        y = int(y_of(edge))
        for xs in range(x0, x1, 12):  # dashed
            cv2.line(image, (xs, y), (min(xs + 6, x1), y), (200, 200, 200), 1)
        if k + 1 < len(names):
            text(f"{names[k + 1]} starts", (x1 - 4, y - 3), 0.38, (150, 150, 150), right=True)
    colours = [(200, 80, 40), (40, 140, 40), (40, 60, 200), (160, 40, 160), (20, 160, 170), (120, 120, 120),
               (230, 160, 0), (0, 0, 0)]
    legend_x, legend_y = x1 + 20, y0 + 14
    text("episodes (outcome)", (legend_x, legend_y), 0.48, ink)
    for k, (index, curve) in enumerate(curves.items()):
        colour = colours[k % len(colours)]
        pts = np.stack([x_of(np.arange(curve.size)), y_of(curve)], axis=1).astype(np.int32)
        cv2.polylines(image, [pts], False, colour, 2, cv2.LINE_AA)
        for kind, start, end in events.get(index, []):
            px, py = int(x_of(start)), int(y_of(curve[min(start, curve.size - 1)]))
            if kind == "drop":
                cv2.drawMarker(image, (px, py), colour, cv2.MARKER_TILTED_CROSS, 14, 2, cv2.LINE_AA)
            else:
                cv2.circle(image, (px, py), 6, colour, -1, cv2.LINE_AA)
                ex = min(end, curve.size - 1)
                cv2.circle(image, (int(x_of(ex)), int(y_of(curve[ex]))), 6, colour, 2, cv2.LINE_AA)
        y = legend_y + 22 + 20 * k
        cv2.line(image, (legend_x, y - 4), (legend_x + 24, y - 4), colour, 2, cv2.LINE_AA)
        count = len(events.get(index, []))
        text(f"episode {index} ({outcomes[index]}){f', {count} events' if count else ''}",
             (legend_x + 32, y), 0.45, colour)
    y = legend_y + 22 + 20 * len(curves) + 14
    for line in ("markers on a curve:", *EVENT_KINDS.values(), "dashed grey: stage boundaries",
                 "(duration-calibrated weights)"):
        for part in _wrap(line, 44):
            text(part, (legend_x, y), 0.4)
            y += 17
    cv2.rectangle(image, (x0, y0), (x1, y1), ink, 1)
    text(title, (x0, y0 - 30), 0.6, ink)
    text("predicted progress phi-hat = A(x_t, x_0) (unitless; 0 = start, 1 = task done)", (x0, y0 - 10), 0.42)
    text(f"time in the episode (s; {fps:g} frames per second)", (x0 + plot_w / 2 - 150, y1 + 44), 0.45, ink)
    return image


def _wrap(line: str, width: int) -> list[str]:
    words, out, current = line.split(), [], ""
    for word in words:
        if current and len(current) + 1 + len(word) > width:
            out.append(current)
            current = word
        else:
            current = f"{current} {word}".strip()
    return [*out, current] if current else out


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
    t.add_argument("--event-fraction", type=float, default=EVENT_FRACTION,
                   help=f"share of the pairs drawn from the events (default {EVENT_FRACTION})")
    t.add_argument("--margin", type=float, default=MARGIN,
                   help=f"the events' hinge margin m: A must exceed it in the event's order "
                        f"(default {MARGIN})")
    t.add_argument("--event-weight", type=float, default=EVENT_WEIGHT,
                   help=f"weight of an event sample's loss beside a demonstration pair's "
                        f"(default {EVENT_WEIGHT})")
    t.add_argument("--anchor-fraction", type=float, default=ANCHOR_FRACTION,
                   help="share of the demonstration pairs with one observation at the episode's first "
                        f"frame, as the labels read global progress (default {ANCHOR_FRACTION}; 0: "
                        "uniform pairs)")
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
    ch = sub.add_parser("check", help="check a progress model's labels on held-out episodes before any "
                        "policy trains on them", formatter_class=HelpFormatter)
    ch.add_argument("data", nargs="+", help="held-out datasets: demonstrations and policy rollouts "
                    "(autonomous, hil), seeds the progress model never saw")
    ch.add_argument("--progress-model", required=True)
    ch.add_argument("--annotations", required=True)
    ch.add_argument("--thresholds-from", default=None, metavar="DATASET",
                    help="a dataset `label` wrote, whose per-stage thresholds to use (default: the top rho "
                         "of the checked episodes themselves)")
    ch.add_argument("--rho", type=float, default=0.3, help="without --thresholds-from: the positive share")
    ch.add_argument("--horizon", type=int, default=None, help="H of the local change (default 50)")
    ch.add_argument("--min-auc", type=float, default=0.7,
                    help="the final progress must separate policy successes from failures at least this "
                         "well (default 0.7)")
    ch.add_argument("--out", default=None, help="write the figures and every episode's scores here (JSON)")
    pl = sub.add_parser("plot", help="plot predicted progress over episodes", formatter_class=HelpFormatter)
    pl.add_argument("data")
    pl.add_argument("--episodes", type=_episodes, default=None)
    pl.add_argument("--progress-model", required=True)
    pl.add_argument("--annotations", required=True)
    pl.add_argument("--out", required=True, help="PNG to write")
    pl.add_argument("--title", default=None, help="the figure's title (default: predicted progress, and the "
                    "dataset's path from its corpus folder)")
    pl.add_argument("--rerun", default=None, help="also log the curves to Rerun: spawn | save:DIR")
    for sp in (a, t, lab, ch, pl):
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
        "check": check_command,
        "plot": plot_command,
    }
    try:
        return commands[args.command](args)
    except (ValueError, FileNotFoundError) as exc:
        fail(f"n0-alter {args.command}", str(exc))
    except KeyboardInterrupt:
        interrupted(f"n0-alter {args.command}", INTERRUPTED_KEEPS[args.command])
    return 2


# What an interrupted command leaves: each writes its output once everything is computed.
INTERRUPTED_KEEPS = {
    "annotate": "no annotation file written",
    "train-progress": "no progress model saved",
    "label": "no labels written (they are written once every dataset is scored: the thresholds are "
             "over the whole corpus); existing labels are unchanged",
    "plot": "no figure written",
    "check": "nothing written",
}


if __name__ == "__main__":
    sys.exit(main())
