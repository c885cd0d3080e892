"""The attacks of docs/security.md against a real `n0-serve --preset tiny`, each with a bystander
session running beside it: the attacker is refused (or served) as documented, the bystander is
never refused, its actions stay those of an unattacked run, and its pings are not held up by the
attacker's decoding. (The figures, per attack, come from benchmarks/fuzz_server.py.)"""

from __future__ import annotations

import numpy as np
import pytest
import zmq

from client.codec import packb
from client.local_server import start_server
from tests.attacks import ATTACKS, Bystander, dealer, receive

pytestmark = pytest.mark.slow

BY_NAME = {a.name: a for a in ATTACKS}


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
    finally:
        bystander.stop()
    assert bystander.refused == [], f"{name}: the bystander was refused {bystander.refused}"
    # Identical but for the rounding of the rows it was batched with (kernels differ by batch size).
    assert bystander.max_action_diff < 1e-4 and bystander.predicts, (name, bystander.max_action_diff)
    assert server.proc.poll() is None, f"{name}: the server died"
    return seen


def test_heavy_but_valid_images_do_not_hold_up_anyone(server, bystander):
    seen = attack("heavy-images", server, bystander)
    assert seen["codes"] == {"ok": 3}
    # Each message takes about 0.5 s to decode: on the socket thread a ping would wait that long.
    assert max(bystander.pings) < 0.3, max(bystander.pings)


@pytest.mark.parametrize(("name", "codes", "says"), [
    ("decoded-pixels", {"bad_request": 2}, "decode to 117440512 pixels, at most 33554432"),
    ("jpeg-scans", {"bad_request": 3}, "scans, at most 64"),
    ("png-idat", {"bad_request": 5}, "compressed bytes, more than"),
    ("nil-lists", {"bad_request": 2}, "unexpected field 'junk'"),
    ("nested-list-image", {"bad_request": 1}, "items in its maps and lists"),
    ("million-frames", {"too_large": 1}, "more than 256 array frames"),
    ("implicit-session", {"bad_request": 1}, "are the server's own"),
])
def test_costly_requests_are_refused_before_their_cost_is_paid(server, bystander, name, codes, says):
    seen = attack(name, server, bystander)
    assert seen["codes"] == codes and says in seen["messages"][0], seen
    # A multipart message reaches the socket thread only whole, and its frames are read there at
    # about 1 us each (docs/security.md): a million of them hold it up for about a second.
    assert max(bystander.pings) < (5.0 if name == "million-frames" else 1.0), max(bystander.pings)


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
