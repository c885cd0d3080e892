"""Fuzzing of the codec and request validation: in-process properties, then a live server.

In process, every input must either decode/validate or raise the protocol's own error types,
never anything else. Against a live server, every hostile request gets exactly one well-formed
reply and a well-behaved session's actions are unchanged by the traffic around it.
The long mode (>= 100 000 cases) is `benchmarks/fuzz_server.py`.
"""

from __future__ import annotations

import contextlib
import random

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from client.codec import DecodeError, pack_frames, packb, unpack_body, unpackb
from client.protocol import ERROR_CODES, ModelSpec, ProtocolError, decode_message, parse_request
from tests.conftest import start_server
from tests.fuzzing import hostile_messages, hostile_values, mutate, valid_predict

pytestmark = pytest.mark.slow  # real server processes or long episodes: not in the quick subset

SPEC = ModelSpec(cameras=("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"),
                 tactile_views=("left_wrist_left", "left_wrist_right", "right_wrist_left",
                                "right_wrist_right"))


def _decode_and_parse(body: bytes) -> None:
    try:
        parse_request(decode_message(body), SPEC)
    except ProtocolError as exc:
        assert exc.code in ERROR_CODES
        assert exc.message


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=512))
def test_arbitrary_bytes_never_escape_the_codec(body):
    with contextlib.suppress(DecodeError):
        unpackb(body)
    _decode_and_parse(body)


_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(),
                     st.text(max_size=20), st.binary(max_size=40))
_keys = st.one_of(st.sampled_from(["cmd", "session", "id", "images", "tactile", "state", "prompt", "robot",
                                   "noise", "probe", "nd", "type", "kind", "shape", "data", "__ndarray__",
                                   "dtype", "observation/image", "base_0_rgb", "left_wrist_left"]),
                  st.text(max_size=8), st.integers(-5, 5), st.binary(max_size=4))
_objects = st.recursive(_scalars, lambda children: st.one_of(
    st.lists(children, max_size=5), st.dictionaries(_keys, children, max_size=6)), max_leaves=30)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_objects)
def test_structured_messages_validate_or_fail_cleanly(obj):
    body = msgpack.packb(obj, use_bin_type=True, strict_types=False)
    _decode_and_parse(body)


PREDICT_FIELDS = ("cmd", "session", "id", "images", "tactile", "state", "prompt", "robot", "noise", "probe",
                  "tactile_views")


@pytest.mark.parametrize("wire", ["msgpack", "frames"])
def test_every_hostile_value_in_every_field_fails_cleanly(wire):
    """Each field of a valid predict replaced by each hostile value (arrays included), in both wire
    modes: a ProtocolError naming a code every time, never another exception."""
    rng = np.random.default_rng(3)
    for field_name in PREDICT_FIELDS:
        for value in hostile_values(rng):
            msg = valid_predict(rng, session="fuzz")
            msg[field_name] = value
            frames = [bytes(f) for f in pack_frames(msg)] if wire == "frames" else [packb(msg)]
            try:
                parse_request(decode_message(frames), SPEC)
            except ProtocolError as exc:
                assert exc.code in ERROR_CODES and exc.message


@settings(max_examples=600, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_mutated_predicts_validate_or_fail_cleanly(seed):
    rng = random.Random(seed)
    body = packb(valid_predict(np.random.default_rng(seed), session="fuzz"))
    _decode_and_parse(mutate(body, rng))


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["|O", "<c16", "<M8[s]", "V8", "<U4", ">f4", "f4", "object", ""]),
       st.lists(st.integers(-3, 2**31), max_size=4))
def test_array_headers_are_checked(dtype, shape):
    arr = {"nd": True, "type": dtype, "kind": b"", "shape": shape, "data": b"\x00" * 16}
    body = packb({"cmd": "predict", "session": "s", "state": arr})
    _decode_and_parse(body)


@pytest.fixture(scope="module")
def server():
    with start_server("--preset", "tiny", "--max-sessions", "8", "--session-ttl-s", "600") as proc:
        yield proc


def test_live_server_answers_every_hostile_request(server):
    """A few thousand hostile requests; each answered once, well formed; a bystander is untouched."""
    ctx = zmq.Context.instance()
    good = ctx.socket(zmq.DEALER)
    hostile = ctx.socket(zmq.DEALER)
    for sock in (good, hostile):
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.address)
    rng = np.random.default_rng(0)
    bystander = valid_predict(rng, session="bystander", noise=True)

    def ask(sock, body: bytes | list[bytes]) -> dict:
        sent = [body] if isinstance(body, bytes) else body
        sock.send_multipart(sent)
        assert sock.poll(60_000), "no reply"
        frames = sock.recv_multipart()
        if len(frames) > 1 and frames[0] == b"":  # a body opening with an empty frame reads as a REQ envelope
            frames = frames[1:]
        reply = unpack_body(frames)
        assert isinstance(reply, dict) and reply.get("status") in ("ok", "error"), reply
        if reply["status"] == "error":
            assert reply["code"] in ERROR_CODES and isinstance(reply["message"], str)
            assert reply["code"] != "internal", f"hostile input reached a server bug: {reply['message']}"
        return reply

    assert ask(good, packb({"cmd": "reset", "session": "bystander"}))["status"] == "ok"
    first = ask(good, packb(bystander))
    assert first["status"] == "ok"
    before = ask(good, packb(bystander))["actions"]

    count = 0
    for body in hostile_messages(random.Random(1), np.random.default_rng(1), n=2000):
        ask(hostile, body)
        count += 1
    assert count == 2000
    after = ask(good, packb(bystander))
    np.testing.assert_array_equal(after["actions"], before)
    assert after["implicit_reset"] is False
    np.testing.assert_array_equal(ask(good, pack_frames(bystander))["actions"], before)
    assert server.alive()
    good.close()
    hostile.close()
