"""Faults around a real `n0-serve`: vanishing and slow clients, the session bound, TTL expiry,
and concurrent sessions that must not leak into one another.

The server killed and restarted mid-episode is covered from the client's side in
tests/test_client.py (reconnect, reset, baseline re-captured).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zmq

from client.codec import packb, unpackb
from tests.conftest import call, start_server

pytestmark = pytest.mark.slow  # real server processes or long episodes: not in the quick subset

H, D = 50, 32


def _frame(seed: int, size: int = 32) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (size, size, 3), dtype=np.uint8)


def _predict(session: str, tactile_seed: int, noise_seed: int) -> dict:
    return {
        "cmd": "predict", "session": session, "prompt": "wipe the table",
        "images": {"base_0_rgb": _frame(100)},
        "tactile": {"left_wrist_left": _frame(tactile_seed)},
        "state": np.linspace(-0.5, 0.5, 10).astype(np.float32),
        "noise": np.random.default_rng(noise_seed).standard_normal((H, D)).astype(np.float32),
    }


def _socket(address: str) -> zmq.Socket:
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(address)
    return sock


@pytest.fixture(scope="module")
def server():
    with start_server("--preset", "tiny", "--max-sessions", "6", "--session-ttl-s", "3",
                      "--max-batch", "8", "--batch-wait-ms", "5") as proc:
        yield proc


def test_client_vanishing_mid_request_does_not_disturb_others(server):
    assert call(server.address, {"cmd": "reset", "session": "steady"})["status"] == "ok"
    call(server.address, _predict("steady", 1, 0))
    before = call(server.address, _predict("steady", 2, 0))["actions"]
    for k in range(5):  # send a predict and disappear before the reply
        gone = _socket(server.address)
        gone.send(packb(_predict(f"gone-{k}", 3, 0)))
        gone.close()
    after = call(server.address, _predict("steady", 2, 0))
    np.testing.assert_allclose(after["actions"], before, atol=1e-5)  # may share a batch: fp order
    assert server.alive()
    for k in range(5):
        call(server.address, {"cmd": "close", "session": f"gone-{k}"})
    call(server.address, {"cmd": "close", "session": "steady"})


def test_slow_client_that_never_reads_does_not_block_the_server(server):
    slow = _socket(server.address)
    slow.setsockopt(zmq.RCVHWM, 10)
    for k in range(3000):  # replies pile up unread on this peer
        slow.send(packb({"cmd": "ping", "id": k}))
    started = time.monotonic()
    for _ in range(20):
        assert call(server.address, {"cmd": "ping"}, timeout_s=10)["status"] == "ok"
    assert time.monotonic() - started < 10
    assert call(server.address, {"cmd": "info"})["status"] == "ok"
    slow.close()


def test_session_bound_and_one_more(server):
    names = [f"bound-{k}" for k in range(6)]
    for k, name in enumerate(names):
        assert call(server.address, {"cmd": "reset", "session": name})["status"] == "ok"
        call(server.address, _predict(name, 10 + k, 0))  # captures this session's baseline
    expected = {name: call(server.address, _predict(name, 99, 0))["actions"] for name in names}
    refused = call(server.address, {"cmd": "reset", "session": "one-too-many"})
    assert refused["status"] == "error" and refused["code"] == "overloaded"
    assert "6" in refused["message"]
    refused = call(server.address, _predict("one-too-many", 1, 0))
    assert refused["code"] == "overloaded"
    for name in names:  # the others keep their baselines and answer as before
        again = call(server.address, _predict(name, 99, 0))
        assert again["implicit_reset"] is False
        np.testing.assert_allclose(again["actions"], expected[name], atol=1e-5)
    for name in names:
        assert call(server.address, {"cmd": "close", "session": name})["status"] == "ok"
    assert call(server.address, {"cmd": "reset", "session": "one-too-many"})["status"] == "ok"
    call(server.address, {"cmd": "close", "session": "one-too-many"})


def test_idle_session_expires_after_ttl(server):
    assert call(server.address, {"cmd": "reset", "session": "sleepy"})["status"] == "ok"
    first = call(server.address, _predict("sleepy", 5, 0))
    assert first["implicit_reset"] is False and first["baseline_captured"] == ["left_wrist_left"]
    time.sleep(4.0)  # --session-ttl-s 3
    later = call(server.address, _predict("sleepy", 6, 0))
    assert later["implicit_reset"] is True  # the session was forgotten
    assert later["baseline_captured"] == ["left_wrist_left"]  # and this frame is the new baseline
    call(server.address, {"cmd": "close", "session": "sleepy"})


def test_concurrent_sessions_do_not_leak(server):
    """Six sessions reset and predict at once (batched together); each one's actions must equal
    what the same inputs give that session alone, afterwards."""
    sessions = [f"concurrent-{k}" for k in range(6)]
    results: dict[str, list[np.ndarray]] = {}
    errors: list[str] = []

    def run(k: int, name: str) -> None:
        sock = _socket(server.address)
        try:
            out = []
            for episode in range(2):
                sock.send(packb({"cmd": "reset", "session": name}))
                assert sock.poll(60_000)
                assert unpackb(sock.recv())["status"] == "ok"
                for step in range(3):
                    sock.send(packb(_predict(name, 1000 * k + 10 * episode + step, k)))
                    assert sock.poll(60_000)
                    reply = unpackb(sock.recv())
                    if reply["status"] != "ok":
                        errors.append(str(reply))
                        return
                    out.append(reply["actions"])
            results[name] = out
        finally:
            sock.close()

    threads = [threading.Thread(target=run, args=(k, n)) for k, n in enumerate(sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    assert sorted(results) == sessions

    for k, name in enumerate(sessions):  # the same inputs, one session at a time
        call(server.address, {"cmd": "close", "session": name})  # room under --max-sessions
        solo = f"solo-{k}"
        expected = []
        for episode in range(2):
            call(server.address, {"cmd": "reset", "session": solo})
            for step in range(3):
                reply = call(server.address, _predict(solo, 1000 * k + 10 * episode + step, k))
                expected.append(reply["actions"])
        call(server.address, {"cmd": "close", "session": solo})
        for got, want in zip(results[name], expected, strict=True):
            np.testing.assert_allclose(got, want, atol=1e-5)
