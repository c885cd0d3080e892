"""What the fleet path costs and gives: n0-fleet against a single n0-serve on the same model, in one run.

    python benchmarks/bench_fleet.py                      # the bundled grasp-tiny
    python benchmarks/bench_fleet.py --rounds 200 --affinity-predicts 10000

Every process is started here (Ray and Redis included); every model process computes with one
intra-op thread (OMP_NUM_THREADS=1, what Ray gives a replica of one CPU), so n0-serve and the
replicas compare like for like. The figures, each against the issue's targets:
  1. round trip, one client: n0-serve and a 1-replica fleet (with Redis, `--direct`) running side by
     side, predicts sent to each in turn (interleaved rounds, so load on the machine hits all alike):
     n0-serve, the fleet through its door, and the fleet with the robot sending its session's requests
     straight to the replica (the door's offer); median and p99 of each and each minus n0-serve.
                                                                               target: <= +1 ms
     Then the same against the data plane alone, without Ray: one replica process
     (`python -m server.replica --redis`) and one door (`python -m server.front_door --redis`), as a
     KubeRay door pod runs: what the door's hop costs, apart from Ray's processes beside it.
  2. CPU per predict: CPU time of every process of each (the fleet: its Ray cluster, replica,
     door and redis-server) over `--cpu-predicts` predicts to each, sent in five blocks taken in
     turns (n0-serve, the fleet through the door, the fleet direct), so drift hits all alike.
                                                                               target: <= 1.15x
  3. an idle fleet's CPU per second, over `--idle-s` without requests.        target: <= 30 ms/s
  4. affinity: a 2-replica fleet, `--sessions` robots sending `--affinity-predicts` predicts in all,
     concurrently; sessions that changed replica (the door's count and the replies').  target: 0
  5. re-homing: SIGKILL of the replica holding a session mid-episode; that session's next predict
     (the same observation and noise): its time, chunk difference and step; for a robot going
     through the doors, then (once Ray has replaced that replica) for one going direct.
                                                                               target: <= 0.5 s
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from client.local_server import call, start_server
from client.n0_client import N0Client
from tests.fleet_harness import FleetProcess, RedisProcess

REPO = Path(__file__).resolve().parent.parent
TICKS = os.sysconf("SC_CLK_TCK")


class Robot:
    def __init__(self, address: str | list[str], session: str, timeout_s: float = 120.0,
                 direct: bool = False) -> None:
        self.client = N0Client(address, session=session, timeout_s=timeout_s, direct=direct)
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
        self.infer_ms: list[float] = []  # the server's forward pass, per timed predict

    def predict(self, contact: bool = True):
        return self.client.predict(self.images, self.tactile[int(contact)], self.state, noise=self.noise)

    def timed(self) -> float:
        started = time.perf_counter()
        result = self.predict()
        took = (time.perf_counter() - started) * 1e3
        self.infer_ms.append(result.timing["infer_ms"])
        return took


# ---- CPU of a process tree, from /proc --------------------------------------------------------
def _stat(pid: int) -> list[str] | None:
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()  # fields from the state on (the name may hold spaces)


def session_cpu(sid: int, also: tuple[int, ...] = ()) -> dict[int, tuple[str, float]]:
    """pid -> (command line, user + system CPU seconds) of every live process of session `sid`
    (and of `also`)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        fields = _stat(int(entry.name))
        if fields is not None and (int(fields[3]) == sid or int(entry.name) in also):
            try:
                name = Path(f"/proc/{entry.name}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:80]
            except OSError:
                name = "?"
            found[int(entry.name)] = (name, (int(fields[11]) + int(fields[12])) / TICKS)  # utime, stime
    return found


def session_cpu_s(sid: int, also: tuple[int, ...] = ()) -> float:
    return sum(cpu for _, cpu in session_cpu(sid, also).values())


def breakdown(before: dict, after: dict, per: float, unit: str) -> list[str]:
    """The processes that used CPU between two `session_cpu` snapshots, most first."""
    rows = sorted(((cpu - before.get(pid, (name, 0.0))[1]) / per * 1e3, name)
                  for pid, (name, cpu) in after.items())
    return [f"     {ms:7.1f} ms {unit}  {name}" for ms, name in reversed(rows) if ms > 0.05][:12]


def fmt(a: np.ndarray) -> str:
    return f"median {np.median(a):8.2f} ms  p99 {np.percentile(a, 99):8.2f} ms"


def cpu_per_predict(pairs: list[tuple[Robot, Any]], predicts: int, blocks: int = 5) -> list[float]:
    """CPU ms per predict of each (robot, cpu-seconds function): `predicts` each, sent in `blocks`
    blocks taken in turns, so that a change of the machine's speed during the run hits all alike."""
    used = [0.0] * len(pairs)
    for _ in range(blocks):
        for i, (robot, cpu) in enumerate(pairs):
            before = cpu()
            for _ in range(predicts // blocks):
                robot.predict()
            used[i] += cpu() - before
    return [u / (predicts // blocks * blocks) * 1e3 for u in used]


def affinity(addresses: list[str], sessions: int, predicts: int) -> tuple[int, int, float]:
    """(sessions served by more than one replica, the doors' move count, seconds)."""
    robots = [Robot(addresses[i % len(addresses)], f"affinity-{i}") for i in range(sessions)]
    homes: list[set[str]] = [set() for _ in robots]
    left = [predicts]
    lock = threading.Lock()

    def run(i: int) -> None:
        while True:
            with lock:
                if left[0] <= 0:
                    return
                left[0] -= 1
            homes[i].add(robots[i].predict().extra["replica"])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(sessions)]
    started = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.monotonic() - started
    moves = sum(call(a, {"cmd": "info"}, 60.0)["fleet"]["session_moves"] for a in addresses)
    return sum(1 for h in homes if len(h) > 1), moves, elapsed


def rehome(addresses: list[str], direct: bool) -> tuple[float, float, float, int, bool]:
    """(ms of a normal predict, ms of the first predict after the session's replica was killed, max
    |chunk difference|, step advance, answered by another replica)."""
    robot = Robot(addresses, f"rehome-{'direct' if direct else 'door'}", direct=direct)
    normal = float(np.median([robot.timed() for _ in range(5)]))
    before = robot.predict()
    home = call(addresses[0], {"cmd": "info", "session": robot.client.session}, 60.0)["replica"]
    assert (before.address == home["direct"]) == direct, "the robot did not go where it was meant to"
    os.kill(home["pid"], signal.SIGKILL)
    started = time.perf_counter()
    after = robot.predict()
    took = (time.perf_counter() - started) * 1e3
    diff = float(np.max(np.abs(after.actions - before.actions)))
    return normal, took, diff, after.step - before.step, after.extra.get("replica") != home["id"]


def data_plane(what: list[str], redis_url: str) -> tuple[subprocess.Popen, subprocess.Popen, str]:
    """A replica process and a front door process over Redis (no Ray; `python -m server.replica` and
    `python -m server.front_door`, as two pods run them): (replica, door, the door's address)."""
    from client.local_server import wait_for_line

    env = {**os.environ, "N0_FLEET_TOKEN": "bench-data-plane", "PYTHONPATH": str(REPO)}
    log = Path(tempfile.mkstemp(prefix="n0-bench-dp-", suffix=".log")[1])
    started: list[subprocess.Popen] = []
    with open(log, "w") as err:
        try:
            replica = subprocess.Popen([sys.executable, "-m", "server.replica", *what, "--device", "cpu",
                                        "--redis", redis_url, "--id", "bench-r0", "--direct",
                                        "--batch-wait-ms", "2", "--log-interval-s", "3600", "--log-level",
                                        "WARNING"],
                                       stdout=subprocess.PIPE, stderr=err, text=True, env=env)
            started.append(replica)
            wait_for_line(replica, lambda line: line.startswith("n0-fleet replica bench-r0 serving"),
                          time.monotonic() + 300, log, "replica")
            door = subprocess.Popen([sys.executable, "-m", "server.front_door", "--redis", redis_url,
                                     "--replicas", "1", "--bind", "tcp://127.0.0.1:0", "--log-level",
                                     "WARNING"], stdout=subprocess.PIPE, stderr=err, text=True, env=env)
            started.append(door)
            line = wait_for_line(door, lambda text: "front door listening on" in text,
                                 time.monotonic() + 300, log, "front door")
        except BaseException:  # neither process outlives a failed start
            for proc in started:
                proc.kill()
                proc.wait(30)
            raise
    return replica, door, line.split()[-1]


def interleaved(robots: list[Robot], rounds: int, warmup: int) -> list[np.ndarray]:
    """Round trips of each robot in turns (which goes first rotates), after `warmup` each."""
    for _ in range(warmup):
        for robot in robots:
            robot.predict()
    out: list[list[float]] = [[] for _ in robots]
    for i in range(rounds):
        for k in range(len(robots)):
            j = (i + k) % len(robots)
            out[j].append(robots[j].timed())
    return [np.asarray(times) for times in out]


def wait_for_running(address: str, replicas: int, timeout_s: float = 300.0) -> None:
    """Until the fleet's door reaches `replicas` replicas again (Ray restarts a killed one)."""
    deadline = time.monotonic() + timeout_s
    while call(address, {"cmd": "info"}, 60.0)["fleet"]["replica_states"].get("RUNNING", 0) < replicas:
        if time.monotonic() > deadline:
            raise RuntimeError(f"fewer than {replicas} replicas running after {timeout_s:.0f} s")
        time.sleep(1.0)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = p.add_mutually_exclusive_group()
    source.add_argument("--preset", help="serve a preset (default: the bundled checkpoint)")
    source.add_argument("--checkpoint", help="serve this checkpoint directory")
    p.add_argument("--rounds", type=int, default=200, help="interleaved round-trip rounds")
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--cpu-predicts", type=int, default=100)
    p.add_argument("--idle-s", type=float, default=10.0)
    p.add_argument("--sessions", type=int, default=16)
    p.add_argument("--affinity-predicts", type=int, default=10_000)
    args = p.parse_args()
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by n0-serve, n0-fleet and its Ray workers
    what = (["--preset", args.preset] if args.preset else
            ["--checkpoint", args.checkpoint] if args.checkpoint else [])
    common = [*what, "--batch-wait-ms", "2", "--log-interval-s", "3600", "--log-level", "WARNING"]

    redis = RedisProcess()
    try:
        with start_server(*common) as single:
            fleet = FleetProcess(*common, "--replicas", "1", "--redis", redis.url, "--bind", "tcp://127.0.0.1:0",
                                 "--direct")
            try:
                serve_robot = Robot(single.address, "latency")
                fleet_robot = Robot(fleet.addresses[0], "latency")
                direct_robot = Robot(fleet.addresses[0], "latency-direct", direct=True)
                assert direct_robot.predict().address != fleet.addresses[0], "the direct robot used the door"
                base_a, via_a, direct_a = interleaved([serve_robot, fleet_robot, direct_robot], args.rounds,
                                                      args.warmup)
                fleet_sid = os.getsid(fleet.proc.pid)
                serve_cpu_s = lambda: session_cpu_s(-1, (single.proc.pid,))  # noqa: E731
                fleet_cpu_s = lambda: session_cpu_s(fleet_sid, (redis.proc.pid,))  # noqa: E731
                serve_cpu, fleet_cpu, direct_cpu = cpu_per_predict(
                    [(serve_robot, serve_cpu_s), (fleet_robot, fleet_cpu_s), (direct_robot, fleet_cpu_s)],
                    args.cpu_predicts)
                # Where it goes, process by process (one block each, after the interleaved ones).
                busy_before = session_cpu(fleet_sid, (redis.proc.pid,))
                cpu_per_predict([(fleet_robot, fleet_cpu_s)], args.cpu_predicts, blocks=1)
                busy = breakdown(busy_before, session_cpu(fleet_sid, (redis.proc.pid,)), args.cpu_predicts,
                                 "per predict")
                direct_before = session_cpu(fleet_sid, (redis.proc.pid,))
                cpu_per_predict([(direct_robot, fleet_cpu_s)], args.cpu_predicts, blocks=1)
                direct_busy = breakdown(direct_before, session_cpu(fleet_sid, (redis.proc.pid,)),
                                        args.cpu_predicts, "per predict")
                idle_before = session_cpu(fleet_sid, (redis.proc.pid,))
                time.sleep(args.idle_s)
                idle_after = session_cpu(fleet_sid, (redis.proc.pid,))
                idle = sum(c for _, c in idle_after.values()) - sum(c for _, c in idle_before.values())
                idle = idle / args.idle_s * 1e3
                quiet = breakdown(idle_before, idle_after, args.idle_s, "per second")
            finally:
                fleet.stop()
            replica, door, door_address = data_plane(what, redis.url)
            try:
                plane_robot = Robot(door_address, "latency-data-plane")
                plane_direct = Robot(door_address, "latency-data-plane-direct", direct=True)
                base_b, plane_a, plane_d = interleaved([serve_robot, plane_robot, plane_direct], args.rounds,
                                                       args.warmup)
                plane_pids = (replica.pid, door.pid, redis.proc.pid)
                plane_cpu_s = lambda: session_cpu_s(-1, plane_pids)  # noqa: E731
                serve_cpu_b, plane_cpu, plane_direct_cpu = cpu_per_predict(
                    [(serve_robot, serve_cpu_s), (plane_robot, plane_cpu_s), (plane_direct, plane_cpu_s)],
                    args.cpu_predicts)
                plane_idle = session_cpu_s(-1, plane_pids)
                time.sleep(args.idle_s)
                plane_idle = (session_cpu_s(-1, plane_pids) - plane_idle) / args.idle_s * 1e3
            finally:
                for proc in (door, replica):
                    proc.terminate()
                    proc.wait(60)
            single.stop()
        fleet = FleetProcess(*common, "--replicas", "2", "--cpus-per-replica", "0.5", "--redis", redis.url,
                             "--bind", "tcp://127.0.0.1:0", "--front-doors", "2", "--direct")
        try:
            moved, moves, affinity_s = affinity(fleet.addresses, args.sessions, args.affinity_predicts)
            rehomed = {"through the doors": rehome(fleet.addresses, direct=False)}
            wait_for_running(fleet.addresses[0], 2)
            rehomed["direct"] = rehome(fleet.addresses, direct=True)
        finally:
            fleet.stop()
    finally:
        redis.stop()

    print(f"1. round trip, one client, {args.rounds} interleaved rounds after {args.warmup} warm-up:")
    print(f"   n0-serve             {fmt(base_a)}")
    for name, times in (("n0-fleet, 1 replica ", via_a), ("  ... direct         ", direct_a)):
        print(f"   {name} {fmt(times)}")
        print(f"     - n0-serve         median {np.median(times) - np.median(base_a):+8.2f} ms  "
              f"p99 {np.percentile(times, 99) - np.percentile(base_a, 99):+8.2f} ms  (target <= +1 ms)")
    print("   the forward pass itself (the replies' infer_ms), median: n0-serve "
          f"{np.median(serve_robot.infer_ms[:args.rounds]):.2f} ms, the fleet's replica "
          f"{np.median(fleet_robot.infer_ms):.2f} ms (door) / {np.median(direct_robot.infer_ms):.2f} ms "
          "(direct)")
    print(f"   then without Ray (a replica and a door process over Redis), {args.rounds} more rounds:")
    print(f"   n0-serve             {fmt(base_b)}")
    for name, times in (("replica + door      ", plane_a), ("  ... direct         ", plane_d)):
        print(f"   {name}  {fmt(times)}")
        print(f"     - n0-serve         median {np.median(times) - np.median(base_b):+8.2f} ms  "
              f"p99 {np.percentile(times, 99) - np.percentile(base_b, 99):+8.2f} ms")
    print(f"   without Ray, CPU per predict over {args.cpu_predicts}: n0-serve {serve_cpu_b:.1f} ms, through "
          f"the door {plane_cpu:.1f} ms (x{plane_cpu / serve_cpu_b:.2f}), direct {plane_direct_cpu:.1f} ms "
          f"(x{plane_direct_cpu / serve_cpu_b:.2f}); idle {plane_idle:.1f} ms CPU per second")
    print(f"2. CPU per predict over {args.cpu_predicts}: n0-serve {serve_cpu:.1f} ms, fleet through the door "
          f"{fleet_cpu:.1f} ms (x{fleet_cpu / serve_cpu:.2f}), direct {direct_cpu:.1f} ms "
          f"(x{direct_cpu / serve_cpu:.2f}; target <= 1.15)")
    print("   the fleet's processes, per predict through the door:", *busy, sep="\n")
    print("   ... and direct:", *direct_busy, sep="\n")
    print(f"3. idle fleet: {idle:.1f} ms CPU per second over {args.idle_s:.0f} s (target <= 30)")
    print(*quiet, sep="\n")
    print(f"4. affinity: {args.affinity_predicts} predicts over {args.sessions} sessions, 2 replicas, "
          f"{affinity_s:.0f} s: {moved} sessions served by two replicas, {moves} moves counted (target 0)")
    for how, (normal, took, diff, advance, elsewhere) in rehomed.items():
        print(f"5. re-homing, {how}: normal predict {normal:.1f} ms; first after SIGKILL of its replica "
              f"{took:.1f} ms (+{(took - normal) / 1e3:.3f} s; target <= 0.5 s), max |chunk diff| "
              f"{diff:.2e}, step +{advance}, answered by the other replica: {elsewhere}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
