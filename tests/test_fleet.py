"""n0-fleet for real: a local Ray cluster with 2 CPU replicas of the bundled model, 2 front doors,
and a Redis server, all started here; replicas, a front door and Redis are killed mid-episode.

The tests run in file order and share one fleet: the last one stops Redis."""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time

import numpy as np
import pytest
import zmq

from client.local_server import call
from client.n0_client import N0Client
from tests.attacks import BY_NAME, Bystander, answered_as
from tests.fleet_harness import START_TIMEOUT_S, FleetProcess, RedisProcess

pytestmark = pytest.mark.slow


def test_requests_of_one_session_run_one_at_a_time_in_order():
    from server.service import SessionLocks

    locks = SessionLocks()
    events: list[str] = []
    started = threading.Barrier(2)

    def request(name: str, tag: str, wait: threading.Event | None = None) -> None:
        with locks.hold(name):
            events.append(f"{tag}+")
            if wait is not None:
                started.wait(30)
                wait.wait(30)
            events.append(f"{tag}-")

    release = threading.Event()
    first = threading.Thread(target=request, args=("a", "a1", release))
    first.start()
    started.wait(30)  # a1 holds session a
    second = threading.Thread(target=request, args=("a", "a2"))
    second.start()
    request("b", "b1")  # another session does not wait
    release.set()
    for t in (first, second):
        t.join(30)
    assert events.index("b1-") < events.index("a1-")
    a = [e for e in events if e.startswith("a")]
    assert a == ["a1+", "a1-", "a2+", "a2-"]  # one at a time
    assert len(locks) == 0  # nothing kept once nobody holds or waits


@pytest.fixture(scope="module")
def redis_server():
    pytest.importorskip("ray.serve", reason="the fleet needs the fleet extra: pip install -e '.[fleet]'")
    pytest.importorskip("redis", reason="the fleet needs the fleet extra: pip install -e '.[fleet]'")
    if shutil.which("redis-server") is None:
        pytest.fail("redis-server is not installed (Debian: apt-get install redis-server; .ci/run does)")
    server = RedisProcess()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def fleet(redis_server):
    f = FleetProcess("--replicas", "2", "--front-doors", "2", "--bind", "tcp://127.0.0.1:0", "--redis",
              redis_server.url, "--cpus-per-replica", "0.5", "--batch-wait-ms", "30",
              "--log-interval-s", "3600", "--direct")
    yield f
    f.stop()


class Robot:
    """One session's episode: fixed camera frames, tactile frames at rest or in contact, fixed noise."""

    def __init__(self, addresses: list[str] | str, session: str, **kwargs) -> None:
        """Through the doors unless `direct=True` (the fleet offers its replicas' endpoints: --direct)."""
        kwargs.setdefault("direct", False)
        self.client = N0Client(addresses, session=session, timeout_s=kwargs.pop("timeout_s", 60.0), **kwargs)
        self.spec = self.client.describe()
        rng = np.random.default_rng(abs(hash(session)) % 2**32)
        self.images = {cam: rng.integers(0, 255, (96, 96, 3), dtype=np.uint8) for cam in self.spec.cameras}
        self.noise = rng.standard_normal((self.spec.action_horizon, self.spec.action_dim)).astype(np.float32)
        self.state = np.zeros(self.spec.state_dim, np.float32)

    def tactile(self, contact: bool) -> dict[str, np.ndarray]:
        frame = np.full((64, 64, 3), 90, np.uint8)
        if contact:
            frame[16:48, 16:48] = 220
        return {view: frame for view in self.spec.tactile_views}

    def predict(self, contact: bool):
        return self.client.predict(self.images, self.tactile(contact), self.state, noise=self.noise)

    def info(self) -> dict:
        """`info` from the replica holding the session (an `info` naming a session goes there)."""
        return call(self.client.address, {"cmd": "info", "session": self.client.session}, 60.0)

    def replica(self) -> dict:
        return self.info()["replica"]


def _wait_for_replicas(address: str, running: int = 2, timeout_s: float = START_TIMEOUT_S) -> None:
    client = N0Client(address, timeout_s=60.0)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if client.info()["fleet"]["replica_states"].get("RUNNING", 0) >= running:
            return
        time.sleep(1.0)
    raise AssertionError(f"fewer than {running} replicas running after {timeout_s} s")


def test_every_request_of_a_session_reaches_one_replica_from_any_door(fleet):
    info = N0Client(fleet.addresses[0]).info()
    assert info["fleet"]["replicas"] == 2 and "sticky" in info["fleet"]["placement"]
    assert info["replica"]["device"] == "cpu" and info["session_store"]["available"] is True
    assert [r["device"] for r in info["fleet"]["replicas_seen"]] == ["cpu", "cpu"]
    for address in fleet.addresses:  # a loaded machine may bring a replica up after the doors
        _wait_for_replicas(address)
    homes = {}
    for i in range(40):  # until both replicas own one: 8 sessions all hash to one ~1 time in 128
        if i >= 8 and len(set(homes.values())) == 2:
            break
        name = f"affinity-{i}"
        seen = set()
        for address in fleet.addresses:  # the same session through each door
            robot = Robot(address, name)
            robot.client.reset(prompt="pick up the ball")
            for contact in (False, True):
                result = robot.predict(contact)
                assert result.implicit_reset is False
                seen.add(result.extra["replica"])
        assert len(seen) == 1, f"{name} was served by {seen}"
        homes[name] = seen.pop()
    assert len(set(homes.values())) == 2, f"{len(homes)} sessions all on one replica: {homes}"
    for address in fleet.addresses:  # both doors placed every session alike, and moved none
        fleet_info = N0Client(address).info()["fleet"]
        assert fleet_info["session_moves"] == 0 and fleet_info["replica_states"]["RUNNING"] == 2


def test_sessions_on_one_replica_share_a_forward_pass(fleet):
    robots = [Robot(fleet.addresses[i % 2], f"batch-{i}") for i in range(8)]
    for robot in robots:
        robot.client.reset(prompt="pick up the ball")
        robot.predict(False)
    batches: list[int] = []
    errors: list[BaseException] = []

    def run(robot: Robot) -> None:
        try:
            for _ in range(3):
                batches.append(robot.predict(True).extra.get("batch", 0) or 0)
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(r,)) for r in robots]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    assert max(batches) > 1, f"no two sessions shared a batch: {batches}"


@pytest.fixture(scope="module")
def bystander(fleet):
    b = Bystander(zmq.Context.instance(), fleet.addresses[0])
    b.calibrate()
    return b


@pytest.mark.parametrize(("name", "codes", "says"), [
    ("heavy-images", {"ok": 3}, None),
    ("nil-lists", {"bad_request": 2}, "unexpected field 'junk'"),
    # refused by whichever bound it meets first: the item count, or the decoding CPU budget
    ("nested-list-image", {"bad_request": 1}, ("items in its maps and lists", "of CPU to decode")),
    ("million-frames", {"too_large": 1}, "more than 256 array frames"),
    ("implicit-session", {"bad_request": 1}, "are the server's own"),
])
def test_a_front_door_keeps_the_transports_bounds(fleet, bystander, name, codes, says):
    """The attacks of tests/test_hostile.py through a front door, a bystander session beside each."""
    bystander.start()
    try:
        seen = BY_NAME[name].run(zmq.Context.instance(), fleet.addresses[0])
        deadline = time.monotonic() + 60  # a short attack may end before the bystander's first reply
        while not bystander.predicts and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        bystander.stop()
    assert answered_as(seen, codes, says), seen
    assert bystander.refused == [] and bystander.lost == [], (bystander.refused, bystander.lost)
    assert bystander.predicts
    assert bystander.max_action_diff < 1e-4, bystander.max_action_diff
    # The door's loop only reads and routes: decoding runs on its readers, inference elsewhere.
    assert bystander.pings, "no ping was answered during the attack"  # latency: bench_fleet, fuzz_server


def test_every_bad_value_through_a_door_gets_one_bad_request_naming_its_field(fleet):
    """The invariant of tests/invariant.py through a front door (the bundled model: world_delta)."""
    from tests.invariant import check_invariant

    info = call(fleet.addresses[1], {"cmd": "info"})
    assert info["action_convention"] == "world_delta"
    seen = check_invariant(fleet.addresses[1], tuple(info["tactile_views"]), pose_convention=True)
    assert len(seen) > 50


def test_a_flood_of_predicts_through_a_door_is_refused_to_the_flooder_alone(fleet, bystander):
    bystander.start()
    try:
        seen = BY_NAME["predict-flood"].run(zmq.Context.instance(), fleet.addresses[0])
    finally:
        bystander.stop()
    assert seen["replies"] == 2_000
    assert seen["codes"].get("overloaded", 0) > 0 and seen["codes"].get("ok", 0) > 0
    assert bystander.refused == [] and bystander.lost == [] and bystander.predicts
    assert BY_NAME["pipelined-order"].run(zmq.Context.instance(), fleet.addresses[0]) == \
        {"rounds": 5, "in_order": 5}


def test_a_replica_killed_mid_episode_loses_no_baseline(fleet, redis_server):
    import redis

    robot = Robot(fleet.addresses, "kill-replica")
    bystander = Robot(fleet.addresses, "kill-bystander")
    for r in (robot, bystander):
        r.client.reset(prompt="pick up the ball")
        assert r.predict(False).baseline_captured  # the baseline, captured at rest
    before = robot.predict(True)  # in contact: the difference against that baseline
    home = robot.replica()
    assert home["id"] == before.extra["replica"]
    # A robot that sends its session's requests to the same replica directly (--direct).
    straight = next(r for r in (Robot(fleet.addresses, f"kill-direct-{i}", direct=True) for i in range(40))
                    if r.client.reset(prompt="pick up the ball") and r.replica()["id"] == home["id"])
    assert straight.predict(False).address == home["direct"]
    straight_before = straight.predict(True)
    assert straight_before.address == home["direct"]
    # Its step reaches Redis in the background, within 50 ms: the kill comes after it.
    store = redis.Redis.from_url(redis_server.url)
    deadline = time.monotonic() + 60
    while int(store.hget(f"n0:session:{straight.client.session}", "step") or -1) <= straight_before.step:
        assert time.monotonic() < deadline, "the direct session's step never reached Redis"
        time.sleep(0.02)
    store.close()
    os.kill(home["pid"], signal.SIGKILL)
    after = robot.predict(True)
    assert after.extra["replica"] != home["id"]
    assert after.implicit_reset is False and after.baseline_captured == () and after.session_reset is False
    assert after.step == before.step + 1
    assert after.attempts == 1 and not after.reconnected  # one request, one reply
    # The same observation against the same baseline with the same noise: the same chunk.
    np.testing.assert_allclose(after.actions, before.actions, atol=1e-5)
    still = bystander.predict(True)
    assert still.implicit_reset is False and still.baseline_captured == ()
    # The direct robot: back through a door (at once: its connection dropped) to the new replica.
    moved = straight.predict(True)
    assert moved.address in fleet.addresses and moved.extra["replica"] != home["id"]
    assert moved.implicit_reset is False and moved.baseline_captured == () and moved.session_reset is False
    assert moved.step == straight_before.step + 1
    np.testing.assert_allclose(moved.actions, straight_before.actions, atol=1e-5)
    assert straight.predict(True).address == straight.replica()["direct"]  # and straight there again
    # The replica's own log lines reach the fleet's log; the door counted the move.
    deadline = time.monotonic() + 60
    while "taken over from Redis" not in fleet.log():
        assert time.monotonic() < deadline, "the replica's takeover was not logged"
        time.sleep(0.2)
    moves = sum(N0Client(a).info()["fleet"]["session_moves"] for a in fleet.addresses)
    assert moves >= 1
    _wait_for_replicas(fleet.addresses[0])


def test_a_killed_front_door_sends_its_robots_to_another(fleet):
    pid, address = fleet.doors[0]
    robot = Robot([address, fleet.addresses[1]], "kill-door", timeout_s=3.0, retries=3)
    robot.client.reset(prompt="pick up the ball")
    robot.predict(False)
    before = robot.predict(True)
    os.kill(pid, signal.SIGKILL)
    after = robot.predict(True)
    assert after.reconnected and robot.client.address == fleet.addresses[1]
    assert after.implicit_reset is False and after.baseline_captured == ()
    np.testing.assert_allclose(after.actions, before.actions, atol=1e-5)
    deadline = time.monotonic() + 120
    while not any("restarted on" in line for line in fleet.lines):  # the launcher brings the door back
        assert time.monotonic() < deadline, "the killed front door was not restarted"
        time.sleep(0.5)
    assert N0Client(address).ping()["status"] == "ok"


def test_without_redis_the_fleet_serves_on_with_implicit_resets(fleet, redis_server):
    _wait_for_replicas(fleet.addresses[0])
    robot = Robot(fleet.addresses, "no-redis")
    robot.client.reset(prompt="pick up the ball")
    robot.predict(False)
    redis_server.stop()
    result = robot.predict(True)  # served: the replica still holds the session
    assert result.implicit_reset is False and result.baseline_captured == ()
    info = robot.info()
    assert info["session_store"]["available"] is False
    home = info["replica"]
    os.kill(home["pid"], signal.SIGKILL)
    moved = robot.client.predict(robot.images, robot.tactile(True), robot.state, noise=robot.noise)
    assert moved.extra["replica"] != home["id"]
    # Nobody holds the baseline any more: the server says so, and the client restores the episode.
    assert moved.session_reset or moved.implicit_reset
    assert "Redis at" in fleet.log() and "implicit_reset" in fleet.log()
