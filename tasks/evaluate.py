"""Closed-loop evaluation of checkpoints on the grasp task, beside the scripted references.

    python -m tasks.evaluate --checkpoint DIR [--checkpoint DIR2 ...] --episodes 50 --seed 1000

Each checkpoint is served by its own `n0-serve --checkpoint DIR` on loopback and drives
`GraspTask` episodes through `N0Client` with full-chunk execution (`closed_loop_eval`); for a
model with a tactile pathway every predict also runs the touch-removed probe, reported split by
whether the pads were in contact. The same
seeds are run by the scripted expert (reads touch) and the vision-only baseline (a fixed closure
from the seen diameter), so every success rate in the report is on identical scenes. Seeds of the
training data should not overlap the evaluation seeds (`n0-make-task-data` uses 0.. for train).
Ctrl-C ends it in one line (exit 130); with `--report`, the policies finished by then are written
there, marked `"interrupted": true`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from client.cli import HelpFormatter, fail, interrupted
from client.local_server import ServerStartError, start_server
from client.n0_client import N0ClientError
from server.config import ADVANTAGE_TAGS
from tasks.grasp import SCRIPTED_NAMES, GraspConfig, closed_loop_eval, evaluate_scripted, squeeze_eval


def evaluate(checkpoints: list[str], episodes: int, seed: int, timeout_s: float = 60.0,
             squeeze: int = 0, progress: bool | None = None, config: GraspConfig | None = None,
             report: dict[str, Any] | None = None,
             on_result: Callable[[str, dict[str, Any]], None] | None = None,
             advantage_tag: str = "checkpoint") -> dict[str, Any]:
    """The report of `main`; `config`: the task's (default the published one); `progress`: bars on
    stderr (None: on a terminal only); `advantage_tag`: n0-serve's --advantage-tag for every
    checkpoint. `report`: a dict
    filled as each policy finishes (what an interrupted run keeps); `on_result(name, result)` is
    called then too."""
    report = {} if report is None else report
    report.update({"episodes": episodes, "seeds": [seed, seed + episodes - 1], "policies": {},
                   "end_at_completion": bool(config and config.end_at_completion),
                   "advantage_tag": advantage_tag})

    def done(name: str, result: dict[str, Any]) -> None:
        report["policies"][name] = result
        if on_result is not None:
            on_result(name, result)

    for use_touch, name in SCRIPTED_NAMES.items():
        done(name, evaluate_scripted(episodes, seed, config, use_touch=use_touch, progress=progress))
    for checkpoint in checkpoints:
        with start_server("--checkpoint", checkpoint, "--advantage-tag", advantage_tag,
                          "--log-interval-s", "3600") as server:
            result = closed_loop_eval(server.address, episodes, seed, config=config, timeout_s=timeout_s,
                                      progress=progress)
            if squeeze:
                result["squeeze"] = squeeze_eval(server.address, squeeze, seed, timeout_s=timeout_s,
                                                 progress=progress)
            server.stop()
        done(checkpoint, result)
    return report


def print_result(name: str, result: dict[str, Any], episodes: int, seed: int) -> None:
    """One policy's lines of the summary (printed as it finishes)."""
    print(f"{name}: success {result['success_rate']:.1%} over {episodes} episodes "
          f"(seeds {seed}..{seed + episodes - 1})")
    for where, d in (result.get("probe") or {}).items():
        if d["predicts"]:
            print(f"  probe, {where:7s}: latent divergence {d['latent_divergence_mean']:.4f}, "
                  f"action divergence {d['action_divergence_mean']:.4f} "
                  f"(mean over {d['predicts']} predicts)")
    if "squeeze" in result:
        sq = result["squeeze"]
        print(f"  squeeze at the expert's probe: {sq['in_window']}/{len(sq['episodes'])} in the "
              f"{sq['window_n'][0]:.2f}-{sq['window_n'][1]:.1f} N window (the expert's plan "
              f"{sq['expert_in_window']}), median gripper error {sq['median_gripper_error']:.3f}")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tasks.evaluate", description=__doc__.split("\n\n")[0],
                                     formatter_class=HelpFormatter)
    parser.add_argument("--checkpoint", action="append", default=[], help="checkpoint directory (repeatable)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1000, help="first scene seed")
    parser.add_argument("--report", type=Path, default=None, help="write the full JSON report here")
    parser.add_argument("--squeeze", type=int, default=0, metavar="N",
                        help="also the squeeze each checkpoint picks at the expert's probe, on the "
                             "first N scenes (squeeze_eval)")
    parser.add_argument("--end-at-completion", action="store_true",
                        help="end each scene once the task is complete (success: completed), as "
                             "n0-make-task-data --end-at-completion records them; default: success "
                             "at the last tick")
    parser.add_argument("--advantage-tag", default="checkpoint", choices=ADVANTAGE_TAGS,
                        help="the tag ending every prompt the checkpoints are served (n0-serve "
                             "--advantage-tag): checkpoint, positive, negative or none")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bars (they are shown when stderr is a terminal)")
    args = parser.parse_args(argv)
    for checkpoint in args.checkpoint:
        if not Path(checkpoint).is_dir():
            fail(parser.prog, f"--checkpoint {checkpoint}: no such directory")
    report: dict[str, Any] = {}
    try:
        config = GraspConfig(end_at_completion=True) if args.end_at_completion else None
        evaluate(args.checkpoint, args.episodes, args.seed, squeeze=args.squeeze, config=config,
                 progress=False if args.no_progress else None, report=report,
                 advantage_tag=args.advantage_tag,
                 on_result=lambda name, result: print_result(name, result, args.episodes, args.seed))
    except (ServerStartError, N0ClientError) as exc:  # e.g. a checkpoint that does not load
        fail(parser.prog, str(exc))
    except KeyboardInterrupt:
        done = list(report.get("policies", {}))
        kept = "no report written"
        if args.report:
            args.report.write_text(json.dumps({**report, "interrupted": True}, indent=2, default=str) + "\n")
            kept = f"{args.report} holds the {len(done)} policies finished ({', '.join(done) or 'none'})"
        interrupted(parser.prog, kept)
    if args.report:
        args.report.write_text(json.dumps(report, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
