"""`N0Client` over real ZeroMQ sockets on 127.0.0.1.

The first group runs against hand-driven ROUTER sockets in this process, to produce situations a
healthy server never creates on purpose (silence, stale replies, malformed replies). The second
group runs against a real `n0-serve --preset tiny` subprocess, including a kill and restart of
the server in the middle of an episode.
"""

from __future__ import annotations

import dataclasses
import gc
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zmq

from client import codec
from client.n0_client import MalformedReply, N0Client, ServerError, Timeout
from client.platforms import get_platform
from client.robot_client import PlatformClient
from client.safety import SafetyViolation
from client.sim import SimRobot
from tests.conftest import start_server

H = 50


class Router:
    """A bound ROUTER socket answered by a function, served from a thread for a bounded time."""

    def __init__(self, respond, lifetime_s: float = 10.0) -> None:
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.ROUTER)
        self.socket.setsockopt(zmq.LINGER, 0)
        port = self.socket.bind_to_random_port("tcp://127.0.0.1")
        self.address = f"tcp://127.0.0.1:{port}"
        self.requests: list[tuple[list[bytes], dict]] = []
        self._respond = respond
        self._stop = threading.Event()
        self._deadline = time.monotonic() + lifetime_s
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set() and time.monotonic() < self._deadline:
            if not self.socket.poll(20):
                continue
            frames = self.socket.recv_multipart()
            identity, rest = frames[0], frames[1:]
            envelope = [b""] if rest[0] == b"" else []
            request = codec.unpackb(rest[-1])
            self.requests.append((rest, request))
            for body in self._respond(request, len(self.requests)):
                self.socket.send_multipart([identity, *envelope, body])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.socket.close(linger=0)
        self.context.term()


def _ok(request, **fields):
    return codec.packb({"status": "ok", "id": request["id"], **fields})


def test_timeout_against_a_bound_but_silent_socket():
    silent = Router(lambda request, n: [])
    try:
        # connect_timeout_s=None: the retry mechanics alone (first contact: tests/test_cli.py)
        client = N0Client(silent.address, timeout_s=0.2, retries=2, connect_timeout_s=None)
        started = time.monotonic()
        with pytest.raises(Timeout, match=r"ping: no reply from tcp://127\.0\.0\.1:\d+ after 3 attempt"):
            client.ping()
        elapsed = time.monotonic() - started
        assert 0.55 < elapsed < 3.0, elapsed  # three bounded attempts, not a hang
        # Every retry was sent again on a fresh socket (a new routing identity), same request id.
        time.sleep(0.05)
        assert len(silent.requests) == 3
        assert len({r[1]["id"] for r in silent.requests}) == 1
        assert client.reconnects == 2
        client.close()  # one bounded attempt to drop the session, then done
    finally:
        silent.close()


def test_stale_and_mismatched_replies_are_discarded():
    def respond(request, n):
        # A stale answer to an older request and one with a foreign id arrive first.
        return [codec.packb({"status": "ok", "id": request["id"] - 1, "time": -1.0}),
                codec.packb({"status": "ok", "id": "someone-else", "time": -2.0}),
                _ok(request, time=123.0)]

    router = Router(respond)
    try:
        with N0Client(router.address, timeout_s=2.0, retries=0, connect_timeout_s=None) as client:
            assert client.ping()["time"] == 123.0
            assert client.discarded_replies == 2
    finally:
        router.close()


@pytest.mark.parametrize("envelope", ["delimited", "bare"])
def test_both_envelopes_are_sent_as_asked(envelope):
    router = Router(lambda request, n: [_ok(request, time=1.0)])
    try:
        with N0Client(router.address, timeout_s=2.0, retries=0, envelope=envelope) as client:
            client.ping()
        frames, request = router.requests[0]
        assert request["cmd"] == "ping"
        expected = 2 if envelope == "delimited" else 1
        assert len(frames) == expected and (frames[0] == b"") == (envelope == "delimited")
    finally:
        router.close()


def test_error_reply_becomes_server_error_with_code_and_field():
    def respond(request, n):
        return [codec.packb({"status": "error", "id": request["id"], "code": "bad_request",
                             "message": "tactile view 'x': expected HxWx3 uint8", "field": "tactile.x"})]

    router = Router(respond)
    try:
        with N0Client(router.address, timeout_s=2.0, retries=0) as client, pytest.raises(ServerError) as info:
            client.reset()
        assert (info.value.code, info.value.field, info.value.cmd) == ("bad_request", "tactile.x", "reset")
        assert "expected HxWx3 uint8" in str(info.value)
    finally:
        router.close()


def test_malformed_replies_raise_protocol_error_naming_the_field():
    def respond(request, n):
        if request["cmd"] == "ping":
            return [b"\xc1 not msgpack"]
        return [_ok(request, actions=np.zeros((H, 7), np.float32), step=0, baseline_captured=[],
                    implicit_reset=True, timing={})]

    router = Router(respond)
    try:
        with N0Client(router.address, timeout_s=2.0, retries=0, connect_timeout_s=None) as client:
            with pytest.raises(MalformedReply, match="not a valid message"):
                client.ping()
            image = np.zeros((8, 8, 3), np.uint8)
            with pytest.raises(MalformedReply, match=r"field 'actions'.*expected an \(H, 32\) array"):
                client.predict({"base_0_rgb": image}, {}, np.zeros(20, np.float32))
    finally:
        router.close()


def test_bad_requests_are_refused_before_sending():
    router = Router(lambda request, n: [_ok(request)])
    try:
        with N0Client(router.address, timeout_s=1.0, retries=0) as client:
            good = {"base_0_rgb": np.zeros((8, 8, 3), np.uint8)}
            with pytest.raises(ValueError, match=r"images\.base_0_rgb: expected HxWx3 uint8, got \(8, 8\)"):
                client.predict({"base_0_rgb": np.zeros((8, 8))}, {}, np.zeros(20))
            with pytest.raises(ValueError, match=r"tactile\.left_wrist_left: expected HxWx3 uint8"):
                client.predict(good, {"left_wrist_left": np.zeros((8, 8, 3), np.float32)}, np.zeros(20))
            with pytest.raises(ValueError, match="state: expected a 1-d vector of at most 32"):
                client.predict(good, {}, np.zeros(33))
            with pytest.raises(ValueError, match="state: expected finite"):
                client.predict(good, {}, np.full(20, np.nan))
            with pytest.raises(ValueError, match=r"noise: expected \(H, 32\) float32"):
                client.predict(good, {}, np.zeros(20), noise=np.zeros((H, 32)))
        assert router.requests == []
        with pytest.raises(ValueError, match="address"):
            N0Client("127.0.0.1:5556")
        with pytest.raises(ValueError, match="timeout_s"):
            N0Client(router.address, timeout_s=0)
    finally:
        router.close()


def test_client_module_does_not_import_torch():
    code = "import sys, client.n0_client; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_a_client_dropped_unclosed_in_a_reference_cycle_is_collected_without_hanging():
    """A control loop that forgets `close()` (an exception's traceback keeps the client in a cycle):
    the garbage collector must not block on a ZeroMQ context of the client's own. Run in a child
    with a deadline, since the failure is a hang."""
    code = (
        "import gc\n"
        "from client.n0_client import N0Client\n"
        "class Loop:\n"
        "    def __init__(self):\n"
        "        self.client = N0Client('tcp://127.0.0.1:9', timeout_s=0.2, retries=0)\n"
        "        self.client._socket = self.client._open_socket()\n"
        "        self.me = self\n"
        "Loop()\n"
        "gc.collect()\n"
        "print('collected')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "collected" in done.stdout, done.stderr


# ---------------------------------------------------------------------------------------------
# Against a real `n0-serve --preset tiny`

CAMERA = np.full((224, 224, 3), 90, np.uint8)
TACTILE = {"left_wrist_left": np.full((240, 320, 3), 120, np.uint8),
           "left_wrist_right": np.full((240, 320, 3), 130, np.uint8)}
STATE = np.zeros(32, np.float32)
STATE[3], STATE[7] = 1.0, 1.0  # identity rot6d in slot 0


@pytest.fixture(scope="module")
def server():
    proc = start_server("--preset", "tiny")
    yield proc
    proc.stop()


def test_info_ping_reset_predict(server):
    with N0Client(server.address, timeout_s=30.0, retries=1) as client:
        info = client.info()
        assert (info["protocol"], info["action_horizon"], info["action_dim"]) == (1, H, 32)
        assert "base_0_rgb" in info["cameras"] and info["action_convention"] in ("world_delta", "body")
        pong = client.ping()
        assert abs(pong["time"] - time.time()) < 60 and pong["roundtrip_ms"] > 0
        client.reset(prompt="pick up the cube", tactile_views=list(TACTILE))
        first = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
        assert first.actions.shape == (H, 32) and first.actions.dtype == np.float32
        assert np.all(np.isfinite(first.actions))
        assert first.step == 0 and sorted(first.baseline_captured) == sorted(TACTILE)
        assert not first.implicit_reset and not first.session_reset and not first.baseline_recaptured
        for key in ("decode_ms", "queue_ms", "preprocess_ms", "infer_ms", "total_ms", "roundtrip_ms",
                    "client_overhead_ms"):
            assert first.timing[key] >= 0, key
        assert first.timing["roundtrip_ms"] >= first.timing["total_ms"]
        second = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
        assert second.step == 1 and second.baseline_captured == ()
        # Same noise, same observation: the same chunk (the baseline is kept, not re-captured).
        noise = np.random.default_rng(0).standard_normal((H, 32)).astype(np.float32)
        a = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE, noise=noise)
        b = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE, noise=noise)
        np.testing.assert_array_equal(a.actions, b.actions)


def test_predict_without_reset_is_an_implicit_reset(server):
    with N0Client(server.address, timeout_s=30.0, retries=0) as client:
        result = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
        # Expected for a session this client never reset: reported, not treated as a loss.
        assert result.implicit_reset and not result.session_reset and not result.baseline_recaptured
        assert sorted(result.baseline_captured) == sorted(TACTILE)


def test_server_error_carries_code_message_and_field(server):
    with N0Client(server.address, timeout_s=30.0, retries=0) as client:
        with pytest.raises(ServerError) as info:
            client.predict({"wrist_cam": CAMERA}, {}, STATE)
        assert (info.value.code, info.value.field, info.value.cmd) == ("bad_request", "images.wrist_cam",
                                                                         "predict")
        assert "unknown camera 'wrist_cam'" in info.value.message
        client.reset()
        client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
        wrong = {"left_wrist_left": np.zeros((100, 100, 3), np.uint8)}
        with pytest.raises(ServerError) as info:
            client.predict({"base_0_rgb": CAMERA}, wrong, STATE)
        assert info.value.code == "bad_request" and info.value.field.startswith("tactile")
        # The session keeps serving after a refused request.
        assert client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE).step >= 1


def _loop_platform():
    """UR5e with the random-weight test knobs (see tests/test_control_loop.py)."""
    base = get_platform("ur5e")
    gripper = dataclasses.replace(base.arms[0].gripper, container_closed=-6.0, container_open=6.0)
    arm = dataclasses.replace(base.arms[0], gripper=gripper)
    # The outage below lasts longer than this, the requests after it take far less.
    return base.replace(arms=(arm,), action_scale=0.002, max_observation_age_s=2.0)


@pytest.mark.slow
def test_server_killed_and_restarted_mid_episode():
    first = start_server("--preset", "tiny")
    restarted = []
    platform = _loop_platform()
    views = sorted(platform.tactile_views)
    sim = SimRobot(platform)
    try:
        # Budget: (retries + 1) * timeout_s = 60 s covers a restart on a loaded machine.
        with N0Client(first.address, timeout_s=2.0, retries=29) as client:
            loop = PlatformClient(platform, client)
            loop.start_episode("insert the peg")
            for _ in range(H):
                sim.apply(loop.step(sim.observe()))
            assert sorted(loop.last_chunk.result.baseline_captured) == views

            first.kill()  # no goodbye: the session and its baselines are gone with the process

            def restart():
                time.sleep(1.0)  # with the start-up time, longer than one attempt (2 s)
                restarted.append(start_server("--preset", "tiny", "--bind", first.address))

            thread = threading.Thread(target=restart, daemon=True)
            thread.start()
            # The next tick needs a chunk. The request is sent while no server runs: attempts time
            # out, the client reconnects and resends until the new server answers; then it
            # re-issues the episode's reset and asks again. By then the observation the chunk was
            # computed from is seconds old, so the loop refuses that chunk and sends nothing.
            with pytest.raises(SafetyViolation) as stale:
                loop.step(sim.observe())
            thread.join(timeout=120)
            assert restarted, "the server did not come back"
            assert stale.value.kind == "stale_observation" and len(sim.applied) == H
            result = loop.last_result
            assert result.reconnected and client.reconnects >= 1
            assert result.session_reset and result.baseline_recaptured
            assert not result.implicit_reset  # the chunk comes from the restored session
            assert result.step == 0 and sorted(result.baseline_captured) == views
            assert loop.baseline_recaptures == 1

            # The loop goes on with a fresh observation; the chunk it executes carries the notice
            # that the baseline was re-captured, the one after it does not.
            for _ in range(2 * H):
                sim.apply(loop.step(sim.observe()))
            chunk1, chunk2 = sim.applied[H:2 * H], sim.applied[2 * H:]
            assert all(c.baseline_recaptured and c.chunk_index == 1 for c in chunk1)
            assert not any(c.baseline_recaptured for c in chunk2) and chunk2[-1].chunk_index == 2
            assert loop.last_chunk.result.step == 2 and not loop.last_chunk.result.session_reset
            assert client.session_resets == 1

            # Restarted while the client was idle: ZeroMQ reconnects by itself, the request goes
            # through at once, and the reply's implicit_reset gives the lost session away.
            restarted[0].kill()
            restarted.append(start_server("--preset", "tiny", "--bind", first.address))
            idle = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
            assert not idle.reconnected and idle.attempts == 3  # predict, reset, predict
            assert idle.session_reset and idle.baseline_recaptured and not idle.implicit_reset
            assert idle.step == 0 and sorted(idle.baseline_captured) == views
            assert client.session_resets == 2
    finally:
        first.kill()
        for proc in restarted:
            proc.stop()


def _episode_server(episodes: list[str], drop_first_predict: bool):
    """A fake server: resets answer the next id of `episodes`; predicts answer with the current one
    (or, after a reset, the one a lost copy would have made: see the tests)."""
    state = {"episode": None, "predicts": 0, "resets": 0}

    def respond(request, n):
        if request["cmd"] == "ping":
            return [_ok(request, time=1.0)]
        if request["cmd"] == "reset":
            state["episode"] = episodes[state["resets"]]
            state["resets"] += 1
            return [_ok(request, session=request.get("session"), episode=state["episode"])]
        state["predicts"] += 1
        if drop_first_predict and state["predicts"] == 1:
            return []  # lost: the client times out and sends it again on a new socket
        return [_ok(request, actions=np.zeros((H, 32), np.float32), step=state["predicts"] - 1,
                    baseline_captured=[], implicit_reset=False, episode=state["episode"],
                    timing={"total_ms": 1.0})]

    return respond, state


def test_a_resent_predict_confirmed_by_its_episode_id_needs_no_restore():
    respond, state = _episode_server(["e1"], drop_first_predict=True)
    router = Router(respond)
    try:
        with N0Client(router.address, session="arm", timeout_s=0.3, retries=2) as client:
            client.reset(prompt="insert the peg")
            result = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
            assert result.reconnected and not result.session_reset and state["resets"] == 1
            again = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
            assert not again.session_reset and state["resets"] == 1
    finally:
        router.close()


def test_a_changed_episode_id_means_the_session_was_reset_elsewhere_and_is_restored():
    respond, state = _episode_server(["e1", "e2"], drop_first_predict=False)
    router = Router(respond)
    try:
        with N0Client(router.address, session="arm", timeout_s=2.0, retries=0) as client:
            client.reset(prompt="insert the peg")
            state["episode"] = "by-a-lost-copy"  # e.g. a restarted server implicitly reset it
            result = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
            assert result.session_reset and state["resets"] == 2
            assert "episode" not in result.extra
    finally:
        router.close()


def test_a_list_of_addresses_fails_over_to_the_next_one():
    silent = Router(lambda request, n: [])
    live = Router(lambda request, n: [_ok(request, time=7.0)])
    try:
        client = N0Client([silent.address, live.address], timeout_s=0.3, retries=2, connect_timeout_s=0.5)
        assert client.ping()["time"] == 7.0 and client.address == live.address
        client.close()
        with pytest.raises(Timeout, match=r"nothing answers at tcp://\S+, tcp://\S+ within"):
            N0Client([silent.address, silent.address], timeout_s=0.3, connect_timeout_s=0.3).ping()
        with pytest.raises(ValueError, match="address"):
            N0Client([])
    finally:
        silent.close()
        live.close()


def test_a_lost_session_raises_when_the_loop_asks_to_decide_itself():
    """`on_session_lost="raise"`: a predict whose reply says the server lost the session mid-episode
    raises `SessionLost` with the server's reason, and re-captures nothing (no reset is sent)."""
    from client.n0_client import SessionLost

    sent = []

    def respond(request, n):
        sent.append(request["cmd"])
        if request["cmd"] == "ping":
            return [_ok(request, time=1.0)]
        if request["cmd"] == "reset":
            return [_ok(request, session=request.get("session"), episode="e1")]
        return [_ok(request, actions=np.zeros((H, 32), np.float32), step=0,
                    baseline_captured=["left_wrist_left"], implicit_reset=True,
                    implicit_reset_reason="the session store cannot be reached", episode="e2",
                    timing={"total_ms": 1.0})]

    router = Router(respond)
    try:
        with N0Client(router.address, session="arm", timeout_s=2.0, retries=0,
                      on_session_lost="raise") as client:
            client.reset(prompt="insert the peg")
            client._session_known = True  # as after a first predict of the episode
            with pytest.raises(SessionLost) as lost:
                client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
            assert "cannot be reached" in lost.value.reason and sent.count("reset") == 1
    finally:
        router.close()
    with pytest.raises(ValueError, match="on_session_lost"):
        N0Client("tcp://127.0.0.1:1", on_session_lost="ignore")


def _fleet_door(offer: str | None):
    """A fake front door: answers every request itself and names `offer` as the session's replica."""
    respond, state = _episode_server(["e1", "e2"], drop_first_predict=False)

    def door(request, n):
        replies = respond(request, n)
        if request["cmd"] in ("reset", "predict") and offer is not None:
            return [codec.packb({**codec.unpackb(body), "direct": offer}) for body in replies]
        return replies

    return door, state


def test_a_session_offered_its_replica_goes_there_and_back_to_the_door_when_the_connection_drops():
    replica_respond, replica_state = _episode_server(["e1"], drop_first_predict=False)
    replica_state["episode"] = "e1"  # the door's reset reached it
    replica = Router(replica_respond, lifetime_s=60)
    door_respond, door_state = _fleet_door(replica.address)
    door = Router(door_respond, lifetime_s=60)
    try:
        with N0Client(door.address, session="arm", timeout_s=30.0, retries=0) as client:
            assert client.reset(prompt="insert the peg")["direct"] == replica.address
            first = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
            assert first.address == replica.address == client.direct_address
            assert [r["cmd"] for _, r in replica.requests] == ["ping", "predict"]  # checked once, then used
            client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
            assert door_state["predicts"] == 0 and replica_state["predicts"] == 2
            replica.close()  # the replica's process is gone: its connection drops
            after = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
            # Answered by the door at once (well inside the 30 s timeout, which retries=0 would end in
            # Timeout), with the episode the client reset: no restore.
            assert after.address == door.address and not after.session_reset and door_state["resets"] == 1
            assert client.direct_fallbacks == 1 and door_state["predicts"] == 1
    finally:
        replica.close()
        door.close()


def test_an_offered_endpoint_that_does_not_answer_leaves_the_session_with_the_door():
    silent = Router(lambda request, n: [], lifetime_s=30)
    door_respond, door_state = _fleet_door(silent.address)
    door = Router(door_respond, lifetime_s=30)
    try:
        with N0Client(door.address, session="arm", timeout_s=5.0, connect_timeout_s=0.3) as client:
            client.reset(prompt="insert the peg")
            for _ in range(3):
                result = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
                assert result.address == door.address and not result.reconnected and result.attempts == 1
            # One ping, within connect_timeout_s; the endpoint is not tried again while the door names it.
            assert [r["cmd"] for _, r in silent.requests] == ["ping"] and client.direct_fallbacks == 1
            assert door_state["predicts"] == 3
        with N0Client(door.address, session="arm", direct=False) as doors_only:
            doors_only.reset(prompt="insert the peg")
            assert doors_only.predict({"base_0_rgb": CAMERA}, TACTILE, STATE).address == door.address
        assert [r["cmd"] for _, r in silent.requests] == ["ping"]
        with pytest.raises(ValueError, match="direct"):
            N0Client(door.address, direct="yes")
    finally:
        silent.close()
        door.close()


def test_a_replica_that_answers_not_ready_hands_the_request_to_the_door():
    def shutting_down(request, n):
        if request["cmd"] == "ping":
            return [_ok(request, time=1.0)]
        return [codec.packb({"status": "error", "id": request["id"], "code": "not_ready",
                             "message": "the server is shutting down"})]

    replica = Router(shutting_down, lifetime_s=30)
    door_respond, door_state = _fleet_door(replica.address)
    door = Router(door_respond, lifetime_s=30)
    try:
        with N0Client(door.address, session="arm", timeout_s=30.0, retries=0) as client:
            client.reset(prompt="insert the peg")
            result = client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
            # Not acted on by the replica: the door's answer needs no restore and is no reconnect.
            assert result.address == door.address and result.attempts == 2 and not result.reconnected
            assert not result.session_reset and door_state["resets"] == 1 and door_state["predicts"] == 1
            assert client.direct_fallbacks == 1 and client.direct_address is None
    finally:
        replica.close()
        door.close()


def test_a_client_dropped_unclosed_on_its_replica_route_leaves_the_shared_context_working():
    """A client going direct (a socket and its monitor), dropped unclosed in a reference cycle: the
    collection closes both with monitoring off, and the process's other sockets go on working."""
    replica_respond, replica_state = _episode_server(["e1"], drop_first_predict=False)
    replica_state["episode"] = "e1"
    replica = Router(replica_respond, lifetime_s=60)
    door_respond, _ = _fleet_door(replica.address)
    door = Router(door_respond, lifetime_s=60)
    try:
        class Loop:
            def __init__(self) -> None:
                self.client = N0Client(door.address, session="arm", timeout_s=30.0)
                self.client.reset(prompt="insert the peg")
                self.client.predict({"base_0_rgb": CAMERA}, TACTILE, STATE)
                self.me = self

        loop = Loop()
        sockets = (loop.client._direct_socket, loop.client._direct_monitor)
        assert loop.client.direct_address == replica.address and not any(s.closed for s in sockets)
        del loop
        gc.collect()
        assert all(s.closed for s in sockets)
        replica.close()  # its connection drops after the monitor is gone: nothing may block on it
        with N0Client(door.address, session="after", timeout_s=30.0, direct=False) as after:
            assert after.ping()["status"] == "ok"
    finally:
        replica.close()
        door.close()
