"""`n0-serve` end to end: a real server process (--preset tiny) on loopback, real ZeroMQ sockets.

Also unit tests of the session store and the batcher's ordering, which need no model.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zmq

from client.codec import encode_image, packb, unpack_frames, unpackb
from client.n0_client import N0Client
from client.protocol import ProtocolError, encode_body, predict_request, reset_request
from client.security import apply_client_keys, generate_keypair, load_keys
from server.cli import build_parser
from server.sessions import SessionStore
from tests.conftest import call, start_server

H, D = 50, 32
VIEWS = ["left_wrist_left", "left_wrist_right"]
RNG = np.random.default_rng(1)
IMAGE = RNG.integers(0, 256, (224, 224, 3), dtype=np.uint8)
STATE = np.linspace(-0.5, 0.5, 10).astype(np.float32)
NOISE = RNG.standard_normal((H, D)).astype(np.float32)


def tactile_frame(seed: int, shape=(224, 224, 3)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


F0, F1, F2 = tactile_frame(10), tactile_frame(11), tactile_frame(12)
MAX_MB = 2


@pytest.fixture(scope="module")
def rerun_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("rerun")


@pytest.fixture(scope="module")
def server(rerun_dir):
    proc = start_server("--preset", "tiny", "--device", "cpu", "--max-batch", "8", "--batch-wait-ms", "40",
                        "--max-message-mb", str(MAX_MB), "--max-sessions", "24", "--log-interval-s", "2",
                        "--rerun", f"save:{rerun_dir}")
    yield proc
    proc.kill()


def predict(address_or_socket, session, tactile, noise=NOISE, **kwargs):
    reply = call(address_or_socket, predict_request(session, images={"base_0_rgb": IMAGE}, tactile=tactile,
                                                   state=STATE, noise=noise, **kwargs))
    assert reply["status"] == "ok", reply
    return reply


def reset(address, session, **kwargs):
    reply = call(address, reset_request(session, **kwargs))
    assert reply["status"] == "ok", reply
    return reply


# ---- model description, liveness ------------------------------------------------------------


def test_info_describes_the_served_model(server):
    info = call(server.address, {"cmd": "info", "id": "i1"})
    assert info["status"] == "ok" and info["id"] == "i1"
    assert (info["protocol"], info["model"], info["action_horizon"], info["action_dim"]) == (1, "tiny", H, D)
    assert info["cameras"] == ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
    assert info["tactile_views"] == ["left_wrist_left", "left_wrist_right", "right_wrist_left",
                                     "right_wrist_right"]
    assert (info["state_dim"], info["num_steps"], info["device"], info["dtype"]) == (32, 10, "cpu", "float32")
    assert info["max_batch"] == 8 and info["tactile"] is True and isinstance(info["robots"], list)


def test_ping_is_answered_while_inference_runs(server, dealer):
    busy = dealer(server.address)
    for i in range(4):  # 4 probes = 8 rows in one forward pass
        busy.send(packb(predict_request(f"busy{i}", images={"base_0_rgb": IMAGE},
                                        tactile={"left_wrist_left": F0}, state=STATE, probe=True)))
    time.sleep(0.1)  # the batch is formed and running
    started = time.perf_counter()
    pong = call(server.address, {"cmd": "ping", "id": 5}, timeout_s=10)
    ping_s = time.perf_counter() - started
    assert pong["status"] == "ok" and pong["id"] == 5 and abs(pong["time"] - time.time()) < 60
    assert busy.poll(0) == 0, "the predicts finished before the ping: nothing was shown"
    replies = []
    for _ in range(4):
        assert busy.poll(30_000), "predict reply missing"
        replies.append(unpackb(busy.recv()))
    predict_s = time.perf_counter() - started
    assert all(r["status"] == "ok" for r in replies)
    # Each probe takes two rows (how many predicts join one pass depends on how fast a loaded machine
    # reads them; test_batched_forward_equals_unbatched holds batching itself).
    assert all(r["batch"] >= 2 for r in replies)
    assert ping_s < predict_s


# ---- tactile baselines -----------------------------------------------------------------------


def test_first_predict_after_reset_is_zero_difference(server):
    reset(server.address, "base", tactile_views=VIEWS)
    first = predict(server.address, "base", {"left_wrist_left": F0, "left_wrist_right": F1})
    assert first["step"] == 0 and sorted(first["baseline_captured"]) == VIEWS and not first["implicit_reset"]
    again = predict(server.address, "base", {"left_wrist_left": F0, "left_wrist_right": F1})
    assert again["step"] == 1 and again["baseline_captured"] == []
    np.testing.assert_array_equal(first["actions"], again["actions"])  # both: tactile == baseline
    contact = predict(server.address, "base", {"left_wrist_left": F2, "left_wrist_right": F1})
    assert np.abs(contact["actions"] - first["actions"]).max() > 1e-4  # the difference reaches the chunk
    assert first["actions"].dtype == np.float32 and first["actions"].shape == (H, D)
    for key in ("decode_ms", "queue_ms", "preprocess_ms", "infer_ms", "total_ms"):
        assert first["timing"][key] >= 0
    assert first["timing"]["total_ms"] >= first["timing"]["infer_ms"]


def test_sessions_are_differenced_against_their_own_baselines(server):
    reset(server.address, "sa")
    reset(server.address, "sb")
    predict(server.address, "sa", {"left_wrist_left": F0})
    predict(server.address, "sb", {"left_wrist_left": F1})
    a = predict(server.address, "sa", {"left_wrist_left": F2})["actions"]
    b = predict(server.address, "sb", {"left_wrist_left": F2})["actions"]
    assert np.abs(a - b).max() > 1e-4  # same frame, different baselines
    a0 = predict(server.address, "sa", {"left_wrist_left": F0})["actions"]
    b0 = predict(server.address, "sb", {"left_wrist_left": F1})["actions"]
    np.testing.assert_array_equal(a0, b0)  # each at its own baseline: zero difference in both


def test_missing_session_view_is_zero_difference(server):
    reset(server.address, "miss")
    predict(server.address, "miss", {"left_wrist_left": F0, "left_wrist_right": F1})
    missing = predict(server.address, "miss", {"left_wrist_left": F2})
    sent = predict(server.address, "miss", {"left_wrist_left": F2, "left_wrist_right": F1})
    np.testing.assert_array_equal(missing["actions"], sent["actions"])
    # A view outside the session is masked out, which next to a contact is not its zero difference.
    reset(server.address, "one", tactile_views=["left_wrist_left"])
    predict(server.address, "one", {"left_wrist_left": F0})
    alone = predict(server.address, "one", {"left_wrist_left": F2})
    assert np.abs(alone["actions"] - missing["actions"]).max() > 1e-5


def test_view_first_seen_later_is_captured_then(server):
    reset(server.address, "late")
    predict(server.address, "late", {"left_wrist_left": F0})
    later = predict(server.address, "late", {"left_wrist_left": F0, "right_wrist_left": F2})
    assert later["baseline_captured"] == ["right_wrist_left"]
    named = reset(server.address, "named", tactile_views=["left_wrist_left"])
    assert named["session"] == "named"
    reply = call(server.address, predict_request("named", images={}, tactile={"right_wrist_left": F2},
                                                 state=STATE))
    assert reply["code"] == "bad_request" and reply["field"] == "tactile.right_wrist_left"


def test_implicit_reset_and_close(server):
    first = predict(server.address, "fresh", {"left_wrist_left": F0})
    assert first["implicit_reset"] and first["step"] == 0
    assert first["baseline_captured"] == ["left_wrist_left"]
    second = predict(server.address, "fresh", {"left_wrist_left": F0})
    assert not second["implicit_reset"] and second["step"] == 1
    closed = call(server.address, {"cmd": "close", "session": "fresh"})
    assert closed["status"] == "ok" and closed["closed"] is True
    after = predict(server.address, "fresh", {"left_wrist_left": F2})
    assert after["implicit_reset"] and after["step"] == 0
    assert after["baseline_captured"] == ["left_wrist_left"]
    call(server.address, {"cmd": "close", "session": "fresh"})


def test_probe_compares_with_touch_removed(server):
    reset(server.address, "probe")
    still = predict(server.address, "probe", {"left_wrist_left": F0}, probe=True)
    contact = predict(server.address, "probe", {"left_wrist_left": F2}, probe=True)
    plain = predict(server.address, "probe", {"left_wrist_left": F2})
    assert still["probe"]["latent_divergence"] == pytest.approx(0.0, abs=1e-6)
    assert contact["probe"]["latent_divergence"] > 1e-6
    assert len(contact["probe"]["action_divergence"]) == H
    assert np.max(contact["probe"]["action_divergence"]) > np.max(still["probe"]["action_divergence"])
    np.testing.assert_allclose(contact["actions"], plain["actions"], atol=1e-5)


# ---- batching --------------------------------------------------------------------------------


def test_batched_forward_equals_unbatched(server, dealer):
    sessions = [f"batch{i}" for i in range(3)]
    frames = [tactile_frame(20 + i) for i in range(3)]
    contact = [tactile_frame(30 + i) for i in range(3)]
    noises = [np.random.default_rng(40 + i).standard_normal((H, D)).astype(np.float32) for i in range(3)]

    def episode_start():
        for s, f in zip(sessions, frames, strict=True):
            reset(server.address, s)
            predict(server.address, s, {"left_wrist_left": f})

    episode_start()
    alone = [predict(server.address, s, {"left_wrist_left": c}, noise=n)
             for s, c, n in zip(sessions, contact, noises, strict=True)]
    assert all(r["batch"] == 1 for r in alone)

    episode_start()
    socks = [dealer(server.address) for _ in sessions]
    for sock, s, c, n in zip(socks, sessions, contact, noises, strict=True):
        sock.send(packb(predict_request(s, images={"base_0_rgb": IMAGE}, tactile={"left_wrist_left": c},
                                        state=STATE, noise=n)))
    together = []
    for sock in socks:
        assert sock.poll(30_000)
        together.append(unpackb(sock.recv()))
    assert max(r["batch"] for r in together) > 1
    for a, b in zip(alone, together, strict=True):
        np.testing.assert_allclose(a["actions"], b["actions"], rtol=1e-5, atol=1e-5)


def test_one_session_is_answered_in_order_and_never_batched_with_itself(server, dealer):
    sock = dealer(server.address)
    reset(server.address, "order")
    for i in range(3):
        sock.send(packb(predict_request("order", images={"base_0_rgb": IMAGE},
                                        tactile={"left_wrist_left": F0}, state=STATE, request_id=i)))
    sock.send(packb(reset_request("order", request_id=3)))  # queued behind the predicts
    sock.send(packb(predict_request("order", images={"base_0_rgb": IMAGE}, tactile={"left_wrist_left": F2},
                                    state=STATE, request_id=4)))
    replies = []
    for _ in range(5):
        assert sock.poll(30_000)
        replies.append(unpackb(sock.recv()))
    assert [r["id"] for r in replies] == [0, 1, 2, 3, 4]
    assert [r.get("step") for r in replies] == [0, 1, 2, None, 0]
    assert all(r["batch"] == 1 for r in replies if "batch" in r)
    assert replies[4]["baseline_captured"] == ["left_wrist_left"]  # the reset applied in order


def test_a_connections_replies_keep_arrival_order_across_sessions(server, dealer):
    """One DEALER pipelines a predict of one session, then a reset of another, a ping, an info and
    a request the server refuses: the replies come back in that order (the reset is not answered
    ahead of the queued predict), while another connection is answered at once."""
    sock = dealer(server.address)
    other = dealer(server.address)
    reset(server.address, "order-a")
    sock.send(packb(predict_request("order-a", images={"base_0_rgb": IMAGE}, state=STATE, request_id=0)))
    sock.send(packb(reset_request("order-b", request_id=1)))
    sock.send(packb({"cmd": "ping", "id": 2}))
    sock.send(packb({"cmd": "info", "id": 3}))
    sock.send(packb({"cmd": "predict", "id": 4, "session": "order-a", "state": "not a vector"}))
    other.send(packb({"cmd": "ping", "id": "other"}))
    assert other.poll(30_000) and unpackb(other.recv())["id"] == "other"
    replies = []
    for _ in range(5):
        assert sock.poll(30_000), "a pipelined request got no reply"
        replies.append(unpackb(sock.recv()))
    assert [r["id"] for r in replies] == [0, 1, 2, 3, 4]
    assert "actions" in replies[0] and replies[4]["status"] == "error" and replies[4]["field"] == "state"
    for name in ("order-a", "order-b"):
        call(server.address, {"cmd": "close", "session": name})


def test_a_message_of_many_empty_frames_is_refused_frame_by_frame(server, dealer):
    """200,000 empty frames after a header: counted as they are received (empty ones too) and
    dropped, one `too_large` reply, and the server answers the next request at once."""
    sock = dealer(server.address)
    header = packb({"cmd": "ping", "id": "many"})
    sock.send_multipart([b"", header, *([b""] * 200_000)])
    assert sock.poll(30_000)
    reply = unpackb(sock.recv_multipart()[-1])
    assert reply["status"] == "error" and reply["code"] == "too_large" and "array frames" in reply["message"]
    started = time.monotonic()
    assert call(server.address, {"cmd": "ping"})["status"] == "ok"
    assert time.monotonic() - started < 5.0


# ---- envelopes and the reference format --------------------------------------------------------


def test_dealer_with_and_without_delimiter(server, dealer):
    sock = dealer(server.address)
    sock.send_multipart([b"", packb({"cmd": "ping", "id": 1})])
    assert sock.poll(10_000)
    frames = sock.recv_multipart()
    assert frames[0] == b"" and unpackb(frames[1])["id"] == 1
    sock.send(packb({"cmd": "ping", "id": 2}))
    assert sock.poll(10_000)
    frames = sock.recv_multipart()
    assert len(frames) == 1 and unpackb(frames[0])["id"] == 2
    sock.send_multipart([packb({"cmd": "ping"}), b"extra"])
    assert sock.poll(10_000)
    reply = unpackb(sock.recv_multipart()[-1])
    assert reply["code"] == "bad_request" and "not referenced by the header" in reply["message"]


def test_multipart_wire_mode_matches_msgpack(server, dealer):
    """The same predict as one msgpack frame and as header + array frames: identical actions, and
    each reply comes back in its request's mode (actions in a frame of its own for multipart)."""
    assert call(server.address, {"cmd": "info"})["wire_modes"] == ["msgpack", "frames"]
    sock = dealer(server.address)
    replies = {}
    for wire in ("msgpack", "frames"):
        session = f"wire-{wire}"
        reset(server.address, session)
        request = predict_request(session, images={"base_0_rgb": IMAGE}, tactile={"left_wrist_left": F0},
                                  state=STATE, noise=NOISE)
        sock.send_multipart([b"", *encode_body(request, wire)], copy=False)
        assert sock.poll(30_000)
        frames = sock.recv_multipart()
        assert frames[0] == b""
        if wire == "frames":
            assert len(frames) == 3 and len(frames[2]) == H * D * 4  # header + the actions frame
            replies[wire] = unpack_frames(frames[1:])
        else:
            assert len(frames) == 2
            replies[wire] = unpackb(frames[1])
        assert replies[wire]["status"] == "ok", replies[wire]
    np.testing.assert_array_equal(replies["frames"]["actions"], replies["msgpack"]["actions"])
    # A broken multipart request is refused with the field named; the session carries on.
    good = encode_body(predict_request("wire-frames", images={"base_0_rgb": IMAGE},
                                       tactile={"left_wrist_left": F1}, state=STATE, noise=NOISE), "frames")
    sock.send_multipart([b"", *good[:-1]])  # one array frame short
    assert sock.poll(30_000)
    refused = unpackb(sock.recv_multipart()[1])
    assert refused["code"] == "bad_request" and "array frame" in refused["message"]
    assert predict(server.address, "wire-frames", {"left_wrist_left": F1})["step"] == 1


def test_client_negotiates_the_wire_mode_through_info(server):
    client = N0Client(server.address, session="negotiated", timeout_s=30)
    try:
        assert client.wire == "msgpack"  # nothing known about the server yet
        client.reset()
        first = client.predict({"base_0_rgb": IMAGE}, {"left_wrist_left": F0}, STATE, noise=NOISE)
        client.info()
        assert client.wire == "frames"
        second = client.predict({"base_0_rgb": IMAGE}, {"left_wrist_left": F0}, STATE, noise=NOISE)
        np.testing.assert_array_equal(first.actions, second.actions)
        assert second.step == 1
    finally:
        client.close()
    assert N0Client(server.address, wire="msgpack").wire == "msgpack"
    with pytest.raises(ValueError, match="wire"):
        N0Client(server.address, wire="json")


def test_reference_format_from_a_req_socket(server):
    sock = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 30_000)
    sock.connect(server.address)
    try:
        sock.send(msgpack.packb({"cmd": "reset"}))
        assert msgpack.unpackb(sock.recv()) ["status"] == "ok"
        request = {"state": STATE.tolist(), "prompt": "insert the peg",
                   "observation/image": encode_image(IMAGE),
                   "observation/wrist_image": encode_image(IMAGE),
                   "observation/left_tactile": encode_image(F0),
                   "observation/right_tactile": encode_image(F1)}
        sock.send(msgpack.packb(request))  # plain msgpack, no cmd: the reference client's predict
        reply = msgpack.unpackb(sock.recv())
        assert reply["status"] == "ok" and isinstance(reply["actions"], list)
        assert len(reply["actions"]) == H and all(len(row) == D for row in reply["actions"])
        assert reply["infer_time_ms"] > 0
        assert sorted(reply["baseline_captured"]) == VIEWS and not reply["implicit_reset"]
        sock.send(msgpack.packb(request))
        again = msgpack.unpackb(sock.recv())
        assert again["step"] == 1 and again["baseline_captured"] == []
        sock.send(msgpack.packb({**request, "state": [float("nan")]}))
        error = msgpack.unpackb(sock.recv())
        assert error["status"] == "error" and "state" in error["message"]
    finally:
        sock.close()


def test_reference_reply_is_the_native_chunk_made_absolute(server):
    """The reference server replies with absolute actions; ours replies chunk-relative. Under the
    same noise, the reference-format reply equals the native chunk with the checkpoint's convention
    applied to the request's state."""
    from kinematics.relative import to_absolute

    info = call(server.address, {"cmd": "info"})
    noise = np.random.default_rng(3).standard_normal((H, D)).astype(np.float32)
    native = call(server.address, {
        "cmd": "predict", "session": "native-ref", "state": STATE, "prompt": "insert", "noise": noise,
        "images": {"base_0_rgb": IMAGE, "left_wrist_0_rgb": IMAGE},
        "tactile": {"left_wrist_left": F0, "left_wrist_right": F1}})
    assert native["status"] == "ok", native
    reference = {"session": "reference-ref", "state": STATE.tolist(), "prompt": "insert", "noise": noise,
                 "observation/image": IMAGE, "observation/wrist_image": IMAGE,
                 "observation/left_tactile": F0, "observation/right_tactile": F1}
    reply = call(server.address, reference)
    assert reply["status"] == "ok" and "infer_time_ms" in reply, reply
    state = np.zeros(D)
    state[: STATE.size] = STATE
    expected = to_absolute(native["actions"], state, info["action_convention"])
    np.testing.assert_allclose(np.array(reply["actions"]), expected, atol=1e-4)
    assert not np.allclose(np.array(reply["actions"]), native["actions"], atol=1e-2)  # not relative
    for session in ("native-ref", "reference-ref"):  # the module's server holds few sessions
        assert call(server.address, {"cmd": "close", "session": session})["status"] == "ok"


# ---- hostile input -------------------------------------------------------------------------


def _nd(dtype, shape, data, kind=b""):
    return {b"nd": True, b"type": dtype, b"kind": kind, b"shape": shape, b"data": data}


def _predict_with(**fields):
    return {"cmd": "predict", "session": "hostile", "state": STATE, **fields}


class _Exploit:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_bad_input_is_refused_and_sessions_survive(server, dealer, tmp_path):
    reset(server.address, "keeper", tactile_views=VIEWS)
    predict(server.address, "keeper", {"left_wrist_left": F0, "left_wrist_right": F1})
    before = predict(server.address, "keeper", {"left_wrist_left": F2, "left_wrist_right": F1})

    marker = tmp_path / "unpickled"
    pickled = pickle.dumps(_Exploit(str(marker)))
    deep = b"\x81\xa1k" * 200 + b"\xc0"
    lwl = "tactile.left_wrist_left"
    cases = [
        (b"\xc1\x00garbage", "bad_request", ""),
        (packb([1, 2, 3]), "bad_request", ""),
        (packb({"cmd": "launch"}), "unknown_cmd", "cmd"),
        (packb(_predict_with(tactile={"left_wrist_left": F0.astype(np.float64)})), "bad_request",
         "tactile.left_wrist_left"),
        (packb(_predict_with(images={"base_0_rgb": IMAGE[..., 0]})), "bad_request", "images.base_0_rgb"),
        (msgpack.packb(_predict_with(state=STATE.tolist(), tactile={
            "left_wrist_left": _nd("|O", [1], pickled, kind=b"O")})), "bad_request", lwl),
        (msgpack.packb(_predict_with(state=STATE.tolist(), tactile={
            "left_wrist_left": _nd("|u1", [224, 224, 3], b"\0" * 100)})), "bad_request", lwl),
        (msgpack.packb(_predict_with(state=STATE.tolist(), images={
            "base_0_rgb": _nd("|u1", [2**40, 2**40, 3], b"\0" * 12)})), "bad_request", "images.base_0_rgb"),
        (deep, "bad_request", None),
        (packb(_predict_with(state=[0.0, float("nan")])), "bad_request", "state"),
        (packb(_predict_with(state=np.zeros(33, np.float32))), "bad_request", "state"),
        (packb(_predict_with(prompt=42)), "bad_request", "prompt"),
        (packb(_predict_with(prompt="insert the peg " * 100)), "bad_request", "prompt"),  # too many tokens
        (packb(_predict_with(robot="ur10")), "bad_request", "robot"),
        (packb({"cmd": "predict", "session": "keeper", "state": STATE, "images": {"base_0_rgb": IMAGE},
                "tactile": {"left_wrist_left": tactile_frame(3, (100, 100, 3))}}), "bad_request",
         "tactile.left_wrist_left"),
        (b"\xc0" * (MAX_MB * (1 << 20) + 100), "too_large", ""),
    ]
    sessions_before = call(server.address, {"cmd": "info"})["sessions"]
    sock = dealer(server.address)
    for body, code, field in cases:
        sock.send(body)
        assert sock.poll(30_000), f"no reply for {body[:40]!r}"
        reply = unpackb(sock.recv())
        assert reply["status"] == "error" and reply["code"] == code, (body[:40], reply)
        assert reply["message"]
        if field is not None:
            assert reply["field"] == field, (body[:40], reply)
        if field:
            assert field.split(".")[0] in reply["message"] or field.split(".")[-1] in reply["message"]
    assert not marker.exists(), "a pickled payload was unpickled"
    assert call(server.address, {"cmd": "info"})["sessions"] == sessions_before  # refused: none created

    after = predict(server.address, "keeper", {"left_wrist_left": F2, "left_wrist_right": F1})
    np.testing.assert_array_equal(before["actions"], after["actions"])
    assert after["baseline_captured"] == []


def test_message_beyond_the_zeromq_limit_drops_only_that_peer(server, dealer):
    sock = dealer(server.address)
    sock.send(b"\xc0" * (3 * MAX_MB * (1 << 20)))  # over twice --max-message-mb: ZeroMQ drops it
    assert sock.poll(1000) == 0
    assert call(server.address, {"cmd": "ping"}, timeout_s=10)["status"] == "ok"
    sock.send(packb({"cmd": "ping", "id": 9}))  # the dropped peer reconnects and is served again
    assert sock.poll(10_000) and unpackb(sock.recv())["id"] == 9


def test_session_bound_refuses_only_new_sessions(server):
    info = call(server.address, {"cmd": "info"})
    free = info["max_sessions"] - info["sessions"]
    made = [f"fill{i}" for i in range(free)]
    try:
        for name in made:
            reset(server.address, name)
        refused = call(server.address, reset_request("one-too-many"))
        assert refused["code"] == "overloaded"
        refused = call(server.address, predict_request("one-too-many", images={}, state=STATE))
        assert refused["code"] == "overloaded"
        ok = predict(server.address, made[0], {"left_wrist_left": F0})  # existing sessions keep working
        assert ok["step"] == 0
    finally:
        for name in made:
            call(server.address, {"cmd": "close", "session": name})


def test_rerun_recording_is_written_per_session(server, rerun_dir):
    predict(server.address, "recorded", {"left_wrist_left": F0}, probe=True)
    call(server.address, {"cmd": "close", "session": "recorded"})  # closes the session's stream
    path = rerun_dir / "recorded.rrd"
    deadline = time.monotonic() + 10
    while not (path.exists() and path.stat().st_size > 1000) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert path.stat().st_size > 1000


def test_summary_is_logged(server):
    deadline = time.monotonic() + 10
    while "summary:" not in server.log() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert "requests/s" in server.log() and "batch sizes" in server.log()


def test_sigterm_answers_in_flight_requests_and_exits_zero(server, dealer):
    sock = dealer(server.address)
    for i in range(3):
        sock.send(packb(predict_request(f"last{i}", images={"base_0_rgb": IMAGE}, state=STATE)))
    for _ in range(3):  # same session: these wait behind each other
        sock.send(packb(predict_request("last-serial", images={"base_0_rgb": IMAGE}, state=STATE)))
    time.sleep(0.1)
    os.kill(server.proc.pid, signal.SIGTERM)
    codes = []
    for _ in range(6):
        assert sock.poll(30_000), "an in-flight request got no reply"
        reply = unpackb(sock.recv())
        codes.append(reply["status"] if reply["status"] == "ok" else reply["code"])
    assert set(codes) <= {"ok", "not_ready"} and "not_ready" in codes
    assert server.proc.wait(30) == 0


@pytest.mark.slow
def test_curve_server_serves_only_authorized_clients(tmp_path):
    allowed = tmp_path / "allowed"
    server_pub, server_secret = generate_keypair(tmp_path, "server")
    client_pub, client_secret = generate_keypair(tmp_path / "keys", "robot")
    allowed.mkdir()
    (allowed / "robot.key").write_bytes(client_pub.read_bytes())
    secure = start_server("--preset", "tiny", "--device", "cpu", "--curve-secret-key", str(server_secret),
                          "--authorized-keys", str(allowed), ping=False)
    sock = zmq.Context.instance().socket(zmq.DEALER)
    try:
        sock.setsockopt(zmq.LINGER, 0)
        apply_client_keys(sock, load_keys(client_secret, need_secret=True), load_keys(server_pub).public)
        sock.connect(secure.address)  # CURVE options are set before connecting
        sock.send(packb({"cmd": "ping", "id": 1}))
        assert sock.poll(30_000), secure.log()
        assert unpackb(sock.recv())["id"] == 1
        with pytest.raises(TimeoutError):  # a plain client is never answered
            call(secure.address, {"cmd": "ping"}, timeout_s=1.0)
    finally:
        sock.close()
        assert secure.stop() == 0


# ---- units without the model ---------------------------------------------------------------


def test_help_documents_every_flag():
    out = subprocess.run([sys.executable, "-m", "server.cli", "--help"], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    for flag in ("--checkpoint", "--preset", "--bind", "--device", "--dtype", "--max-batch",
                 "--batch-wait-ms", "--session-ttl-s", "--max-sessions", "--max-queue", "--max-message-mb",
                 "--seed", "--log-level", "--log-interval-s", "--rerun", "--curve-secret-key",
                 "--authorized-keys"):
        assert flag in out, flag
    parser = build_parser()
    documented = [a for a in parser._actions if a.dest != "help"]
    assert all(a.help for a in documented)


def test_session_store_ttl_and_bound():
    now = [0.0]
    store = SessionStore(max_sessions=2, ttl_s=10.0, clock=lambda: now[0])
    store.open("a")
    now[0] = 5.0
    store.open("b")
    with pytest.raises(ProtocolError) as err:
        store.open("c")
    assert err.value.code == "overloaded"
    store.open("a")  # existing: fine, and touched
    now[0] = 16.0  # both last seen at 5.0: idle 11 s > 10 s
    assert sorted(store.expire()) == ["a", "b"]
    store.open("c")
    assert "c" in store and len(store) == 1


def test_tactile_shape_change_leaves_session_unchanged():
    store = SessionStore(4, 60.0)
    session = store.open("s")
    session.reset(None, None, None)
    pre = lambda f: f.astype(np.float32) / 255.0  # noqa: E731
    views = ("l", "r")
    first = session.tactile_differences({"l": np.zeros((4, 4, 3), np.uint8)}, views, pre)
    assert first.captured == ["l"] and first.zero == {"l"} and first.views == ("l",)
    with pytest.raises(ProtocolError) as err:
        session.tactile_differences({"l": np.zeros((5, 4, 3), np.uint8), "r": np.zeros((4, 4, 3), np.uint8)},
                                    views, pre)
    assert err.value.field == "tactile.l"
    assert set(session.baselines) == {"l"}  # "r" was not captured by the refused request
    later = session.tactile_differences({"l": np.full((4, 4, 3), 255, np.uint8)}, views, pre)
    assert later.zero == frozenset() and np.allclose(later.diffs["l"], 1.0)
