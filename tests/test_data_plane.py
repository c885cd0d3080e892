"""The fleet's data plane without Ray: replicas (`server.replica.ReplicaServer`, n0-serve on a data
endpoint) and a front door (`server.front_door.FrontDoor`) forwarding to them over real ZeroMQ
sockets on loopback, with a real redis-server for the session mirror and the replica registry.
Placement is sticky, a lost replica's sessions move (counted) and go on, a replica added later takes
only new sessions, and only the fleet's doors are served. The last test runs a door as a pod
would: its own PID and mount namespaces, no Ray, no raylet, replicas found in Redis."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zmq

from client.codec import packb, unpackb
from client.n0_client import N0Client
from client.protocol import encode_body, predict_request
from server.config import ServerConfig

pytest.importorskip("redis", reason="the mirror needs the fleet extra: pip install -e '.[fleet]'")

TOKEN = "test-fleet-token"
CONFIG = ServerConfig(bind="tcp://127.0.0.1:0", batch_wait_ms=0.0, log_interval_s=3600)


@pytest.fixture(scope="module")
def policy():
    from server.policy import Policy

    return Policy.load("tiny", device="cpu")


@pytest.fixture(scope="module")
def redis_url() -> Iterator[str]:
    if shutil.which("redis-server") is None:
        pytest.fail("redis-server is not installed (Debian: apt-get install redis-server; .ci/run does)")
    from tests.fleet_harness import RedisProcess

    server = RedisProcess()
    yield server.url
    server.stop()


class Fleet:
    """Replicas and one door in this process; `lister` is what discovery sees."""

    def __init__(self, policy, redis_url: str | None, replicas: int, direct: bool = False) -> None:
        from server.front_door import FrontDoor

        self.policy, self.redis_url, self.direct = policy, redis_url, direct
        self.replicas: dict[str, object] = {}
        for i in range(replicas):
            self.add(f"r{i}")
        self.door = FrontDoor(CONFIG, TOKEN, replicas, self.lister)
        self.door.wait_for_replicas(60.0)
        self._door_thread = threading.Thread(target=self.door.serve, daemon=True)
        self._door_thread.start()
        self.address = self.door.address

    def add(self, rid: str):
        from server.replica import ReplicaServer

        replica = ReplicaServer(self.policy, CONFIG, rid, TOKEN, "127.0.0.1", self.redis_url,
                                direct=getattr(self, "direct", False))
        replica.start()
        self.replicas[rid] = replica
        return replica

    def lister(self) -> dict:
        return {rid: r.entry() for rid, r in self.replicas.items()}

    def kill(self, rid: str) -> None:
        self.replicas.pop(rid).stop()

    def stop(self) -> None:
        self.door.stop()
        self._door_thread.join(30)
        for replica in self.replicas.values():
            replica.stop()


class Robot:
    def __init__(self, address: str, session: str, direct: bool = True) -> None:
        self.client = N0Client(address, session=session, timeout_s=60.0, direct=direct)
        self.spec = self.client.describe()
        rng = np.random.default_rng(abs(hash(session)) % 2**32)
        self.images = {c: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for c in self.spec.cameras}
        self.noise = rng.standard_normal((self.spec.action_horizon, self.spec.action_dim)).astype(np.float32)
        self.state = np.zeros(self.spec.state_dim, np.float32)

    def predict(self, contact: bool):
        frame = np.full((64, 64, 3), 90, np.uint8)
        if contact:
            frame[16:48, 16:48] = 220
        return self.client.predict(self.images, {v: frame for v in self.spec.tactile_views}, self.state,
                                   noise=self.noise)


def _wait(condition, what: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_sessions_stay_on_their_replica_and_move_only_when_it_is_gone(policy, redis_url):
    fleet = Fleet(policy, redis_url, replicas=2)
    try:
        robots = [Robot(fleet.address, f"sticky-{i}") for i in range(8)]
        homes, before = {}, {}
        for robot in robots:
            robot.client.reset(prompt="pick up the ball")
            first = robot.predict(False)
            assert first.baseline_captured
            # The door's time and, inside it, the replica's own: the hop is the difference.
            assert 0 < first.timing["replica_ms"] <= first.timing["total_ms"], first.timing
            seen = {robot.predict(True).extra["replica"] for _ in range(2)}
            assert len(seen) == 1
            homes[robot.client.session] = seen.pop()
        assert set(homes.values()) == {"r0", "r1"}, homes  # the ring spreads them

        # A third replica: no session moves to it; new ones may land there.
        fleet.add("r2")
        _wait(lambda: fleet.door.links.reachable() == 3, "the third replica's link")
        for robot in robots:
            assert robot.predict(True).extra["replica"] == homes[robot.client.session]
        assert fleet.door.links.placement.moves == 0
        newcomers = {Robot(fleet.address, f"new-{i}").predict(False).extra["replica"] for i in range(12)}
        assert "r2" in newcomers

        # r0 is gone: its sessions move (each once, counted), their episodes go on from Redis.
        for robot in robots:
            before[robot.client.session] = robot.predict(True)
        on_r0 = [r for r in robots if homes[r.client.session] == "r0"]
        fleet.kill("r0")
        _wait(lambda: fleet.door.links.reachable() == 2, "the door to notice r0 is gone")
        for robot in robots:
            result = robot.predict(True)
            name = robot.client.session
            assert result.implicit_reset is False and result.baseline_captured == ()
            assert result.step == before[name].step + 1
            np.testing.assert_allclose(result.actions, before[name].actions, atol=1e-5)
            if homes[name] == "r0":
                assert result.extra["replica"] in ("r1", "r2")
            else:
                assert result.extra["replica"] == homes[name]
        assert fleet.door.links.placement.moves == len(on_r0)
        with N0Client(fleet.address) as observer:
            assert observer.info()["fleet"]["session_moves"] == len(on_r0)
            # r0 counts as UNREACHABLE until discovery stops listing it (the next refresh of the view).
            _wait(lambda: observer.info()["fleet"]["replica_states"] == {"RUNNING": 2, "UNREACHABLE": 0},
                  "the fleet view to drop r0")
    finally:
        fleet.stop()
    # A stopped door lists replicas no more (doors in one process do not leave threads behind).
    assert not fleet.door.discovery._thread.is_alive()


def test_robots_go_straight_to_their_sessions_replica_and_back_through_the_door_when_it_is_gone(
        policy, redis_url):
    """`--direct`: a door names the session's replica in its replies; the client sends the session's
    requests there, and falls back to the door (which re-homes the session) once the replica is gone."""
    fleet = Fleet(policy, redis_url, replicas=2, direct=True)
    try:
        robot = Robot(fleet.address, "straight")
        assert robot.client.reset(prompt="pick up the ball")["direct"].startswith("tcp://127.0.0.1:")
        first = robot.predict(False)
        home = first.extra["replica"]
        endpoint = fleet.replicas[home].direct_endpoint
        assert first.address == endpoint and robot.client.direct_address == endpoint
        assert "replica_ms" not in first.timing  # answered by the replica itself, not through a door
        before = robot.predict(True)
        assert before.address == endpoint and before.step == first.step + 1

        # The robots' endpoint serves only named sessions: a connection's implicit one is its door's.
        anonymous = zmq.Context.instance().socket(zmq.DEALER)
        anonymous.setsockopt(zmq.LINGER, 0)
        anonymous.connect(endpoint)
        try:
            rest = {v: np.zeros((64, 64, 3), np.uint8) for v in robot.spec.tactile_views}
            predict = predict_request(None, images=robot.images, state=robot.state, tactile=rest,
                                      request_id="predict")
            for cmd in ("reset", "predict", "close"):
                body = encode_body(predict, "msgpack") if cmd == "predict" else \
                    [packb({"cmd": cmd, "id": cmd})]
                anonymous.send_multipart([b"", *body])
                assert anonymous.poll(60_000), f"{cmd} without a session was not answered"
                reply = unpackb(anonymous.recv_multipart()[-1])
                assert (reply["status"], reply["code"], reply["field"], reply["id"]) == \
                    ("error", "bad_request", "session", cmd), reply
        finally:
            anonymous.close()
        with N0Client(fleet.address) as observer:
            info = observer.info()
        assert info["replica"]["direct"] in {r.direct_endpoint for r in fleet.replicas.values()}
        assert {r["id"]: r["direct"] for r in info["fleet"]["replicas_seen"]} == \
            {rid: r.direct_endpoint for rid, r in fleet.replicas.items()}

        fleet.kill(home)
        _wait(lambda: fleet.door.links.reachable() == 1, "the door to notice the replica is gone")
        moved = robot.predict(True)
        assert moved.address == fleet.address and moved.extra["replica"] != home
        assert moved.implicit_reset is False and not moved.session_reset and moved.baseline_captured == ()
        np.testing.assert_allclose(moved.actions, before.actions, atol=1e-5)  # same baseline, same noise
        assert moved.step == before.step + 1 and robot.client.direct_fallbacks == 1
        settled = robot.predict(True)  # and straight to the new replica from here on
        assert settled.address == fleet.replicas[moved.extra["replica"]].direct_endpoint
        assert settled.step == moved.step + 1
        robot.client.close()
    finally:
        fleet.stop()


@pytest.fixture(scope="module")
def direct_fleet(policy):
    fleet = Fleet(policy, None, replicas=1, direct=True)  # no registry entry outlives a test
    yield fleet
    fleet.stop()


@pytest.mark.parametrize(("name", "codes", "says"), [
    ("heavy-images", {"ok": 3}, None),
    ("nil-lists", {"bad_request": 2}, "unexpected field 'junk'"),
    ("nested-list-image", {"bad_request": 1}, ("items in its maps and lists", "of CPU to decode")),
    ("million-frames", {"too_large": 1}, "more than 256 array frames"),
    ("predict-flood", None, None),
])
def test_a_replicas_endpoint_for_robots_keeps_n0_serves_bounds(direct_fleet, name, codes, says):
    """The attacks of tests/test_hostile.py straight at a replica's endpoint for robots, a bystander
    robot on the same endpoint beside each: refused as n0-serve refuses them, the bystander served."""
    from tests.attacks import BY_NAME, Bystander, answered_as

    (replica,) = direct_fleet.replicas.values()
    endpoint = replica.direct_endpoint
    bystander = Bystander(zmq.Context.instance(), endpoint)
    bystander.calibrate()
    bystander.start()
    try:
        seen = BY_NAME[name].run(zmq.Context.instance(), endpoint)
        _wait(lambda: bool(bystander.predicts), "a bystander predict during the attack")
    finally:
        bystander.stop()
    if codes is None:  # the flood: refused to the flooder alone
        assert seen["replies"] == 2_000 and seen["codes"].get("overloaded", 0) > 0, seen
    else:
        assert answered_as(seen, codes, says), seen
    assert bystander.refused == [] and bystander.lost == [], (bystander.refused, bystander.lost)
    assert bystander.max_action_diff < 1e-4 and bystander.pings


SLOW_REPLICA = """
import sys, time
from server.config import ServerConfig
from server.policy import Policy
from server.replica import ReplicaServer
config = ServerConfig(batch_wait_ms=0.0, log_interval_s=3600)
policy = Policy.load("tiny", device="cpu")
direct = sys.argv[3] == "1"
replica = ReplicaServer(policy, config, "victim", sys.argv[2], "127.0.0.1", sys.argv[1], direct=direct)
def hold(batch):  # never answers a predict
    print("holding a predict", flush=True)
    time.sleep(600)
replica.service.batcher._infer = hold
replica.start()
print(replica.endpoint, replica.direct_endpoint, flush=True)
time.sleep(600)
"""


@pytest.mark.slow
@pytest.mark.parametrize("direct", [False, True], ids=["through-the-door", "direct"])
def test_a_request_in_flight_on_a_lost_replica_is_answered_by_the_next(policy, redis_url, direct):
    """A replica process killed (SIGKILL) while it holds a predict: the door sends the predict again
    (or, where the robot sent it to the replica directly, the robot sends it to the door as soon as
    the connection drops), the next replica reads the session back from Redis, and the robot gets
    its one reply."""
    from client.local_server import wait_for_line
    from server.front_door import FrontDoor, HashRing

    victim = subprocess.Popen([sys.executable, "-c", SLOW_REPLICA, redis_url, TOKEN, str(int(direct))],
                              stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": os.getcwd()})
    fleet = None
    try:
        lines: list[str] = []
        first = wait_for_line(victim, lambda line: line.startswith("tcp://"), time.monotonic() + 120,
                              Path(os.devnull), "the victim replica", on_line=lines.append)
        endpoint, direct_endpoint = first.split()
        fleet = Fleet.__new__(Fleet)
        fleet.policy, fleet.redis_url, fleet.replicas, fleet.direct = policy, redis_url, {}, direct
        fleet.add("r1")
        info = {"replica": {"direct": direct_endpoint}} if direct else {}
        entries = {"victim": {"endpoint": endpoint, "pid": victim.pid, "info": info}}
        fleet_lister = fleet.lister

        def lister() -> dict:
            return {**fleet_lister(), **(entries if victim.poll() is None else {})}

        fleet.door = FrontDoor(CONFIG, TOKEN, 2, lister)
        fleet.door.wait_for_replicas(60.0)
        fleet._door_thread = threading.Thread(target=fleet.door.serve, daemon=True)
        fleet._door_thread.start()
        ring = HashRing(["r1", "victim"])
        name = next(f"held-{i}" for i in range(1000) if ring.owner(f"held-{i}") == "victim")
        robot = Robot(fleet.door.address, name)  # its timeout (60 s) is not what ends the wait below
        robot.client.reset(prompt="pick up the ball")  # stored in Redis by the victim
        result: list = []
        sender = threading.Thread(target=lambda: result.append(robot.predict(False)))
        sender.start()
        _wait(lambda: "holding a predict\n" in lines, "the predict to be held by the victim")
        assert robot.client.direct_address == (direct_endpoint if direct else None)
        victim.kill()
        sender.join(45)
        assert result, "the predict was not answered before the client's own timeout"
        assert result[0].extra["replica"] == "r1" and result[0].address == fleet.door.address
        assert result[0].implicit_reset is False  # the reset was read back from Redis
        assert result[0].attempts == (2 if direct else 1)
        assert fleet.door.links.placement.moves == 1
        assert fleet.door.links.retried == (0 if direct else 1)
        assert robot.client.direct_fallbacks == int(direct)
    finally:
        victim.kill()
        victim.wait(30)
        if fleet is not None:
            fleet.stop()


def test_only_the_fleets_doors_are_served(policy):
    from server.replica import ReplicaServer
    from server.wire import RelayHeader

    replica = ReplicaServer(policy, CONFIG, "lone", TOKEN, "127.0.0.1")
    replica.start()
    ctx = zmq.Context.instance()
    try:
        for token in ("wrong", TOKEN):
            sock = ctx.socket(zmq.DEALER)
            sock.setsockopt(zmq.LINGER, 0)
            sock.connect(replica.endpoint)
            header = RelayHeader(ref=7, peer=b"client", owner=b"client", session="s", token=token)
            sock.send_multipart([b"", header.pack(), packb({"cmd": "ping", "id": 1})])
            answered = sock.poll(3000 if token == "wrong" else 60_000)
            sock.close()
            assert bool(answered) == (token == TOKEN)
        assert replica.server.transport.relay_refused == 1
        # Headers that are not relay headers: dropped and counted, never a crash.
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(replica.endpoint)
        for bad in (b"\xc1", packb({"ref": "x"}), packb([1, 2]), b"x" * 5000):
            sock.send_multipart([b"", bad, packb({"cmd": "ping"})])
        sock.send_multipart([b""])
        _wait(lambda: replica.server.transport.relay_refused == 6, "the bad headers to be counted")
        sock.close()
    finally:
        replica.stop()


DOOR_IN_A_POD = """
import os, sys
sys.modules["ray"] = None  # `import ray` fails here: the door must not need it
assert os.getpid() == 1, "not in a PID namespace of its own"
assert not os.listdir("/tmp"), "the Ray session directory is visible"
from server.front_door import main
sys.exit(main(sys.argv[1:]))
"""


def _namespaces_work() -> bool:
    """Whether this machine lets us make PID and mount namespaces (root, and a kernel and container
    that allow them)."""
    if sys.platform != "linux" or shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "--pid", "--mount", "--fork", "--mount-proc", "true"],
                           capture_output=True, timeout=30)
    return probe.returncode == 0


def _own_database(redis_url: str, db: int) -> str:
    """The same Redis, another database: a registry no other test's replica is listed in."""
    return f"{redis_url.rsplit('/', 1)[0]}/{db}"


@pytest.mark.slow
@pytest.mark.skipif(not _namespaces_work(), reason="needs Linux PID and mount namespaces (unshare as root)")
def test_a_door_runs_without_ray_as_a_pod_would(policy, redis_url):
    """No raylet, no Ray session directory, no Ray import: the door finds the replicas in Redis."""
    from server.replica import ReplicaServer

    redis_url = _own_database(redis_url, 1)

    replicas = [ReplicaServer(policy, CONFIG, f"pod-{i}", TOKEN, "127.0.0.1", redis_url) for i in range(2)]
    for replica in replicas:
        replica.start()
    # The door's /tmp (where a Ray node keeps its session and sockets) is an empty tmpfs.
    door = subprocess.Popen(
        ["unshare", "--pid", "--mount", "--fork", "--mount-proc", "sh", "-c",
         'mount -t tmpfs tmpfs /tmp && exec "$@"', "sh", sys.executable, "-c", DOOR_IN_A_POD,
         "--redis", redis_url, "--replicas", "2", "--bind", "tcp://127.0.0.1:0", "--wait-s", "120"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "N0_FLEET_TOKEN": TOKEN, "PYTHONPATH": os.getcwd()})
    try:
        assert door.stdout is not None
        line = door.stdout.readline()
        assert line.startswith("n0-fleet front door listening on "), (line, door.stderr.read()
                                                                       if door.poll() is not None else "")
        address = line.split(" on ", 1)[1].strip()
        robot = Robot(address, "pod")
        robot.client.reset(prompt="pick up the ball")
        assert robot.predict(False).extra["replica"] in ("pod-0", "pod-1")
        info = N0Client(address).info()
        assert info["fleet"]["discovery"] == "redis" and info["fleet"]["replica_states"]["RUNNING"] == 2
    finally:
        with open(f"/proc/{door.pid}/task/{door.pid}/children") as f:  # the door: PID 1 in there
            children = [int(child) for child in f.read().split()]
        for child in children:
            os.kill(child, signal.SIGTERM)
        try:
            door.communicate(timeout=60)
        except subprocess.TimeoutExpired:  # it never got as far as its signal handler
            for child in children:
                os.kill(child, signal.SIGKILL)
            door.communicate(timeout=30)
        for replica in replicas:
            replica.stop()


@pytest.mark.slow
def test_a_fleet_without_ray_from_its_two_commands(redis_url, tmp_path):
    """`python -m server.replica` and `python -m server.front_door`, as two pods would run them: the
    door finds the replica in Redis, names its robots' endpoint, and the robot goes there; SIGTERM
    ends the replica cleanly and takes it out of the registry."""
    from client.local_server import wait_for_line
    from server.mirror import ReplicaRegistry

    redis_url = _own_database(redis_url, 2)
    env = {**os.environ, "N0_FLEET_TOKEN": TOKEN, "PYTHONPATH": os.getcwd()}
    log = tmp_path / "fleet.log"
    procs: list[subprocess.Popen] = []
    try:
        with open(log, "w") as err:
            replica = subprocess.Popen(
                [sys.executable, "-m", "server.replica", "--preset", "tiny", "--device", "cpu", "--redis",
                 redis_url, "--id", "cmd-0", "--direct", "--batch-wait-ms", "0", "--log-interval-s", "3600"],
                stdout=subprocess.PIPE, stderr=err, text=True, env=env)
            procs.append(replica)
            line = wait_for_line(replica, lambda text: text.startswith("n0-fleet replica cmd-0 serving on"),
                                 time.monotonic() + 180, log, "python -m server.replica")
            robots_endpoint = line.split()[-1]
            door = subprocess.Popen(
                [sys.executable, "-m", "server.front_door", "--redis", redis_url, "--replicas", "1",
                 "--bind", "tcp://127.0.0.1:0"], stdout=subprocess.PIPE, stderr=err, text=True, env=env)
            procs.append(door)
            line = wait_for_line(door, lambda text: "front door listening on" in text, time.monotonic() + 180,
                                 log, "python -m server.front_door")
        robot = Robot(line.split()[-1], "two-commands")
        assert robot.client.reset(prompt="pick up the ball")["direct"] == robots_endpoint
        result = robot.predict(False)
        assert result.address == robots_endpoint and result.extra["replica"] == "cmd-0"
        robot.client.close()
        assert "cmd-0" in ReplicaRegistry(redis_url).entries()
        replica.send_signal(signal.SIGTERM)
        assert replica.wait(60) == 0, log.read_text()
        assert "cmd-0" not in ReplicaRegistry(redis_url).entries()
    finally:
        for proc in procs:
            proc.kill()
            proc.wait(30)
