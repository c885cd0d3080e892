"""``n0-make-task-data``: record scripted-expert episodes of the grasp task as LeRobot v3.0 datasets.

    n0-make-task-data OUT --episodes 100 --seed 0 --holdout 20

writes ``OUT/train`` (seeds ``S .. S+N-1``) and ``OUT/holdout`` (seeds ``S+N .. S+N+K-1``), each a
dataset root that ``n0-check`` and ``episodes.dataset.open_dataset`` take directly, plus ``OUT/task.json``
(the task's constants, the seeds and the expert's success rates). Episodes go through
``episodes.recorder.EpisodeRecorder``: state = measured pose + gripper, action = the commanded absolute
container, cameras at 224x224, tactile at the sensors' native 240x320 (lossless), ``action.chunk``
(chunk-relative, ``world_delta``) on every frame: the expert's plan where it planned, elsewhere the
plan it would make from there (``--chunks plans``: only the former), outcome success/failure, and the
episode's hidden parameters (stiffness, diameter, peak force) as notes.

    n0-make-task-data OUT --episodes 100 --seed 2000 --policy CKPT [--expert-chunks 0.2]

records DAgger-style relabelled episodes instead: the policy served from ``CKPT`` (or a running
server's address) drives each scene, the expert labels every frame.

ALTER's deployment corpus, three mutually exclusive categories (in each episode's notes):

    n0-make-task-data corpus/demos --episodes 100                            # demonstration
    n0-make-task-data corpus/rollouts --episodes 100 --seed 3000 --policy CKPT   # autonomous
    n0-make-task-data corpus/hil --episodes 60 --seed 4000 --policy CKPT --hil   # hil
    n0-make-task-data corpus/recovery --episodes 40 --seed 5000 --recovery mixed  # recovery (HIL)

Ctrl-C ends a recording in one line (exit 130): the episode being recorded is dropped, every
complete one stays (the dataset passes ``n0-check``), and the same command with ``--resume``
records the remaining seeds (it checks that the recorded episodes are the first seeds, in order).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from collections.abc import Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from client.cli import fail, interrupted, interrupts_deferred
from client.local_server import ServerStartError
from client.n0_client import N0ClientError
from client.runtime import Chunk, ChunkAgent, Runtime, Subscriber, Tick
from kinematics.relative import DEFAULT_CONVENTION, to_relative
from tasks.grasp import (
    CAMERAS,
    DEFAULT_PROMPT,
    ROBOT_NAME,
    TACTILE_VIEWS,
    GraspConfig,
    GraspTask,
    ScriptedExpert,
    ServedPolicy,
    task_description,
)

CHUNK_CONVENTION = DEFAULT_CONVENTION
CHUNK_LABELS = ("every-frame", "plans")


def open_recorder(root: Path | str, config: GraspConfig):
    """An ``EpisodeRecorder`` laid out for the grasp task."""
    from episodes.recorder import EpisodeRecorder

    return EpisodeRecorder(
        root,
        fps=config.fps,
        cameras=dict.fromkeys(CAMERAS, config.camera_size),
        tactile=dict.fromkeys(TACTILE_VIEWS, config.tactile_size),
        state_dim=32,
        action_dim=32,
        robot=ROBOT_NAME,
        chunk_horizon=config.chunk_horizon,
        chunk_convention=CHUNK_CONVENTION,
    )


def record_episode(recorder, seed: int, config: GraspConfig | None = None,
                   prompt: str = DEFAULT_PROMPT, chunks: str = "every-frame",
                   policy: ServedPolicy | None = None, expert_chunks: float = 0.0,
                   hil: bool = False) -> dict[str, Any]:
    """Run the scripted expert on seed ``seed`` and record every tick; returns the episode's outcome.

    ``chunks`` says which frames carry an ``action.chunk``: ``"plans"``, the frames where the expert
    planned (every H ticks; the chunk it then executed), or ``"every-frame"``, those plus, on every
    other frame, the chunk the expert would plan from there (same view of the scene, no command
    noise; not executed): the label ``n0-train --target recorded`` trains on.

    With ``policy`` (DAgger-style relabelling) the served policy drives the scene instead, one whole
    chunk per request (full-chunk execution), except that with probability ``expert_chunks`` a
    chunk boundary's expert plan runs in its place. The recorded actions are what ran; the labels,
    on every frame, are the expert's.

    ``hil`` (with ``policy``): human-in-the-loop rollouts. At the tick where the policy gets into
    trouble (``needs_help``: pads squeezing near the crush force, the ball slipping or dropped, the
    gripper closed on nothing) the scripted expert takes over, mid-chunk (the policy's chunk is
    dropped), for ``TAKEOVER_CHUNKS`` chunks, as a human corrector would, and those frames are
    recorded with ``intervention`` set.

    The episode's category (``demonstration``, ``autonomous``, ``hil``) is in its notes.
    """
    if chunks not in CHUNK_LABELS:
        raise ValueError(f"chunks: expected one of {CHUNK_LABELS}, got {chunks!r}")
    if policy is not None and chunks != "every-frame":
        raise ValueError("chunks: a policy-driven episode is labelled on every frame ('every-frame')")
    if not 0.0 <= expert_chunks <= 1.0:
        raise ValueError(f"expert_chunks: expected a probability in [0, 1], got {expert_chunks}")
    if hil and policy is None:
        raise ValueError("hil: a human-in-the-loop rollout needs a policy to correct")
    env = GraspTask(seed, config)
    if policy is not None and policy.horizon != env.config.chunk_horizon:
        raise ValueError(f"policy: serves chunks of {policy.horizon} steps; the task's expert plans "
                         f"{env.config.chunk_horizon}")
    driver = _Driver(env, policy, expert_chunks, seed, hil)
    labels = _Labels(recorder, env, prompt, chunks)
    Runtime(env, ChunkAgent(driver, env.config.chunk_horizon), [labels]).run_episode()
    outcome = env.outcome()
    outcome["driver"] = "expert" if policy is None else "policy"
    outcome["category"] = "demonstration" if policy is None else "hil" if hil else "autonomous"
    outcome["chunk_starts"] = labels.chunk_starts
    if policy is not None:
        outcome["policy_chunks"] = driver.policy_chunks
    if hil:
        outcome["corrections"] = driver.corrections
    return _publish(recorder, outcome)


def _publish(recorder: Any, outcome: dict[str, Any]) -> dict[str, Any]:
    """End the recorded episode with ``outcome`` in its notes; an interrupt before that drops it (an
    episode without its outcome would not be complete)."""
    try:
        with interrupts_deferred():
            outcome["episode_index"] = recorder.end_episode("success" if outcome["success"] else "failure",
                                                            notes=json.dumps(outcome, sort_keys=True))
    except BaseException:
        if recorder.recording:
            recorder.discard_episode()
        raise
    return outcome


TAKEOVER_CHUNKS = 2  # chunks a corrector plays once it takes over


def needs_help(env: GraspTask) -> str | None:
    """Why a corrector would take over now (None: the policy is doing fine). Read from the
    simulator's state, as a person watching the cell would see it."""
    cfg = env.config
    if env.holding and env.force > 0.8 * cfg.crush_force:
        return "squeezing near the crush force"
    if env.ever_slipped and not env.holding:
        return "the ball slipped or dropped"
    if env.gap < 2 * env.radius and not env.holding and env.gripper_command > 0.1:
        return "the gripper closed on nothing"  # narrower than the ball, and not holding it
    return None


class _Driver:
    """Who plays each chunk: the expert, or the served policy, with the expert's plan in its place
    at a boundary with probability ``expert_chunks``, or (``hil``) for ``TAKEOVER_CHUNKS`` chunks
    once the policy needs help."""

    def __init__(self, env: GraspTask, policy: ServedPolicy | None, expert_chunks: float, seed: int,
                 hil: bool = False) -> None:
        self.env, self.policy, self.expert_chunks, self.hil = env, policy, expert_chunks, hil
        self.expert = ScriptedExpert(seed, env.config)
        self.mixing = np.random.default_rng([seed, 0xDA66E2])
        self.policy_chunks = 0
        self.corrections: list[dict[str, Any]] = []  # when and why the expert took over
        self._takeover_left = 0
        self._playing = "policy"  # who plays the current chunk

    def reset(self) -> None:
        if self.policy is not None:
            self.policy.reset()

    def plan(self, observation: dict[str, Any]) -> Chunk:
        chunk = self._plan(observation)
        self._playing = chunk.source
        return chunk

    def _plan(self, observation: dict[str, Any]) -> Chunk:
        if self.policy is not None:
            # Asked at every boundary, even when the expert's plan runs: the session then sees the
            # episode as served (its tactile baseline is the first frame).
            chunk = self.policy.plan(observation)
            if self.hil:
                if self._takeover_left == 0:
                    self._take_over_if_needed()
                if self._takeover_left:
                    self._takeover_left -= 1
                    return Chunk(self.expert.plan(self.env), source="correction")
            if not self.mixing.random() < self.expert_chunks:
                self.policy_chunks += 1
                return chunk
        return Chunk(self.expert.plan(self.env), source="expert")

    def _take_over_if_needed(self) -> bool:
        why = needs_help(self.env)
        if why is not None:
            self._takeover_left = TAKEOVER_CHUNKS
            self.corrections.append({"tick": self.env.tick, "why": why})
        return why is not None

    def interrupt(self, observation: dict[str, Any]) -> Chunk | None:
        """A corrector watching every tick takes over mid-chunk (the policy's chunk is dropped)."""
        if not self.hil or self._playing == "correction" or not self._take_over_if_needed():
            return None
        self._takeover_left -= 1
        self._playing = "correction"
        return Chunk(self.expert.plan(self.env), source="correction")


class _Labels(Subscriber):
    """Records every tick with its ``action.chunk`` label: the expert's plan where it planned the chunk
    that runs, elsewhere (``every-frame``) the plan it would make from there."""

    def __init__(self, recorder: Any, env: GraspTask, prompt: str, chunks: str) -> None:
        self.recorder, self.env, self.prompt, self.chunks = recorder, env, prompt, chunks
        # Same per-episode perception and timing as the expert (seeded alike), its own noise stream,
        # so labelling never changes what the expert executes.
        self.labeller = ScriptedExpert(env.seed, env.config, action_noise=False)
        self.chunk_starts: list[int] = []  # frames where a chunk began (a plan, or a takeover)

    def on_episode_start(self, observation: Any) -> None:
        self.recorder.start_episode(self.prompt)

    def on_tick(self, tick: Tick) -> None:
        obs = tick.observation
        if tick.new_chunk:
            self.chunk_starts.append(int(tick.index))
        if tick.new_chunk and tick.chunk.source in ("expert", "correction", "recovery"):
            label = tick.chunk.steps  # the plan that runs
        else:
            label = self.labeller.plan(self.env) if self.chunks == "every-frame" else None
        chunk = (None if label is None else
                 to_relative(label, obs["state"], CHUNK_CONVENTION, num_arms=1).astype("float32"))
        self.recorder.add_frame(state=obs["state"], action=tick.action, cameras=obs["images"],
                                tactile=obs["tactile"], chunk=chunk,
                                intervention=tick.chunk.source in ("correction", "recovery"))

    def on_episode_error(self, error: BaseException) -> None:
        self.recorder.discard_episode()


RECOVERY_ERRORS = ("missed", "dropped")


class _FromHere:
    """The environment as it is now: an episode that starts from its current state (reset does not
    reset it)."""

    def __init__(self, env: GraspTask) -> None:
        self.env = env

    def reset(self) -> dict[str, Any]:
        return self.env.observation()

    def step(self, action: np.ndarray) -> dict[str, Any]:
        return self.env.step(action)

    @property
    def done(self) -> bool:
        return self.env.done


class _Recovery:
    """The corrector's chunks of a staged-recovery episode."""

    def __init__(self, env: GraspTask, expert: ScriptedExpert) -> None:
        self.env, self.expert = env, expert

    def reset(self) -> None:
        pass

    def plan(self, observation: dict[str, Any]) -> Chunk:
        return Chunk(self.expert.plan(self.env), source="recovery")


def record_recovery_episode(recorder, seed: int, config: GraspConfig | None = None,
                            prompt: str = DEFAULT_PROMPT, error: str = "missed") -> dict[str, Any]:
    """A staged-recovery episode: a faulty run of the expert (``missed``: it sees the ball 7 cm off
    and closes beside it; ``dropped``: it squeezes to 0.3 N, and the ball slips out at lift) leads
    the scene to an error state, unrecorded; the recording starts there, and the correct expert
    recovers, every frame a correction (``intervention`` set). Its category is ``recovery``."""
    if error not in RECOVERY_ERRORS:
        raise ValueError(f"error: expected one of {RECOVERY_ERRORS}, got {error!r}")
    env = GraspTask(seed, config)
    env.reset()
    faulty = ScriptedExpert(seed, env.config)
    if error == "missed":
        faulty.perception_xy = faulty.perception_xy + np.array([0.0, 0.07])
    else:
        faulty.target_force = 0.3
    why = None
    while not env.done and why is None:
        for action in faulty.plan(env):
            env.step(action)
            why = needs_help(env)
            if env.done or why is not None:  # the error state: the recording starts here
                break
    if why is None:
        raise RuntimeError(f"seed {seed}: the faulty run ({error}) never reached an error state")
    start_tick = env.tick
    labels = _Labels(recorder, env, prompt, "every-frame")
    corrector = ScriptedExpert(seed, env.config)
    Runtime(_FromHere(env), ChunkAgent(_Recovery(env, corrector), env.config.chunk_horizon),
            [labels]).run_episode()
    outcome = env.outcome()
    outcome.update(driver="expert", category="recovery", error=error, error_state=why, error_tick=start_tick,
                   ticks=env.tick - start_tick,
                   crush_tick=None if env.crush_tick is None else max(0, env.crush_tick - start_tick))
    return _publish(recorder, outcome)


class ResumeMismatch(FileExistsError):
    """``--resume`` found a dataset whose episodes are not the first ones this command records."""


def recorded_outcomes(root: Path | str, seeds: Sequence[int], category: str) -> list[dict[str, Any]]:
    """The outcomes (from the notes) of the episodes already in the dataset at ``root``, checked to be
    the first ``seeds`` in order and of ``category``: what a resumed recording keeps."""
    from episodes.dataset import open_dataset

    ds = open_dataset(root)
    outcomes = []
    for i in ds.episodes:
        try:
            notes = json.loads(ds.episode_meta(i).get("notes") or "")
        except json.JSONDecodeError:
            notes = {}
        if i >= len(seeds) or notes.get("seed") != seeds[i] or notes.get("category") != category:
            expected = f"seed {seeds[i]}, {category}" if i < len(seeds) else "no episode (all seeds recorded)"
            raise ResumeMismatch(f"{root}: episode {i} is seed {notes.get('seed')!r}, "
                                 f"{notes.get('category')!r}; resuming this command expects {expected}: "
                                 "not the dataset this command was recording; choose a new output directory")
        outcomes.append(notes)
    return outcomes


def write_dataset(root: Path | str, seeds: Sequence[int], config: GraspConfig | None = None,
                  prompt: str = DEFAULT_PROMPT, progress: bool | None = None,
                  chunks: str = "every-frame", policy: ServedPolicy | None = None,
                  expert_chunks: float = 0.0, hil: bool = False,
                  recovery: str | None = None, resume: bool = False) -> dict[str, Any]:
    """Record one episode per seed (the expert's, or with ``policy`` the policy's, relabelled; with
    ``hil`` corrected where it needs help; with ``recovery`` (an error kind, or ``mixed``: the kinds
    in turn) staged-recovery episodes) into a new dataset at ``root``; returns a summary.
    ``progress``: a bar on stderr (None: on a terminal only). ``resume``: a dataset already at
    ``root`` holding the first seeds' episodes (an interrupted run) gets the remaining ones."""
    from client.cli import progress as bar

    root = Path(root)
    seeds = [int(s) for s in seeds]
    category = ("recovery" if recovery is not None else "demonstration" if policy is None
                else "hil" if hil else "autonomous")
    outcomes: list[dict[str, Any]] = []
    if (root / "meta" / "info.json").exists():
        if not resume:
            raise FileExistsError(f"{root}: a dataset is already there; choose a new output directory "
                                  "(or resume an interrupted recording)")
        outcomes = recorded_outcomes(root, seeds, category)
    resumed_from = len(outcomes)
    config = config or GraspConfig()
    started = time.perf_counter()
    with open_recorder(root, config) as recorder:
        episodes = bar(seeds[resumed_from:], root.name, progress, unit="ep")
        for i, seed in enumerate(episodes, start=resumed_from):
            if recovery is not None:
                kind = RECOVERY_ERRORS[i % len(RECOVERY_ERRORS)] if recovery == "mixed" else recovery
                outcomes.append(record_recovery_episode(recorder, seed, config, prompt, kind))
            else:
                outcomes.append(record_episode(recorder, seed, config, prompt, chunks, policy, expert_chunks,
                                               hil))
            if hasattr(episodes, "set_postfix"):
                episodes.set_postfix(success=f"{sum(o['success'] for o in outcomes)}/{len(outcomes)}")
    successes = sum(o["success"] for o in outcomes)
    return {
        "root": str(root),
        "driver": "expert" if policy is None else "policy",
        "categories": sorted({o["category"] for o in outcomes}),
        "policy": None if policy is None else policy.spec.model,
        "expert_chunks": expert_chunks if policy is not None else None,
        "seeds": seeds,
        "resumed_from": resumed_from,
        "episodes": len(outcomes),
        "frames": sum(o["ticks"] for o in outcomes),
        "successes": successes,
        "success_rate": successes / max(1, len(outcomes)),
        "wall_s": round(time.perf_counter() - started, 2),
    }


@contextlib.contextmanager
def served_policy(source: str, prompt: str = DEFAULT_PROMPT) -> Iterator[ServedPolicy]:
    """A ``ServedPolicy`` for ``source``: a server address (``tcp://...``, ``ipc://...``), or a
    checkpoint directory served for the duration by its own ``n0-serve`` on loopback."""
    from client.local_server import start_server
    from client.n0_client import N0Client

    if "://" in source:
        with N0Client(source, timeout_s=60.0) as client:
            yield ServedPolicy(client, prompt)
        return
    if not Path(source).is_dir():
        raise FileNotFoundError(f"--policy {source!r}: neither a server address nor a checkpoint directory")
    with start_server("--checkpoint", source, "--log-interval-s", "3600") as server:
        with N0Client(server.address, timeout_s=60.0) as client:
            yield ServedPolicy(client, prompt)
        server.stop()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="n0-make-task-data",
        description="Record scripted-expert episodes of the compliant grasp-and-lift task as LeRobot v3.0 "
        "datasets: OUT/train and OUT/holdout (disjoint seeds), plus OUT/task.json; with --policy, "
        "episodes a served policy drives, relabelled by the expert.",
    )
    parser.add_argument("out", type=Path, help="output directory (must not hold datasets already)")
    parser.add_argument("--episodes", type=int, default=100, help="training episodes (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="first training seed (default 0)")
    parser.add_argument("--holdout", type=int, default=0,
                        help="held-out episodes, on the seeds after the training ones (default 0)")
    parser.add_argument("--end-at-completion", action="store_true",
                        help=f"end an episode once the task is complete (a successful grasp held with the "
                             f"arm still for {GraspConfig().completion_s} s) instead of at --episode-ticks")
    parser.add_argument("--episode-ticks", type=int, default=None,
                        help=f"ticks per episode at 30 fps (default {GraspConfig().episode_ticks})")
    parser.add_argument("--prompt", default=DEFAULT_PROMPT, help=f"task prompt (default {DEFAULT_PROMPT!r})")
    parser.add_argument("--chunks", choices=CHUNK_LABELS, default="every-frame",
                        help="frames that carry an action.chunk: every frame (the expert's plan from "
                             "there; default) or only where it planned")
    parser.add_argument("--policy", default=None, metavar="CKPT_OR_ADDRESS",
                        help="DAgger-style relabelling: this policy (a checkpoint directory, served on "
                             "loopback for the run, or a running server's address) drives every "
                             "episode and the expert labels every frame")
    parser.add_argument("--expert-chunks", type=float, default=0.0, metavar="P",
                        help="with --policy: the probability that a chunk boundary runs the expert's "
                             "plan instead of the policy's (default 0)")
    parser.add_argument("--hil", action="store_true",
                        help="with --policy: human-in-the-loop rollouts, the expert taking over for "
                             f"{TAKEOVER_CHUNKS} chunks where the policy needs help (intervention set)")
    parser.add_argument("--recovery", choices=(*RECOVERY_ERRORS, "mixed"), default=None,
                        help="staged-recovery episodes: recorded from an error state (a missed grasp, a "
                             "dropped ball; mixed: in turn) while the expert recovers")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run (Ctrl-C keeps every complete episode): the same "
                             "command with --resume records the seeds not yet in OUT's datasets")
    shown = parser.add_mutually_exclusive_group()
    shown.add_argument("--progress", dest="progress", action="store_const", const=True, default=None,
                       help="a progress bar per split on stderr even when it is not a terminal "
                            "(default: only on a terminal)")
    shown.add_argument("--no-progress", dest="progress", action="store_const", const=False,
                       help="no progress bars")
    args = parser.parse_args(argv)
    if args.policy is None and args.expert_chunks:
        parser.error("--expert-chunks: only with --policy")
    if args.hil and args.policy is None:
        parser.error("--hil: only with --policy (the policy whose rollouts are corrected)")
    if args.recovery is not None and args.policy is not None:
        parser.error("--recovery: the expert records recovery episodes; no --policy")
    if not 0.0 <= args.expert_chunks <= 1.0:
        parser.error(f"--expert-chunks: expected a probability in [0, 1], got {args.expert_chunks}")
    if args.policy is not None and args.chunks != "every-frame":
        parser.error("--chunks plans: a policy-driven episode is labelled on every frame")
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
    if args.end_at_completion:
        config = replace(config, end_at_completion=True)
    splits = {"train": list(range(args.seed, args.seed + args.episodes))}
    if args.holdout:
        start = args.seed + args.episodes
        splits["holdout"] = list(range(start, start + args.holdout))
    for name in splits:
        if (args.out / name / "meta" / "info.json").exists() and not args.resume:
            parser.error(f"{args.out / name}: a dataset is already there; choose a new OUT (or --resume "
                         "to continue an interrupted run of this command)")
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        summary = record_splits(args, splits, config)
    except (FileNotFoundError, FileExistsError, N0ClientError, ServerStartError) as exc:
        fail(parser.prog, str(exc))
    except KeyboardInterrupt:
        interrupted(parser.prog, f"{_kept(args.out, splits)}; the same command with --resume records "
                                 "the rest")
    description = dict(task_description(config))
    description["prompt"] = args.prompt
    description["chunk_convention"] = CHUNK_CONVENTION
    description["chunks"] = args.chunks
    (args.out / "task.json").write_text(json.dumps({**description, **summary}, indent=2))
    print(f"total: {summary['wall_s']:.1f} s; task description in {args.out / 'task.json'}")
    return 0


def _kept(out: Path, splits: dict[str, list[int]]) -> str:
    """What an interrupted run left: the complete episodes of each split."""
    kept = []
    for name, seeds in splits.items():
        info = out / name / "meta" / "info.json"
        episodes = json.loads(info.read_text())["total_episodes"] if info.exists() else 0
        kept.append(f"{out / name} keeps {episodes} of {len(seeds)} episodes")
    return ", ".join(kept)


def record_splits(args: argparse.Namespace, splits: dict[str, list[int]],
                  config: GraspConfig) -> dict[str, Any]:
    """Record every split (the expert's episodes, or the served policy's); returns the summary."""
    summary: dict[str, Any] = {"splits": {}}
    started = time.perf_counter()
    with contextlib.ExitStack() as stack:
        policy = None if args.policy is None else stack.enter_context(served_policy(args.policy, args.prompt))
        for name, seeds in splits.items():
            result = write_dataset(args.out / name, seeds, config, args.prompt, progress=args.progress,
                                   chunks=args.chunks, policy=policy, expert_chunks=args.expert_chunks,
                                   hil=args.hil, recovery=args.recovery, resume=args.resume)
            summary["splits"][name] = result
            resumed = f" ({result['resumed_from']} already there)" if result["resumed_from"] else ""
            print(f"{name}: {result['episodes']} episodes{resumed}, {result['frames']} frames, "
                  f"{result['driver']} success {result['successes']}/{result['episodes']} "
                  f"({result['success_rate']:.0%}), "
                  f"seeds {seeds[0]}..{seeds[-1]}, {result['wall_s']:.1f} s -> {result['root']}")
    summary["wall_s"] = round(time.perf_counter() - started, 2)
    return summary


if __name__ == "__main__":
    raise SystemExit(main())
