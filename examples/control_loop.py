"""Example control loop: a simulated arm driven by an `n0-serve` policy server.

    n0-serve --preset tiny --bind tcp://127.0.0.1:5556 &
    python examples/control_loop.py --server tcp://127.0.0.1:5556 --platform ur5e --chunks 3

The loop is what a robot's loop looks like, composed with `client.runtime`: the environment (here
`SimRobot`; on hardware, your sensor reads and command writes) gives an observation, the agent
(`PlatformClient`) gives the command for that tick, subscribers (here a printer; a recorder or a
Rerun logger alike) see every tick. `PlatformClient` asks the server for a chunk only when the
previous one has been executed to its last step, and checks each chunk before any of its commands
comes out.

The `tiny` preset serves random weights: its chunk-relative offsets are of order a metre and
its gripper channel is unbounded, which the safety layer rightly refuses. Against that preset
this example therefore shrinks the motion (`--action-scale`, default 0.002 for `tiny`) and
widens the accepted gripper range; both are printed. Against a trained checkpoint neither is
applied (scale 1.0).

Before the episode the loop measures the served model's latency with a few warm-up predicts on a
throwaway session. Where the platform's observation-age limit (0.5 s) is shorter than that latency
allows (a CPU server, a loaded GPU), the limit is raised to fit it, and both are printed; a chunk
computed from readings older than the limit is still refused, with the reason.

Ctrl-C stops the arm first (the rest of the chunk is dropped: no command of it goes out, and the
arm holds its last one), then closes the session and the connection, and ends in one line.

Exit status: 0 done, 2 a safety stop (the reason is printed) or unusable arguments (one line, e.g.
a dual-arm --platform against a single-arm model), 3 the server is unreachable or failed, 130
interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys

import numpy as np

from client.cli import OneLineParser, fail, interrupted, server_address
from client.n0_client import N0Client, N0ClientError
from client.platforms import get_platform, platform_names
from client.robot_client import PlatformClient
from client.runtime import Runtime, Subscriber, Tick
from client.safety import SafetyViolation
from client.sim import SimRobot

PROG = "control_loop.py"
UNTRAINED_PRESETS = ("tiny", "mid", "n0-vtla", "pi05")  # presets without a checkpoint: random weights
UNTRAINED_ACTION_SCALE = 0.002
UNTRAINED_GRIPPER_RANGE = (-6.0, 6.0)


def observation_age_limit(platform_limit_s: float, latency_s: float) -> float:
    """The platform's limit, or room for three times the measured latency plus 0.25 s for IK and
    the loop, whichever is more: a call slower than every warm-up one (a CPU shared with other
    work) must still pass."""
    return max(platform_limit_s, round(3.0 * latency_s + 0.25, 2))


class ChunkReport(Subscriber):
    """Prints each chunk as its first step goes out."""

    def on_tick(self, tick: Tick) -> None:
        if not tick.new_chunk:
            return
        chunk, command = tick.chunk, tick.action
        timing = chunk.result.timing
        note = " (tactile baseline re-captured: the server lost the session)" \
            if command.baseline_recaptured else ""
        print(f"chunk {tick.chunk_index}: server step {chunk.result.step}, "
              f"infer {timing.get('infer_ms', float('nan')):.1f} ms, roundtrip "
              f"{timing['roundtrip_ms']:.1f} ms, plan {chunk.plan_ms:.1f} ms, max IK error "
              f"{max(float(e.max()) for e in chunk.ik_pos_err) * 1e3:.3f} mm, baseline captured "
              f"{list(chunk.result.baseline_captured)}{note}")


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog=PROG, description=__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--server", type=server_address, default="tcp://127.0.0.1:5556",
                        help="n0-serve endpoint: tcp://HOST:PORT (HOST:PORT means the same)")
    parser.add_argument("--platform", default="ur5e", choices=platform_names())
    parser.add_argument("--chunks", type=int, default=3, help="chunks to execute, each to its last step")
    parser.add_argument("--prompt", default="pick up the red cube")
    parser.add_argument("--state-source", choices=("commanded", "measured"), default=None,
                        help="state sent with each request (default: the platform's, 'commanded')")
    parser.add_argument("--action-scale", type=float, default=None,
                        help="shrink chunk-relative motion (default: 1.0, or 0.002 for an untrained preset)")
    parser.add_argument("--max-observation-age", type=float, default=None,
                        help="refuse chunks computed from observations older than this, in seconds "
                             "(default: the platform's, 0.5 s, or what the served model's measured "
                             "latency needs where that is more)")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds per request attempt")
    parser.add_argument("--retries", type=int, default=3, help="re-sends on a fresh socket after a timeout")
    parser.add_argument("--realtime", action="store_true",
                        help="pace the loop at the platform's control rate")
    args = parser.parse_args(argv)
    if args.chunks < 1:
        parser.error(f"argument --chunks: expected at least 1, got {args.chunks}")
    if not args.timeout > 0:
        parser.error(f"argument --timeout: expected a positive number of seconds, got {args.timeout}")
    if args.retries < 0:
        parser.error(f"argument --retries: expected 0 or more, got {args.retries}")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return run(args)
    except StoppedByInterrupt as exc:  # the arm was stopped, then run's `with` closed the session
        interrupted(PROG, f"{exc}; session and connection closed")
    except KeyboardInterrupt as exc:
        if isinstance(exc.__context__, StoppedByInterrupt):  # a second Ctrl-C while the session closed
            interrupted(PROG, f"{exc.__context__}; closing the session was cut short")
        interrupted(PROG, "before the episode started; connection closed")  # the arm never moved


class StoppedByInterrupt(Exception):
    """Ctrl-C during the episode, after the arm was stopped; says how it was left."""


def run(args: argparse.Namespace) -> int:
    with N0Client(args.server, timeout_s=args.timeout, retries=args.retries) as client:
        try:
            spec = client.describe()
        except N0ClientError as exc:
            print(f"cannot reach the server: {exc}", file=sys.stderr)
            return 3
        platform = get_platform(args.platform)
        if args.state_source:
            platform = platform.replace(state_source=args.state_source)
        if args.max_observation_age is not None:
            platform = platform.replace(max_observation_age_s=args.max_observation_age)
        untrained = spec.model in UNTRAINED_PRESETS
        scale = args.action_scale if args.action_scale is not None else (
            UNTRAINED_ACTION_SCALE if untrained else 1.0)
        if untrained:
            lo, hi = UNTRAINED_GRIPPER_RANGE
            arms = tuple(dataclasses.replace(a, gripper=dataclasses.replace(a.gripper, container_closed=lo,
                                                                            container_open=hi))
                         for a in platform.arms)
            platform = platform.replace(arms=arms)
            print(f"note: server model {spec.model!r} is an untrained preset: chunk-relative motion "
                  f"scaled by {scale}, gripper container range widened to {UNTRAINED_GRIPPER_RANGE}")
        platform = platform.replace(action_scale=scale)
        print(f"server {args.server}: model {spec.model!r}, horizon {spec.action_horizon}, "
              f"convention {spec.action_convention!r}, device {spec.device}")
        print(f"platform {platform.name}: {platform.num_arms} arm(s) {[a.robot for a in platform.arms]}, "
              f"{platform.control_hz:g} Hz, state {platform.state_source}")

        robot = SimRobot(platform)
        start = [p[:3, 3] for p in robot.ee_poses()]
        try:
            policy = PlatformClient(platform, client, prompt=args.prompt)
        except ValueError as exc:  # the platform and the served model do not fit (arms, cameras, views)
            fail(PROG, f"--platform {args.platform}: {exc}")
        latency = policy.measure_latency(robot.observe())
        if args.max_observation_age is None:
            limit = observation_age_limit(platform.max_observation_age_s, latency)
            if limit > platform.max_observation_age_s:
                policy.set_max_observation_age(limit)
                print(f"observation age limit {limit:.2f} s: the served model's measured latency is "
                      f"{latency * 1e3:.0f} ms (slowest of 3 warm-up predicts), too slow for the platform's "
                      f"{platform.max_observation_age_s:.2f} s")
        print(f"predict latency {latency * 1e3:.0f} ms; observation age limit "
              f"{policy.limits.max_observation_age_s:.2f} s")
        runtime = Runtime(robot, policy, [ChunkReport()],
                          period_s=platform.control_period_s if args.realtime else None)
        try:
            # reset() opens the session (grippers open, no contact: the baseline is captured next),
            # then every tick is one command, a new chunk only after the last step of the previous one
            runtime.run_episode(until=lambda: policy.executor.chunks_completed >= args.chunks)
        except KeyboardInterrupt:
            # The robot first: drop the rest of the chunk so that none of its commands goes out (a real
            # arm's driver then holds the last command); the `with` closes the session on the way out.
            dropped = policy.stop()
            raise StoppedByInterrupt(
                f"arm stopped after {policy.executor.tick} ticks, holding its last command ({dropped} steps "
                f"of chunk {max(policy.executor.chunk_index, 0)} dropped)") from None
        except SafetyViolation as exc:
            print(f"safety stop ({exc.kind}): {exc}", file=sys.stderr)
            if exc.kind == "stale_observation":
                print(f"  the warm-up predicts took up to {latency * 1e3:.0f} ms; the server got slower "
                      "since (load, other robots): --max-observation-age raises the limit", file=sys.stderr)
            return 2
        except N0ClientError as exc:
            print(f"server unavailable: {exc}", file=sys.stderr)
            return 3

    moved = [round(float(np.linalg.norm(p[:3, 3] - s)) * 1e3, 1) for p, s in zip(robot.ee_poses(), start,
                                                                                  strict=True)]
    print(f"done: {policy.executor.tick} ticks, {policy.executor.chunks_completed} chunks, every step "
          f"executed; end-effector moved {moved} mm from where it started")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
