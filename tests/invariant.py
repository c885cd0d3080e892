"""The invariant every server shell keeps, as a catalogue of semantically bad requests.

For every request kind and a bad value of each of its fields — degenerate rotations in each pose
slot (under the served convention), NaN and inf inside nested fields, wrong dtypes and shapes,
oversized strings — a request gets exactly one reply: `bad_request` (or `unknown_cmd`) naming the
field; a bystander's chunk (fixed noise, fixed baselines) is unchanged afterwards, and every
session is still served. Used by tests/test_invariant.py (n0-serve under each convention) and
tests/test_fleet.py (through a front door).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zmq

from client.codec import encode_image, packb, unpackb

H, D = 50, 32
RNG = np.random.default_rng(11)
IMAGE = RNG.integers(0, 256, (96, 96, 3), dtype=np.uint8)
TACTILE = RNG.integers(0, 256, (64, 64, 3), dtype=np.uint8)
NOISE = RNG.standard_normal((H, D)).astype(np.float32)
IDENTITY_ROT6D = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
POSE = [0.4, 0.0, 0.3, *IDENTITY_ROT6D, 0.5]  # one arm: [x, y, z, rot6d, gripper]
DUAL = POSE + POSE
HUGE = "x" * (1 << 20)


def _zero_first_column(slot: int, dual: bool = False) -> list[float]:
    state = list(DUAL if dual else POSE)
    state[10 * slot + 3:10 * slot + 6] = [0.0, 0.0, 0.0]
    return state


def _parallel_columns(slot: int, dual: bool = False) -> list[float]:
    state = list(DUAL if dual else POSE)
    state[10 * slot + 6:10 * slot + 9] = state[10 * slot + 3:10 * slot + 6]
    return state


@dataclass
class Case:
    name: str
    message: dict[str, Any]
    field: str
    code: str = "bad_request"
    reference: bool = False  # sent in the reference format (no cmd), from a REQ socket
    pose_only: bool = False  # refused only where the convention composes rotations (world_delta, body)


def predict(state: Any = None, **fields: Any) -> dict[str, Any]:
    msg = {"cmd": "predict", "session": "victim", "images": {"base_0_rgb": IMAGE},
           "state": np.asarray(POSE, np.float32) if state is None else state, "noise": NOISE}
    msg.update(fields)
    return msg


def reference(state: Any, **fields: Any) -> dict[str, Any]:
    msg = {"observation/image": encode_image(IMAGE), "state": state, "prompt": "pick"}
    msg.update(fields)
    return msg


def catalogue(views: tuple[str, ...]) -> list[Case]:
    view = views[0] if views else "left_wrist_left"
    cases = [
        # state
        Case("state-nan", predict([0.1, float("nan"), 0.3]), "state"),
        Case("state-inf-array", predict(np.array([0.1, np.inf], np.float32)), "state"),
        Case("state-nested-list", predict([[0.1, 0.2], [0.3, 0.4]]), "state"),
        Case("state-string-item", predict([0.1, "0.2"]), "state"),
        Case("state-too-long", predict([0.0] * (D + 1)), "state"),
        Case("state-2d-array", predict(np.zeros((2, 3), np.float32)), "state"),
        Case("state-bool-array", predict(np.ones(3, bool)), "state"),
        Case("state-float32-overflow", predict([1e39]), "state"),
        Case("state-map", predict({"x": 1.0}), "state"),
        Case("state-missing", {k: v for k, v in predict().items() if k != "state"}, "state"),
        # noise
        Case("noise-nan", predict(noise=np.full((H, D), np.nan, np.float32)), "noise"),
        Case("noise-inf-inside", predict(noise=np.where(np.eye(H, D, dtype=bool), np.inf, NOISE)
                                         .astype(np.float32)), "noise"),
        Case("noise-float64", predict(noise=NOISE.astype(np.float64)), "noise"),
        Case("noise-shape", predict(noise=NOISE[:10]), "noise"),
        # images and tactile
        Case("image-float", predict(images={"base_0_rgb": IMAGE.astype(np.float32)}), "images.base_0_rgb"),
        Case("image-2d", predict(images={"base_0_rgb": IMAGE[:, :, 0]}), "images.base_0_rgb"),
        Case("image-rgba", predict(images={"base_0_rgb": np.zeros((8, 8, 4), np.uint8)}),
             "images.base_0_rgb"),
        Case("image-not-png", predict(images={"base_0_rgb": b"\x89PNG not really"}), "images.base_0_rgb"),
        Case("image-unknown-camera", predict(images={"top": IMAGE}), "images.top"),
        Case("images-list", predict(images=[IMAGE]), "images"),
        Case("tactile-float", predict(tactile={view: TACTILE.astype(np.float64)}), f"tactile.{view}"),
        Case("tactile-unknown-view", predict(tactile={"elbow": TACTILE}), "tactile.elbow"),
        # strings
        Case("prompt-huge", predict(prompt=HUGE), "prompt"),
        Case("prompt-int", predict(prompt=3), "prompt"),
        Case("robot-huge", predict(robot=HUGE), "robot"),
        Case("session-huge", predict(session=HUGE[:4096]), "session"),
        Case("session-empty", predict(session=""), "session"),
        Case("session-implicit-name", predict(session="zmq:00ab"), "session"),
        Case("id-huge", predict(id=HUGE[:4096]), "id"),
        Case("id-float", predict(id=1.5), "id"),
        Case("probe-word", predict(probe="yes"), "probe"),
        Case("probe-array", predict(probe=np.zeros(3, np.float32)), "probe"),
        # other commands
        Case("reset-views-unknown", {"cmd": "reset", "session": "victim", "tactile_views": ["elbow"]},
             "tactile_views"),
        Case("reset-views-twice", {"cmd": "reset", "session": "victim", "tactile_views": [view, view]},
             "tactile_views"),
        Case("reset-views-string", {"cmd": "reset", "session": "victim", "tactile_views": view},
             "tactile_views"),
        Case("reset-prompt-huge", {"cmd": "reset", "session": "victim", "prompt": HUGE}, "prompt"),
        Case("reset-robot-huge", {"cmd": "reset", "session": "victim", "robot": HUGE}, "robot"),
        Case("close-session-int", {"cmd": "close", "session": 5}, "session"),
        Case("ping-extra-field", {"cmd": "ping", "images": {}}, "images"),
        Case("info-extra-field", {"cmd": "info", "state": [0.0]}, "state"),
        Case("cmd-unknown", {"cmd": "explode"}, "cmd", code="unknown_cmd"),
        Case("cmd-int", {"cmd": 7}, "cmd"),
        Case("unknown-top-level-field", {"cmd": "ping", "junk": 1}, "junk"),
        # the reference format (its reply is made absolute from the state)
        Case("reference-state-nan", reference([0.4, float("nan")]), "state", reference=True),
        Case("reference-state-strings", reference(["a", "b"]), "state", reference=True),
        Case("reference-prompt-huge", reference(POSE, prompt=HUGE), "prompt", reference=True),
        Case("reference-unknown-key", reference(POSE, **{"observation/elbow": b"x"}), "observation/elbow",
             reference=True),
    ]
    for slot, dual in ((0, False), (0, True), (1, True)):
        arm = f"slot{slot}-{'dual' if dual else 'single'}"
        cases.append(Case(f"reference-rot6d-zero-column-{arm}", reference(_zero_first_column(slot, dual)),
                          "state", reference=True, pose_only=True))
        cases.append(Case(f"reference-rot6d-parallel-{arm}", reference(_parallel_columns(slot, dual)),
                          "state", reference=True, pose_only=True))
    return cases


def _send(ctx: zmq.Context, address: str, case: Case, timeout_s: float) -> list[dict]:
    """Send one case from its own socket; every reply that arrives within the wait (one expected)."""
    sock = ctx.socket(zmq.REQ if case.reference else zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(address)
    try:
        body = packb(case.message)
        sock.send(body) if case.reference else sock.send_multipart([b"", body])
        replies = []
        if not sock.poll(int(timeout_s * 1000)):
            return replies
        replies.append(unpackb(sock.recv_multipart()[-1]))
        if not case.reference and sock.poll(300):  # a second reply would be a broken invariant
            replies.append(unpackb(sock.recv_multipart()[-1]))
        return replies
    finally:
        sock.close()


def call(ctx: zmq.Context, address: str, message: dict, timeout_s: float = 120.0) -> dict:
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(address)
    try:
        sock.send_multipart([b"", packb(message)])
        assert sock.poll(int(timeout_s * 1000)), f"no reply to {message.get('cmd')} within {timeout_s} s"
        return unpackb(sock.recv_multipart()[-1])
    finally:
        sock.close()


def bystander_chunk(ctx: zmq.Context, address: str, session: str, views: tuple[str, ...]) -> np.ndarray:
    """The bystander's chunk after a fresh reset: fixed noise, a baseline then a contact frame."""
    assert call(ctx, address, {"cmd": "reset", "session": session})["status"] == "ok"
    tactile = {v: TACTILE for v in views[:1]}
    first = call(ctx, address, predict(session=session, tactile=tactile))
    assert first["status"] == "ok", first
    touched = {v: np.ascontiguousarray(255 - TACTILE) for v in views[:1]}
    reply = call(ctx, address, predict(session=session, tactile=touched))
    assert reply["status"] == "ok", reply
    return np.asarray(reply["actions"])


def check_invariant(address: str, views: tuple[str, ...], pose_convention: bool,
                    skip: Callable[[Case], bool] = lambda case: False,
                    timeout_s: float = 120.0) -> dict[str, Any]:
    """Run the catalogue against a live server: assert the invariant; return what was seen."""
    ctx = zmq.Context.instance()
    before = bystander_chunk(ctx, address, "bystander", views)
    # A session in mid-episode across the attacks: its step goes on.
    assert call(ctx, address, {"cmd": "reset", "session": "ongoing"})["status"] == "ok"
    step0 = call(ctx, address, predict(session="ongoing"))["step"]
    seen: dict[str, Any] = {}
    for case in catalogue(views):
        if skip(case):
            continue
        started = time.monotonic()
        replies = _send(ctx, address, case, timeout_s)
        assert len(replies) == 1, f"{case.name}: {len(replies)} replies, expected exactly one"
        reply = replies[0]
        if case.pose_only and not pose_convention:  # the convention needs no rotation: served
            assert reply.get("status") == "ok", f"{case.name}: {reply}"
            seen[case.name] = "ok"
            continue
        assert reply.get("status") == "error", f"{case.name}: expected an error, got {str(reply)[:300]}"
        assert reply["code"] == case.code and reply["field"] == case.field, (
            f"{case.name}: got {reply['code']} field {reply['field']!r}: {reply['message'][:300]}")
        assert len(reply["message"]) < 2000, f"{case.name}: the message echoes the input"
        seen[case.name] = (reply["code"], reply["field"], round(time.monotonic() - started, 3))
    after = bystander_chunk(ctx, address, "bystander", views)
    np.testing.assert_array_equal(after, before)
    later = call(ctx, address, predict(session="ongoing"))
    assert later["status"] == "ok" and later["step"] == step0 + 1 and not later["implicit_reset"], later
    assert call(ctx, address, {"cmd": "ping"})["status"] == "ok"
    return seen
