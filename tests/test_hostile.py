"""The attacks of docs/security.md against a real `n0-serve --preset tiny`, each with a bystander
session running beside it: the attacker is refused (or served) as documented, the bystander is
never refused, its actions stay those of an unattacked run, and its pings are answered while the
attacker's messages are decoded. No assertion here is about time (a loaded machine must pass them): the
figures, per attack, come from benchmarks/fuzz_server.py."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zmq

from client.codec import packb
from client.local_server import call, start_server
from tests.attacks import BY_NAME, Bystander, answered_as, dealer, receive

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server():
    proc = start_server("--preset", "tiny", "--log-interval-s", "3600", "--batch-wait-ms", "1")
    yield proc
    proc.stop()


@pytest.fixture(scope="module")
def bystander(server):
    b = Bystander(zmq.Context.instance(), server.address)
    b.calibrate()
    return b


def attack(name: str, server, bystander: Bystander) -> dict:
    bystander.start()
    try:
        seen = BY_NAME[name].run(zmq.Context.instance(), server.address)
        deadline = time.monotonic() + 60  # a short attack may end before the bystander's first replies
        while not (bystander.predicts and bystander.pings) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        bystander.stop()
    assert bystander.refused == [], f"{name}: the bystander was refused {bystander.refused}"
    assert bystander.lost == [], f"{name}: the bystander's requests went unanswered: {bystander.lost}"
    # Identical but for the rounding of the rows it was batched with (kernels differ by batch size).
    assert bystander.max_action_diff < 1e-4 and bystander.predicts, (name, bystander.max_action_diff)
    assert server.proc.poll() is None, f"{name}: the server died"
    return seen


def test_heavy_but_valid_images_do_not_hold_up_anyone(server, bystander):
    seen = attack("heavy-images", server, bystander)
    assert seen["codes"] == {"ok": 3}
    # Pings were answered while the attack's images were being decoded (the control lane); how
    # long they took is a benchmark's figure (benchmarks/fuzz_server.py), not a test's.
    assert bystander.pings, "no ping was answered during the attack"


@pytest.mark.parametrize(("name", "codes", "says"), [
    ("decoded-pixels", {"bad_request": 2}, "decode to 117440512 pixels, at most 33554432"),
    ("jpeg-scans", {"bad_request": 3}, "scans, at most 64"),
    ("png-idat", {"bad_request": 5}, "compressed bytes, more than"),
    ("nil-lists", {"bad_request": 2}, "unexpected field 'junk'"),
    # refused by whichever bound it meets first: the item count, or the decoding CPU budget
    ("nested-list-image", {"bad_request": 1}, ("items in its maps and lists", "of CPU to decode")),
    ("million-frames", {"too_large": 1}, "more than 256 array frames"),
    ("implicit-session", {"bad_request": 1}, "are the server's own"),
])
def test_costly_requests_are_refused_before_their_cost_is_paid(server, bystander, name, codes, says):
    seen = attack(name, server, bystander)
    assert answered_as(seen, codes, says), seen
    assert bystander.pings, "no ping was answered during the attack"


def test_a_flood_of_resets_is_refused_to_the_flooder_alone(server, bystander):
    seen = attack("reset-flood", server, bystander)
    assert seen["replies"] == 20_001 and seen["codes"].get("overloaded", 0) > 0
    assert "read" in " ".join(seen["messages"]) or seen["codes"].get("ok", 0) > 0


def test_a_flood_of_predicts_is_refused_to_the_flooder_alone(server, bystander):
    seen = attack("predict-flood", server, bystander)
    assert seen["replies"] == 2_000
    assert seen["codes"].get("overloaded", 0) > 0 and seen["codes"].get("ok", 0) > 0


def test_pipelined_replies_keep_arrival_order(server, bystander):
    assert attack("pipelined-order", server, bystander) == {"rounds": 5, "in_order": 5}


def test_exif_orientation_is_ignored(server, bystander):
    assert attack("exif", server, bystander)["codes"] == {"ok": 1}


def test_long_keys_cost_what_their_bytes_cost(server, bystander):
    """Paths are built only for an error: 1 MiB keys over 200,000 items decode in linear time and are
    refused naming the camera (shortened), not echoed."""
    seen = attack("long-keys", server, bystander)
    assert seen["codes"] == {"bad_request": 3}, seen
    assert all("unknown camera" in m and len(m) < 1000 for m in seen["messages"]), seen


def test_one_connection_cannot_fill_the_session_table(server, bystander):
    seen = attack("session-fill", server, bystander)
    assert seen["codes"] == {"ok": 16, "overloaded": 48}, seen
    assert "limit 16 a connection" in seen["messages"][-1] if len(seen["messages"]) > 16 else True
    # Another robot still gets a session.
    reply = call(server.address, {"cmd": "reset", "session": "new-robot"})
    assert reply["status"] == "ok", reply


def test_costly_connections_are_served_without_starving_a_bystander(server, bystander):
    """Fair readers: connections of costly predicts are served (or refused by their own bounds), the
    bystander is never refused and its actions do not change."""
    from tests.attacks import costly_connections

    bystander.start()
    try:  # 8 x 4 here (the benchmark's 16 x 16 takes minutes of inference on two cores)
        seen = costly_connections(zmq.Context.instance(), server.address, connections=8, pipelined=4)
        deadline = time.monotonic() + 60
        while not (bystander.predicts and bystander.pings) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        bystander.stop()
    assert bystander.refused == [] and bystander.lost == [] and bystander.max_action_diff < 1e-4
    assert seen["replies"] == 32 and set(seen["codes"]) <= {"ok", "overloaded"}, seen
    assert bystander.predicts and bystander.pings


def test_idle_and_trickling_connections_are_closed(tmp_path):
    """Past --max-connections the quietest connection is closed (new robots get in; the server does
    not spin on a full descriptor table), and a connection that trickles one huge frame is closed
    after --idle-timeout-s."""
    from tests.attacks import rss_mb

    proc = start_server("--preset", "tiny", "--max-connections", "16", "--idle-timeout-s", "3",
                        "--log-interval-s", "3600")
    try:
        ctx = zmq.Context.instance()
        robot = Bystander(ctx, proc.address)  # a robot in its loop: never the connection closed
        robot.calibrate()
        cpu_before = _cpu_s(proc.proc.pid)
        robot.start()
        try:
            robot.wait_in_loop()  # its connections have spoken before the flood begins
            held = BY_NAME["idle-connections"].run(ctx, proc.address)
            answered = len(robot.predicts)
            deadline = time.monotonic() + 120  # a loaded machine may be slow to answer the next one
            while len(robot.predicts) == answered and not robot.lost and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            robot.stop()
        assert held["opened"] == 64 and held["closed_by_server"] >= 64 - 16 + 2, held  # 2: the robot's
        assert robot.refused == [] and robot.lost == [] and len(robot.predicts) > answered
        assert robot.actions_changed == 0
        reply = call(proc.address, {"cmd": "ping"}, timeout_s=60)  # a new robot is served
        assert reply["status"] == "ok"
        info = call(proc.address, {"cmd": "info"}, timeout_s=60)
        assert info["max_connections"] == 16 and info["connections_refused"] >= 64 - 16, info
        # Not spinning on a full descriptor table: the robot's predicts cost CPU, an accept loop would
        # cost a whole core on top (the connections were held 3 s).
        assert _cpu_s(proc.proc.pid) - cpu_before < 3.0 + 0.5 * len(robot.predicts)
        trickle = BY_NAME["slowloris"].run(ctx, proc.address)
        assert trickle["closed_after_s"] is not None, trickle
        assert rss_mb(proc.proc.pid) < 2000
    finally:
        proc.kill()


def _cpu_s(pid: int) -> float:
    import os
    from pathlib import Path

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_overloaded_says_which_bound_and_order_holds_for_the_rest(server):
    """A connection past its own limit is told so; its accepted requests keep their order."""
    ctx = zmq.Context.instance()
    sock = dealer(ctx, server.address)
    rng = np.random.default_rng(5)
    try:
        messages = [{"cmd": "predict", "session": f"o{i % 4}", "id": i, "state": np.zeros(10, np.float32),
                     "images": {"base_0_rgb": rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)}}
                    for i in range(200)]
        for m in messages:
            sock.send(packb(m))
        replies = receive(sock, len(messages), timeout_s=300)
    finally:
        sock.close()
    accepted = [r["id"] for r in replies if r["status"] == "ok"]
    assert accepted == sorted(accepted) and len(accepted) >= 16
    refusals = [r for r in replies if r["status"] == "error"]
    assert refusals and all(r["code"] == "overloaded" for r in refusals)
    assert all("this connection" in r["message"] for r in refusals), {r["message"] for r in refusals}
