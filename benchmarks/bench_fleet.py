"""What the fleet path costs and gives: n0-fleet against a single n0-serve on the same model.

    python benchmarks/bench_fleet.py                       # the bundled grasp-tiny, 200 requests
    python benchmarks/bench_fleet.py --preset tiny --requests 300 --clients 8

Three figures, each from processes started here in this run (Ray and Redis included):
  1. added latency: one client, predicts back to back (fixed noise, the model's cameras and two
     tactile views), against `n0-serve` and then against `n0-fleet --replicas 1` with Redis; the
     fleet minus the single server, median and p99 of the round trip.
  2. throughput: `--clients` robots (one session each, each waiting for its reply before sending the
     next) for `--seconds`, against the single `n0-serve` and fleets of 1 and 2 replicas.
  3. re-homing: on the 2-replica fleet, kill the replica holding a session mid-episode; the time of
     that session's next predict, which another replica answers from the session read back from Redis.
Every model process computes with one intra-op thread (OMP_NUM_THREADS=1, what Ray gives a replica
of one CPU), so the single server and the replicas compare like for like.
"""

from __future__ import annotations

import argparse
import os
import signal
import threading
import time

import numpy as np

from client.local_server import call, start_server
from client.n0_client import N0Client
from tests.fleet_harness import FleetProcess, RedisProcess


class Robot:
    def __init__(self, address: str | list[str], session: str, timeout_s: float = 120.0) -> None:
        self.client = N0Client(address, session=session, timeout_s=timeout_s)
        spec = self.client.describe()
        rng = np.random.default_rng(len(session))
        self.images = {cam: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for cam in spec.cameras}
        rest = np.full((240, 320, 3), 90, np.uint8)
        touch = rest.copy()
        touch[60:180, 80:240] = 200
        self.tactile = ({v: rest for v in spec.tactile_views}, {v: touch for v in spec.tactile_views})
        self.noise = rng.standard_normal((spec.action_horizon, spec.action_dim)).astype(np.float32)
        self.state = np.zeros(spec.state_dim, np.float32)
        self.client.reset(prompt="pick up the ball")
        self.predict(contact=False)  # captures the baseline

    def predict(self, contact: bool = True):
        return self.client.predict(self.images, self.tactile[int(contact)], self.state, noise=self.noise)


def round_trips(address: str | list[str], requests: int, warmup: int) -> np.ndarray:
    robot = Robot(address, "latency")
    for _ in range(warmup):
        robot.predict()
    out = []
    for _ in range(requests):
        started = time.perf_counter()
        robot.predict()
        out.append((time.perf_counter() - started) * 1e3)
    return np.asarray(out)


def throughput(addresses: list[str], clients: int, seconds: float) -> tuple[float, float]:
    """(predicts/s, median batch) of `clients` robots running back to back for `seconds`."""
    robots = [Robot(addresses[i % len(addresses)], f"robot-{i}") for i in range(clients)]
    done: list[int] = [0] * clients
    batches: list[int] = []
    stop = time.monotonic() + seconds

    def run(i: int) -> None:
        while time.monotonic() < stop:
            batches.append(int(robots[i].predict().extra.get("batch", 1)))
            done[i] += 1

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    started = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(done) / (time.monotonic() - started), float(np.median(batches))


def rehome(addresses: list[str]) -> tuple[float, bool, bool]:
    """Seconds of the first predict after the session's replica is killed; (s, implicit reset, same
    replica)."""
    robot = Robot(addresses, "rehome")
    robot.predict()
    home = call(addresses[0], {"cmd": "info", "session": "rehome"}, 60.0)["replica"]
    os.kill(home["pid"], signal.SIGKILL)
    started = time.perf_counter()
    result = robot.predict()
    return time.perf_counter() - started, result.implicit_reset, result.extra.get("replica") == home["id"]


def fmt(a: np.ndarray) -> str:
    return f"median {np.median(a):7.2f} ms  p99 {np.percentile(a, 99):7.2f} ms"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = p.add_mutually_exclusive_group()
    source.add_argument("--preset", help="serve a preset (default: the bundled checkpoint)")
    source.add_argument("--checkpoint", help="serve this checkpoint directory")
    p.add_argument("--requests", type=int, default=200)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--seconds", type=float, default=20.0)
    args = p.parse_args()
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by n0-serve, n0-fleet and its Ray workers
    what = (["--preset", args.preset] if args.preset else
            ["--checkpoint", args.checkpoint] if args.checkpoint else [])
    common = [*what, "--batch-wait-ms", "2", "--log-interval-s", "3600", "--log-level", "WARNING"]

    redis = RedisProcess()
    try:
        with start_server(*common) as single:
            base = round_trips(single.address, args.requests, args.warmup)
            alone = throughput([single.address], args.clients, args.seconds)
            single.stop()
        fleet = FleetProcess(*common, "--replicas", "1", "--redis", redis.url, "--bind", "tcp://127.0.0.1:0")
        try:
            fleet_rt = round_trips(fleet.addresses[0], args.requests, args.warmup)
            one = throughput(fleet.addresses, args.clients, args.seconds)
        finally:
            fleet.stop()
        fleet = FleetProcess(*common, "--replicas", "2", "--cpus-per-replica", "0.5", "--redis", redis.url,
                             "--bind", "tcp://127.0.0.1:0", "--front-doors", "2")
        try:
            two = throughput(fleet.addresses, args.clients, args.seconds)
            rehome_s, implicit, same = rehome(fleet.addresses)
        finally:
            fleet.stop()
    finally:
        redis.stop()

    print(f"round trip, one client, {args.requests} predicts after {args.warmup} warm-up:")
    print(f"  n0-serve             {fmt(base)}")
    print(f"  n0-fleet, 1 replica  {fmt(fleet_rt)}")
    print(f"  added by the fleet   median {np.median(fleet_rt) - np.median(base):+7.2f} ms  "
          f"p99 {np.percentile(fleet_rt, 99) - np.percentile(base, 99):+7.2f} ms")
    print(f"throughput, {args.clients} clients for {args.seconds:.0f} s:")
    print(f"  n0-serve    {alone[0]:7.1f} predicts/s (median batch {alone[1]:.0f})")
    print(f"  1 replica   {one[0]:7.1f} predicts/s (median batch {one[1]:.0f})")
    print(f"  2 replicas  {two[0]:7.1f} predicts/s (median batch {two[1]:.0f}), x{two[0] / one[0]:.2f}")
    print(f"re-homing: the first predict after its replica was killed took {rehome_s:.2f} s "
          f"(implicit reset: {implicit}; answered by another replica: {not same})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
