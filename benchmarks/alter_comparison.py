"""The fair comparison of docs/training.md: every variant fine-tuned from one starting point with one
Stage-3 budget, then evaluated closed loop on the same scenes; the table with 95 % intervals and a
one-sided Fisher exact test per ordering.

    python benchmarks/alter_comparison.py --corpus C/corpus --chi0-corpus C/corpus-chi0 \\
        --foundation runs/fair --out runs/compare [--steps 2000] [--seeds 0 1] [--jobs 2] \\
        [--episodes 100] [--eval-seed 1000] [--reference model/assets/grasp-tiny]

Inputs (their commands are in docs/training.md):
- ``--corpus``: the ALTER corpus, one LeRobot dataset per category under ``<category>/train``
  (``demos``, ``demos-b``, ``rollouts``, ``hil``, ``recovery``), labelled by the chosen progress model
  (``n0-alter label``); ``--chi0-corpus``: a hard-linked copy labelled by the χ0-style model.
- ``--foundation``: ``base`` (pi0.5's counterpart: no tactile pathway) and ``s2`` (N0-VTLA's Stage-2
  checkpoint), both trained on demonstrations only.

Every variant runs ``n0-train --stage 3 --norm-stats init`` (the starting point's action scale) for
``--steps`` steps of 16 samples, lr 3e-4. Demonstrations and staged recoveries are trained on their
recorded chunks at every frame; autonomous rollouts and HIL episodes on the executed actions at the
frames where a chunk began (``--frames chunk-starts``: the policy's decisions, each takeover tick).
Then ``python -m tasks.evaluate --end-at-completion`` on ``--episodes`` scenes from ``--eval-seed``.
Each run's checkpoint and ``eval.json`` are kept under ``--out/<variant>-s<seed>``; a run already
trained for ``--steps`` is not trained again, nor is a complete report of the same scenes redone, so
an interrupted comparison continues where it stopped. Up to ``--jobs``
runs go side by side, each with ``--threads`` threads.

Every tag-trained variant is also evaluated served with each of ``--served-tags`` in place of the
positive tag (``n0-serve --advantage-tag``; ``eval-<tag>.json`` beside ``eval.json``): whether the
policy learned what the tags say shows as positive > negative on the same weights.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tasks.grasp import SCRIPTED_NAMES
from tasks.grasp.evaluation import fisher_greater, wilson_interval

# (category folder, --target, --frames) of every dataset a corpus-trained variant sees
CORPUS = (("demos", "recorded", "all"), ("demos-b", "recorded", "all"),
          ("rollouts", "executed", "chunk-starts"), ("hil", "executed", "chunk-starts"),
          ("recovery", "recorded", "all"))
DEMONSTRATIONS = CORPUS[:2]


@dataclass(frozen=True)
class Variant:
    start: str          # the foundation checkpoint: "base" (no touch) or "s2" (N0-VTLA Stage 2)
    datasets: tuple     # entries of CORPUS
    labels: str | None  # advantage tags from: "alter" (--corpus), "chi0" (--chi0-corpus), None
    about: str

    @property
    def tactile(self) -> bool:
        return self.start == "s2"


VARIANTS = {
    "pi05-sft": Variant("base", DEMONSTRATIONS, None, "pi0.5-SFT: demonstrations only"),
    "pi05-alter": Variant("base", CORPUS, "alter", "pi0.5+ALTER"),
    "pi05-notag": Variant("base", CORPUS, None, "pi0.5, the corpus without tags (control)"),
    "n0-sft": Variant("s2", DEMONSTRATIONS, None, "N0-VTLA-SFT: demonstrations only"),
    "n0-alter": Variant("s2", CORPUS, "alter", "N0-VTLA+ALTER"),
    "n0-notag": Variant("s2", CORPUS, None, "N0-VTLA, the corpus without tags (control)"),
    "n0-chi0": Variant("s2", CORPUS, "chi0", "N0-VTLA + the χ0-style baseline's labels"),
}
# (better, worse): the report's orderings, the tags against their no-tag controls, touch at equal
# data, and what the corpus alone does; the best variant is also tested against each --reference
# and the scripted vision-only baseline on the same scenes
ORDERINGS = (("n0-alter", "n0-sft"), ("n0-sft", "pi05-sft"), ("pi05-alter", "pi05-sft"),
             ("n0-alter", "n0-chi0"), ("n0-alter", "n0-notag"), ("pi05-alter", "pi05-notag"),
             ("n0-alter", "pi05-alter"), ("n0-notag", "pi05-notag"), ("n0-notag", "n0-sft"),
             ("pi05-notag", "pi05-sft"))


def train_command(name: str, variant: Variant, seed: int, args: argparse.Namespace, out: Path) -> list[str]:
    corpus = args.chi0_corpus if variant.labels == "chi0" else args.corpus
    cmd = ["n0-train"]
    for category, _, _ in variant.datasets:
        cmd += ["--data", str(corpus / category / "train")]
    cmd += ["--target", ",".join(t for _, t, _ in variant.datasets),
            "--frames", ",".join(f for _, _, f in variant.datasets),
            "--stage", "3", "--init", str(args.foundation / variant.start), "--norm-stats", "init",
            "--steps", str(args.steps), "--batch-size", "16", "--lr", "3e-4", "--warmup", "100",
            "--seed", str(seed), "--out", str(out)]
    if args.cache_dir:
        cmd += ["--cache-dir", str(args.cache_dir)]
    if not variant.tactile:
        cmd += ["--tactile", "off"]
    if variant.labels:
        cmd += ["--advantage"]
    return cmd


def eval_command(checkpoint: Path, report: Path, args: argparse.Namespace,
                 advantage_tag: str = "checkpoint") -> list[str]:
    return [sys.executable, "-m", "tasks.evaluate", "--checkpoint", str(checkpoint), "--end-at-completion",
            "--episodes", str(args.episodes), "--seed", str(args.eval_seed), "--report", str(report),
            "--advantage-tag", advantage_tag, "--no-progress"]


def served_report(out: Path, advantage_tag: str) -> Path:
    """Where a run's evaluation with `advantage_tag` served goes (the checkpoint's own: eval.json)."""
    return out / ("eval.json" if advantage_tag == "checkpoint" else f"eval-{advantage_tag}.json")


def served_tags(name: str, args: argparse.Namespace) -> list[str]:
    """The tags a variant's weights are evaluated with: its own, and --served-tags if tag-trained."""
    return ["checkpoint", *(args.served_tags if VARIANTS[name].labels else ())]


def served_row(name: str, advantage_tag: str) -> str:
    return f"{name}, served {advantage_tag}"


def reference_report(args: argparse.Namespace, checkpoint: str | Path) -> Path:
    return args.out / f"reference-{Path(checkpoint).name}.json"


def evaluated(report: Path, args: argparse.Namespace, advantage_tag: str = "checkpoint") -> bool:
    """`report` exists, is of the scenes asked for (an earlier --episodes or --eval-seed is rerun)
    and served `advantage_tag`."""
    if not report.is_file():
        return False
    done = json.loads(report.read_text())
    return (not done.get("interrupted") and done.get("end_at_completion") is True
            and done.get("seeds") == [args.eval_seed, args.eval_seed + args.episodes - 1]
            and done.get("advantage_tag", "checkpoint") == advantage_tag)


def trained(out: Path, steps: int) -> bool:
    """The run in `out` finished `steps` steps (its last log line) and saved its model."""
    log = out / "train_log.jsonl"
    if not (out / "model.safetensors").is_file() or not log.is_file():
        return False
    lines = log.read_text().strip().splitlines()
    return bool(lines) and json.loads(lines[-1]).get("step") == steps


def run(label: str, commands: list[list[str]], log: Path, threads: int) -> float:
    """Run the commands one after another, output appended to `log`; the seconds they took."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    started = time.monotonic()
    with log.open("a") as f:
        for cmd in commands:
            f.write(f"$ {' '.join(cmd)}\n")
            f.flush()
            subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, check=True,
                           cwd=Path(__file__).resolve().parent.parent)
    seconds = time.monotonic() - started
    print(f"{label}: done in {seconds / 60:.1f} min", flush=True)
    return seconds


def job(name: str, seed: int, args: argparse.Namespace) -> tuple[str, float]:
    out = args.out / f"{name}-s{seed}"
    commands = []
    if not trained(out, args.steps):
        commands.append(train_command(name, VARIANTS[name], seed, args, out))
    for tag in served_tags(name, args):
        if not evaluated(served_report(out, tag), args, tag):
            commands.append(eval_command(out, served_report(out, tag), args, tag))
    label = f"{name}-s{seed}"
    return label, run(label, commands, args.out / "logs" / f"{label}.log", args.threads) if commands else 0.0


def successes(report_path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the checkpoint's result, the report's scripted references) of one tasks.evaluate report."""
    policies = json.loads(report_path.read_text())["policies"]
    scripted = {k: v for k, v in policies.items() if k in SCRIPTED_NAMES.values()}
    (model,) = [v for k, v in policies.items() if k not in scripted]
    return model, scripted


def failure_modes(result: dict[str, Any]) -> dict[str, int]:
    """How the failed scenes ended (`GraspTask.outcome`): crushed, never touched (no force ever),
    or lost (touched, not crushed, not held up at the end)."""
    modes = {"crushed": 0, "never touched": 0, "lost": 0}
    for o in result["episodes"]:
        if not o["success"]:
            modes["crushed" if o["crushed"] else "never touched" if o["peak_force_n"] == 0 else "lost"] += 1
    return modes


def table(args: argparse.Namespace) -> dict[str, Any]:
    rows: dict[str, dict[str, Any]] = {}
    scripted: dict[str, Any] = {}
    served: list[tuple[str, str]] = []  # (variant, the tag served in place of the positive one)
    for name in args.variants:
        for tag in served_tags(name, args):
            per_seed = []
            for seed in args.seeds:
                path = served_report(args.out / f"{name}-s{seed}", tag)
                if path.is_file():
                    result, scripted = successes(path)
                    per_seed.append({"seed": seed, "successes": result["successes"],
                                     "episodes": len(result["episodes"]), "failures": failure_modes(result)})
            if tag == "checkpoint":
                rows[name] = {"about": VARIANTS[name].about, "seeds": per_seed}
            else:
                rows[served_row(name, tag)] = {"about": f"{name}'s weights, prompts tagged {tag}",
                                               "seeds": per_seed}
                served.append((name, tag))
    for ref in args.reference:
        path = reference_report(args, ref)
        if path.is_file():
            result, scripted = successes(path)
            rows[Path(ref).name] = {"about": f"reference checkpoint {ref}", "seeds": [
                {"seed": None, "successes": result["successes"], "episodes": len(result["episodes"]),
                 "failures": failure_modes(result)}]}
    for name, result in scripted.items():
        rows[name] = {"about": "scripted, same scenes", "seeds": [
            {"seed": None, "successes": result["successes"], "episodes": len(result["episodes"])}]}
    for row in rows.values():
        k = sum(s["successes"] for s in row["seeds"])
        n = sum(s["episodes"] for s in row["seeds"])
        row.update(successes=k, episodes=n, rate=k / n if n else None,
                   interval=wilson_interval(k, n) if n else None)
    orderings = [(a, b) for a, b in ORDERINGS if a in args.variants and b in args.variants]
    # the tags learned: the positive tag served does better than the same weights otherwise prompted
    orderings += [(name, served_row(name, tag)) for name, tag in served]
    best = max((n for n in args.variants if rows[n]["episodes"]), key=lambda n: rows[n]["rate"], default=None)
    if best:
        orderings += [(best, Path(ref).name) for ref in args.reference]
        orderings += [(best, SCRIPTED_NAMES[False])]
    tests = []
    for a, b in orderings:
        if rows.get(a, {}).get("episodes") and rows.get(b, {}).get("episodes"):
            counts = (rows[a]["successes"], rows[a]["episodes"], rows[b]["successes"], rows[b]["episodes"])
            p = fisher_greater(*counts)
            tests.append({"better": a, "worse": b, "p_one_sided": p,
                          "holds": rows[a]["rate"] > rows[b]["rate"] and p < 0.05,
                          # the opposite ordering's test: does the claimed-worse one do significantly better?
                          "p_reverse": fisher_greater(*counts[2:], *counts[:2])})
    return {"steps": args.steps, "seeds": args.seeds, "episodes": args.episodes, "eval_seed": args.eval_seed,
            "rows": rows, "tests": tests, "best": best}


def print_table(result: dict[str, Any]) -> None:
    print("\n| policy | successes per training seed | pooled | rate (95 % interval) | failures: crushed / "
          "never touched / lost |\n|---|---|---|---|---|")
    for name, row in result["rows"].items():
        if not row["episodes"]:
            continue
        seeds = ", ".join(f"{s['successes']}/{s['episodes']}" for s in row["seeds"])
        lo, hi = row["interval"]
        modes = [s.get("failures") for s in row["seeds"]]
        fails = " / ".join(str(sum(m[k] for m in modes)) for k in modes[0]) if modes[0] else "-"
        print(f"| {name} | {seeds} | {row['successes']}/{row['episodes']} | {row['rate']:.2f} "
              f"({lo:.2f}-{hi:.2f}) | {fails} |")
    print("\n| ordering | one-sided Fisher p | holds (p < 0.05) | p of the reverse ordering |\n"
          "|---|---|---|---|")
    for t in result["tests"]:
        print(f"| {t['better']} > {t['worse']} | {t['p_one_sided']:.3g} | {'yes' if t['holds'] else 'no'} "
              f"| {t['p_reverse']:.3g} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--corpus", type=Path, required=True)
    parser.add_argument("--chi0-corpus", type=Path, default=None)
    parser.add_argument("--foundation", type=Path, required=True, help="holds base/ and s2/")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1], help="training seeds")
    parser.add_argument("--steps", type=int, default=2000, help="the Stage-3 budget of every variant")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--eval-seed", type=int, default=1000, help="first evaluation scene")
    parser.add_argument("--reference", nargs="*", default=["model/assets/grasp-tiny"],
                        help="checkpoints evaluated as they are on the same scenes")
    parser.add_argument("--served-tags", nargs="*", default=["none", "negative"],
                        choices=["none", "negative"],
                        help="tags each tag-trained variant is also served with, in place of the positive "
                             "one (none: the plain prompt)")
    parser.add_argument("--cache-dir", type=Path, default=None, help="n0-train's decoded-frame cache")
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side")
    parser.add_argument("--threads", type=int, default=1, help="threads of each run")
    parser.add_argument("--table-only", action="store_true", help="print the table of the runs there are")
    args = parser.parse_args(argv)
    args.out = args.out.resolve()
    if "n0-chi0" in args.variants and args.chi0_corpus is None:
        parser.error("--chi0-corpus: needed for the n0-chi0 variant (or leave it out of --variants)")
    for start in {VARIANTS[n].start for n in args.variants}:
        if not (args.foundation / start).is_dir():
            parser.error(f"--foundation {args.foundation}: no {start}/ checkpoint")
    (args.out / "logs").mkdir(parents=True, exist_ok=True)
    if not args.table_only:
        started = time.monotonic()
        # seed by seed, so the first seed of every variant is in before the second begins
        work = [(n, s) for s in args.seeds for n in args.variants]
        with ThreadPoolExecutor(args.jobs) as pool:
            futures = [pool.submit(job, n, s, args) for n, s in work]
            for ref in map(Path, args.reference):
                report = reference_report(args, ref)
                if not evaluated(report, args):
                    futures.append(pool.submit(run, f"reference {ref}", [eval_command(ref, report, args)],
                                               args.out / "logs" / f"reference-{ref.name}.log", args.threads))
            for f in futures:
                f.result()
        print(f"all runs: {(time.monotonic() - started) / 60:.1f} min", flush=True)
    result = table(args)
    (args.out / "comparison.json").write_text(json.dumps(result, indent=2) + "\n")
    print_table(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
