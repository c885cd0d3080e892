"""Generators of hostile and valid wire messages, shared by the fuzz tests and the fuzz benchmark."""

from __future__ import annotations

import pickle
import random
from collections.abc import Iterator

import msgpack
import numpy as np

from client.codec import encode_image, pack_frames, packb

CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
VIEWS = ("left_wrist_left", "left_wrist_right", "right_wrist_left", "right_wrist_right")
H, D = 50, 32


def nd(arr: np.ndarray) -> dict:
    """msgpack-numpy's wire form of an array, built by hand so any header can be forged."""
    return {"nd": True, "type": arr.dtype.str, "kind": b"", "shape": list(arr.shape), "data": arr.tobytes()}


def valid_predict(rng: np.random.Generator, session: str, noise: bool = False, size: int = 32) -> dict:
    msg = {
        "cmd": "predict", "session": session, "prompt": "pick up the cup",
        "images": {"base_0_rgb": rng.integers(0, 255, (size, size, 3), dtype=np.uint8)},
        "tactile": {"left_wrist_left": rng.integers(0, 255, (size, size, 3), dtype=np.uint8)},
        "state": rng.standard_normal(10).astype(np.float32),
    }
    if noise:
        msg["noise"] = rng.standard_normal((H, D)).astype(np.float32)
    return msg


def mutate(body: bytes, rng: random.Random) -> bytes:
    """Flip, insert, delete, duplicate or truncate a few bytes."""
    data = bytearray(body)
    for _ in range(rng.randint(1, 8)):
        op = rng.randrange(5)
        pos = rng.randrange(len(data)) if data else 0
        if op == 0 and data:
            data[pos] ^= 1 << rng.randrange(8)
        elif op == 1:
            data[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 4)))
        elif op == 2 and data:
            del data[pos:pos + rng.randint(1, 4)]
        elif op == 3 and data:
            data[pos:pos] = data[pos:pos + rng.randint(1, 16)]
        elif op == 4:
            data = data[: rng.randrange(len(data) + 1)]
    return bytes(data)


def mutate_frames(frames: list[bytes], rng: random.Random) -> list[bytes]:
    """Break a multipart message: drop, repeat, add, swap, truncate or corrupt frames, or forge the
    header's frame references."""
    frames = [bytes(f) for f in frames]
    op = rng.randrange(8)
    if op == 0 and len(frames) > 1:
        del frames[rng.randrange(1, len(frames))]
    elif op == 1:
        frames.append(frames[rng.randrange(len(frames))])
    elif op == 2:
        frames.append(bytes(rng.randrange(256) for _ in range(rng.randint(0, 32))))
    elif op == 3 and len(frames) > 2:
        i, j = rng.sample(range(1, len(frames)), 2)
        frames[i], frames[j] = frames[j], frames[i]
    elif op == 4 and len(frames) > 1:
        i = rng.randrange(1, len(frames))
        frames[i] = frames[i][: rng.randrange(len(frames[i]) + 1)]
    elif op == 5:
        frames[0] = mutate(frames[0], rng)
    elif op == 6:
        index = rng.choice([-1, 2**31, 2**64 - 1, "0", 1.5, None, True, [0], 0, 1])
        header = {"cmd": "predict", "session": "hostile",
                  "state": {"nd": True, "type": "<f4", "kind": b"", "shape": [10], "frame": index},
                  "images": {"base_0_rgb": {"nd": True, "type": "|u1", "kind": b"", "shape": [8, 8, 3],
                                            "frame": rng.choice([0, 1, index]),
                                            **({"data": b"\x00" * 192} if rng.random() < 0.3 else {})}}}
        frames = [msgpack.packb(header, use_bin_type=True), b"\x00" * 40, b"\x00" * 192]
    else:
        frames = [frames[0]] + [b""] * rng.choice([300, 257, 2])
    return frames


class _Boom:
    """Unpickling this would run code: a decoder that ever unpickles fails loudly."""

    def __reduce__(self):
        return (exec, ("raise SystemExit('unpickled a hostile payload')",))


def hostile_values(rng: np.random.Generator) -> list:
    deep: object = 1
    for _ in range(200):
        deep = [deep]
    return [
        None, True, -1, 2**64 - 1, 1e308, float("nan"), float("inf"), "", "x" * 5000, b"\x00" * 100,
        [], {}, deep, {"nd": True, "type": "|O", "kind": b"O", "shape": [1], "data": pickle.dumps(_Boom())},
        {"nd": True, "type": "<f4", "kind": b"", "shape": [10**9, 10**9], "data": b""},
        {"nd": True, "type": "<f4", "kind": b"", "shape": [3], "data": b"\x00" * 7},
        {"nd": True, "type": "<f4", "kind": b"", "shape": [-1], "data": b""},
        {"nd": True, "type": "<f4", "kind": b"", "shape": [1] * 64, "data": b"\x00" * 4},
        {"__ndarray__": True, "dtype": "<f8", "shape": [2], "data": b"\x00" * 16},
        nd(np.full(40, np.nan, np.float32)), nd(rng.standard_normal((224, 224)).astype(np.float64)),
        nd(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)), nd(np.zeros((H, D), np.float64)),
        encode_image(rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)), b"\x89PNG\r\n\x1a\n" + b"\x00" * 30,
        b"\xff\xd8\xff\xc0\x00\x11\x08\xff\xff\xff\xff",
    ]


def hostile_messages(rng: random.Random, nprng: np.random.Generator, n: int) -> Iterator[list[bytes]]:
    """`n` request bodies, each as its list of frames: random bytes, forged arrays, wrong types in
    every field, byte mutations, and broken multipart (header + array frames) messages."""
    values = hostile_values(nprng)
    fields = ["cmd", "session", "id", "images", "tactile", "state", "prompt", "robot", "noise", "probe",
              "tactile_views", "observation/image", "observation/left_wrist_left_tactile"]
    template = packb(valid_predict(nprng, session="hostile"))
    multipart = pack_frames(valid_predict(nprng, session="hostile"))
    for i in range(n):
        kind = i % 8
        if kind == 0:
            yield [bytes(rng.randrange(256) for _ in range(rng.randint(0, 64)))]
        elif kind == 1:
            yield [mutate(template, rng)]
        elif kind == 2:
            msg = valid_predict(nprng, session=f"hostile-{rng.randrange(4)}")
            msg[rng.choice(fields)] = rng.choice(values)
            yield [msgpack.packb(msg, use_bin_type=True, default=_np_default)]
        elif kind == 3:
            msg = valid_predict(nprng, session="hostile")
            where = rng.choice(["images", "tactile"])
            msg[where] = {rng.choice([*CAMERAS, *VIEWS, "nope", ""]): rng.choice(values)}
            yield [msgpack.packb(msg, use_bin_type=True, default=_np_default)]
        elif kind == 4:
            yield [msgpack.packb(rng.choice(values), use_bin_type=True, default=_np_default)]
        elif kind == 5:
            cmd = rng.choice(["info", "ping", "reset", "close", "predict", "PREDICT", "shutdown", ""])
            yield [msgpack.packb({"cmd": cmd, "session": rng.choice(["a", "b", "", 7, None]),
                                  rng.choice(fields): rng.choice(values)}, use_bin_type=True,
                                 default=_np_default)]
        elif kind == 6:
            yield mutate_frames(multipart, rng)
        else:  # a well-formed multipart message with a hostile value in one field
            msg = valid_predict(nprng, session=f"hostile-{rng.randrange(4)}")
            msg[rng.choice(fields)] = rng.choice(values)
            yield [bytes(f) for f in pack_frames(msg)]


def _np_default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return nd(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")
