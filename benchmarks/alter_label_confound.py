"""Do a corpus's advantage labels rank actions, or scenes? The positive share of each episode,
over all its frames and over a group of stages, against a property of the episode.

    python benchmarks/alter_label_confound.py C/corpus/demos/train C/corpus/hil/train \\
        [--by width_m] [--stages lift,hold]

Reads what ``n0-alter label`` wrote (``meta/n0_advantage.parquet`` and its sidecar) and, for
``--by``, each episode's ``notes`` (JSON; ``n0-make-task-data`` records the ball's hidden
``width_m`` and ``stiffness_n_per_m`` there) or, as ``action[D].max``, the episode's largest
action in dimension D (9: the grasp task's gripper command, its firmest squeeze).

Among demonstrations every episode is the same expert succeeding, each with the squeeze its ball
needs. A share that follows the ball, or the squeeze the ball needs, is the scene's and not the
behaviour's: the tag then tells the policy which kind of scene it is in, and serving the positive
tag asks for that kind of scene's actions everywhere. Prints, per dataset, the Pearson correlation
and the shares by tercile of the property.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from episodes.dataset import open_dataset
from episodes.labels import LABELS_JSON, LABELS_PARQUET


def episode_shares(root: str | Path, field: str, stages: list[str]) -> dict[str, np.ndarray]:
    """Per episode of the dataset at `root`: the notes' `field` (or `action[D].max`), the positive
    share over all frames and over the frames of `stages` (NaN where the episode has none)."""
    import pyarrow.parquet as pq

    root = Path(root)
    names = json.loads((root / LABELS_JSON).read_text())["stages"]
    unknown = sorted(set(stages) - set(names))
    if unknown:
        raise ValueError(f"--stages: {unknown} are not stages of {root} (it has {names})")
    chosen = [names.index(s) for s in stages]
    table = pq.read_table(root / LABELS_PARQUET, columns=["episode_index", "advantage", "stage"])
    episode = table.column("episode_index").to_numpy()
    positive = table.column("advantage").to_numpy(zero_copy_only=False).astype(float)
    in_stages = np.isin(table.column("stage").to_numpy(), chosen)
    ds = open_dataset(root)
    values, overall, staged = [], [], []
    action = re.fullmatch(r"action\[(\d+)\]\.max", field)
    for e in ds.episodes:
        if action:
            values.append(float(np.asarray(ds.episode(e).actions)[:, int(action[1])].max()))
        else:
            notes = json.loads(ds.episode_meta(e).get("notes") or "{}")
            if not isinstance(notes.get(field), (int, float)):
                raise ValueError(f"{root} episode {e}: its notes hold no number {field!r}")
            values.append(float(notes[field]))
        mine = episode == e
        overall.append(positive[mine].mean())
        staged.append(positive[mine & in_stages].mean() if (mine & in_stages).any() else np.nan)
    return {"value": np.array(values), "positive": np.array(overall), "in_stages": np.array(staged)}


def summary(shares: dict[str, np.ndarray]) -> dict[str, Any]:
    """Pearson r of each share with the property, and the mean shares by tercile of it."""
    value = shares["value"]
    out: dict[str, Any] = {"episodes": int(value.size)}
    for key in ("positive", "in_stages"):
        ok = ~np.isnan(shares[key])
        out[f"r_{key}"] = (float(np.corrcoef(value[ok], shares[key][ok])[0, 1])
                           if ok.sum() > 2 and np.ptp(shares[key][ok]) > 0 else None)
    cuts = np.quantile(value, [1 / 3, 2 / 3])
    tercile = np.searchsorted(cuts, value, side="left")
    out["terciles"] = [{"mean_value": float(value[tercile == k].mean()),
                        "positive": float(np.nanmean(shares["positive"][tercile == k])),
                        "in_stages": float(np.nanmean(shares["in_stages"][tercile == k]))}
                       for k in range(3) if (tercile == k).any()]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("data", nargs="+", help="datasets labelled by n0-alter label")
    parser.add_argument("--by", default="width_m", help="what to test against: a number in each episode's "
                        "notes, or action[D].max")
    parser.add_argument("--stages", default="lift,hold", help="the stage group reported beside all frames")
    args = parser.parse_args(argv)
    stages = args.stages.split(",")
    for root in args.data:
        if not (Path(root) / LABELS_PARQUET).is_file():
            parser.error(f"{root}: no {LABELS_PARQUET} (label it with n0-alter label first)")
        try:
            s = summary(episode_shares(root, args.by, stages))
        except ValueError as exc:
            parser.error(str(exc))
        r_all, r_in = (f"{v:+.2f}" if v is not None else "-" for v in (s["r_positive"], s["r_in_stages"]))
        print(f"{root}: {s['episodes']} episodes; r({args.by}, positive share) {r_all}, "
              f"in {args.stages} {r_in}")
        for k, t in enumerate(s["terciles"]):
            print(f"  tercile {k + 1}: {args.by} {t['mean_value']:.4f}, positive share {t['positive']:.2f}, "
                  f"in {args.stages} {t['in_stages']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
