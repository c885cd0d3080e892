"""``n0-make-task-data``: record scripted-expert episodes of the grasp task as LeRobot v3.0 datasets.

    n0-make-task-data OUT --episodes 100 --seed 0 --holdout 20

writes ``OUT/train`` (seeds ``S .. S+N-1``) and ``OUT/holdout`` (seeds ``S+N .. S+N+K-1``), each a
dataset root that ``n0-check`` and ``client.dataset.open_dataset`` take directly, plus ``OUT/task.json``
(the task's constants, the seeds and the expert's success rates). Episodes go through
``client.recorder.EpisodeRecorder``: state = measured pose + gripper, action = the commanded absolute
container, cameras at 224x224, tactile at the sensors' native 240x320 (lossless), the expert's plan as
``action.chunk`` (chunk-relative, ``world_delta``) on the frames where it was made, outcome
success/failure, and the episode's hidden parameters (stiffness, diameter, peak force) as notes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from kinematics.relative import to_relative
from tasks.grasp import (
    CAMERAS,
    DEFAULT_PROMPT,
    ROBOT_NAME,
    TACTILE_VIEWS,
    GraspConfig,
    GraspTask,
    ScriptedExpert,
    task_description,
)

CHUNK_CONVENTION = "world_delta"


def open_recorder(root: Path | str, config: GraspConfig):
    """An ``EpisodeRecorder`` laid out for the grasp task."""
    from client.recorder import EpisodeRecorder

    return EpisodeRecorder(
        root,
        fps=config.fps,
        cameras=dict.fromkeys(CAMERAS, config.camera_size),
        tactile=dict.fromkeys(TACTILE_VIEWS, config.tactile_size),
        state_dim=32,
        action_dim=32,
        robot=ROBOT_NAME,
        chunk_horizon=config.chunk_horizon,
    )


def record_episode(recorder, seed: int, config: GraspConfig | None = None,
                   prompt: str = DEFAULT_PROMPT) -> dict[str, Any]:
    """Run the scripted expert on seed ``seed`` and record every tick; returns the episode's outcome."""
    env = GraspTask(seed, config)
    expert = ScriptedExpert(seed, env.config)
    obs = env.reset()
    recorder.start_episode(prompt)
    try:
        while not env.done:
            plan = expert.plan(env)
            chunk = to_relative(plan, obs["state"], CHUNK_CONVENTION, num_arms=1).astype("float32")
            for k, action in enumerate(plan):
                if env.done:
                    break
                recorder.add_frame(state=obs["state"], action=action, cameras=obs["images"],
                                   tactile=obs["tactile"], chunk=chunk if k == 0 else None)
                obs = env.step(action)
    except BaseException:
        recorder.discard_episode()
        raise
    outcome = env.outcome()
    outcome["episode_index"] = recorder.end_episode("success" if outcome["success"] else "failure",
                                                    notes=json.dumps(outcome, sort_keys=True))
    return outcome


def write_dataset(root: Path | str, seeds: Sequence[int], config: GraspConfig | None = None,
                  prompt: str = DEFAULT_PROMPT, progress: bool = False) -> dict[str, Any]:
    """Record one expert episode per seed into a new dataset at ``root``; returns a summary."""
    root = Path(root)
    if (root / "meta" / "info.json").exists():
        raise FileExistsError(f"{root}: a dataset is already there; choose a new output directory")
    config = config or GraspConfig()
    started = time.perf_counter()
    outcomes = []
    with open_recorder(root, config) as recorder:
        for i, seed in enumerate(seeds):
            outcomes.append(record_episode(recorder, seed, config, prompt))
            if progress:
                print(f"  {root.name}: episode {i + 1}/{len(seeds)} (seed {seed}) "
                      f"{'success' if outcomes[-1]['success'] else 'failure'}", file=sys.stderr, flush=True)
    successes = sum(o["success"] for o in outcomes)
    return {
        "root": str(root),
        "seeds": [int(s) for s in seeds],
        "episodes": len(outcomes),
        "frames": sum(o["ticks"] for o in outcomes),
        "successes": successes,
        "expert_success_rate": successes / max(1, len(outcomes)),
        "wall_s": round(time.perf_counter() - started, 2),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="n0-make-task-data",
        description="Record scripted-expert episodes of the compliant grasp-and-lift task as LeRobot v3.0 "
        "datasets: OUT/train and OUT/holdout (disjoint seeds), plus OUT/task.json.",
    )
    parser.add_argument("out", type=Path, help="output directory (must not hold datasets already)")
    parser.add_argument("--episodes", type=int, default=100, help="training episodes (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="first training seed (default 0)")
    parser.add_argument("--holdout", type=int, default=0,
                        help="held-out episodes, on the seeds after the training ones (default 0)")
    parser.add_argument("--episode-ticks", type=int, default=None,
                        help=f"ticks per episode at 30 fps (default {GraspConfig().episode_ticks})")
    parser.add_argument("--prompt", default=DEFAULT_PROMPT, help=f"task prompt (default {DEFAULT_PROMPT!r})")
    parser.add_argument("--progress", action="store_true", help="print one line per episode to stderr")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes: expected at least 1, got {args.episodes}")
    if args.holdout < 0:
        parser.error(f"--holdout: expected 0 or more, got {args.holdout}")
    config = GraspConfig()
    if args.episode_ticks is not None:
        # The still baseline period alone is 0.6-0.8 s; shorter episodes would not hold it.
        if args.episode_ticks < config.fps:
            parser.error(f"--episode-ticks: expected at least {config.fps} (1 s), got {args.episode_ticks}")
        config = replace(config, episode_ticks=args.episode_ticks)
    splits = {"train": list(range(args.seed, args.seed + args.episodes))}
    if args.holdout:
        start = args.seed + args.episodes
        splits["holdout"] = list(range(start, start + args.holdout))
    for name in splits:
        if (args.out / name / "meta" / "info.json").exists():
            parser.error(f"{args.out / name}: a dataset is already there; choose a new OUT")
    args.out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"splits": {}}
    started = time.perf_counter()
    for name, seeds in splits.items():
        result = write_dataset(args.out / name, seeds, config, args.prompt, progress=args.progress)
        summary["splits"][name] = result
        print(f"{name}: {result['episodes']} episodes, {result['frames']} frames, expert success "
              f"{result['successes']}/{result['episodes']} ({result['expert_success_rate']:.0%}), seeds "
              f"{seeds[0]}..{seeds[-1]}, {result['wall_s']:.1f} s -> {result['root']}")
    summary["wall_s"] = round(time.perf_counter() - started, 2)
    description = dict(task_description(config))
    description["prompt"] = args.prompt
    description["chunk_convention"] = CHUNK_CONVENTION
    (args.out / "task.json").write_text(json.dumps({**description, **summary}, indent=2))
    print(f"total: {summary['wall_s']:.1f} s; task description in {args.out / 'task.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
