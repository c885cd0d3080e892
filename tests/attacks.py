"""The attacks of docs/security.md as code, with a bystander that measures what they cost others.

Shared by tests/test_hostile.py (behaviour: refusals, order, identical bystander actions, loose
stall bounds) and benchmarks/fuzz_server.py (the figures). Each attack runs from its own DEALER
(or raw TCP) against a live `n0-serve`; the `Bystander` pings and predicts from another session
all the while, with fixed noise, and records round trips, refusals and whether its actions stayed
those of an unattacked run.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zmq

from client.codec import encode_image, packb, unpackb

CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
VIEWS = ("left_wrist_left", "left_wrist_right", "right_wrist_left", "right_wrist_right")
H, D = 50, 32


def rss_mb(pid: int, key: str = "VmRSS") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {key}")


def reset_peak_rss(pid: int) -> bool:
    """Reset the kernel's high-water mark of `pid`'s RSS (Linux: clear_refs 5); False if refused."""
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def dealer(ctx: zmq.Context, address: str, identity: bytes | None = None) -> zmq.Socket:
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SNDHWM, 0)  # an attacker does not stop at a high-water mark
    if identity is not None:
        sock.setsockopt(zmq.IDENTITY, identity)
    sock.connect(address)
    return sock


def receive(sock: zmq.Socket, count: int, timeout_s: float = 60.0) -> list[dict]:
    """`count` replies (decoded), in the order they arrive."""
    out = []
    deadline = time.monotonic() + timeout_s
    while len(out) < count:
        left = deadline - time.monotonic()
        if left <= 0 or not sock.poll(int(left * 1000)):
            raise TimeoutError(f"{len(out)} of {count} replies within {timeout_s} s")
        out.append(unpackb(sock.recv_multipart()[-1]))
    return out


# ---------------------------------------------------------------------------------------------
# The bystander


@dataclass
class Bystander:
    """Pings every `ping_every_s` and predicts (fixed noise) back to back, on its own sockets."""

    ctx: zmq.Context
    address: str
    ping_every_s: float = 0.01
    session: str = "bystander"
    timeout_s: float = 120.0  # a request unanswered this long counts as lost
    pings: list[float] = field(default_factory=list)  # round trips, s
    predicts: list[float] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)  # error replies the bystander got
    lost: list[str] = field(default_factory=list)  # requests never answered (the loop then stops)
    actions_changed: int = 0  # replies whose actions differ from the reference at all
    max_action_diff: float = 0.0  # the largest |difference| from the reference (batch-mate rounding)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(7)
        self.request = {"cmd": "predict", "session": self.session, "prompt": "pick up the cup",
                        "images": {"base_0_rgb": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)},
                        "state": rng.standard_normal(10).astype(np.float32),
                        "noise": rng.standard_normal((H, D)).astype(np.float32)}
        self.reference: np.ndarray | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def calibrate(self, predicts: int = 5) -> None:
        """The unattacked figures: ping and predict round trips and the reference actions."""
        self._run_predicts(predicts)
        self._run_pings(50)

    def start(self) -> None:
        self.pings, self.predicts, self.refused, self.lost, self.actions_changed = [], [], [], [], 0
        self.max_action_diff = 0.0
        self._stop.clear()
        self._threads = [threading.Thread(target=self._ping_loop, daemon=True),
                         threading.Thread(target=self._predict_loop, daemon=True)]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(self.timeout_s + 30)

    def wait_in_loop(self, timeout_s: float = 120.0) -> None:
        """Until both loops have been answered once (their connections are known to the server)."""
        deadline = time.monotonic() + timeout_s
        while not (self.pings and self.predicts):
            assert not self.lost and not self.refused, (self.lost, self.refused)
            assert time.monotonic() < deadline, "the bystander got no reply to its loops"
            time.sleep(0.02)

    def _call(self, sock: zmq.Socket, message: dict) -> tuple[dict, float]:
        started = time.perf_counter()
        sock.send(packb(message))
        if not sock.poll(int(self.timeout_s * 1000)):
            self.lost.append(message["cmd"])
            raise TimeoutError(f"bystander {message['cmd']}: no reply in {self.timeout_s} s")
        reply = unpackb(sock.recv())
        return reply, time.perf_counter() - started

    def _run_pings(self, n: int | None) -> None:
        sock = dealer(self.ctx, self.address)
        try:
            i = 0
            while (n is None and not self._stop.is_set()) or (n is not None and i < n):
                reply, rtt = self._call(sock, {"cmd": "ping", "id": i})
                (self.pings if reply.get("status") == "ok" else self.refused).append(
                    rtt if reply.get("status") == "ok" else reply.get("code"))
                i += 1
                time.sleep(self.ping_every_s)
        finally:
            sock.close()

    def _run_predicts(self, n: int | None) -> None:
        sock = dealer(self.ctx, self.address)
        try:
            self._call(sock, {"cmd": "reset", "session": self.session, "prompt": "pick up the cup"})
            i = 0
            while (n is None and not self._stop.is_set()) or (n is not None and i < n):
                reply, rtt = self._call(sock, self.request)
                i += 1
                if reply.get("status") != "ok":
                    self.refused.append(reply.get("code"))
                    continue
                self.predicts.append(rtt)
                actions = np.asarray(reply["actions"])
                if self.reference is None:
                    self.reference = actions
                elif not np.array_equal(actions, self.reference):
                    self.actions_changed += 1
                    self.max_action_diff = max(self.max_action_diff,
                                               float(np.max(np.abs(actions - self.reference))))
        finally:
            sock.close()

    def _ping_loop(self) -> None:
        with contextlib.suppress(TimeoutError):  # counted in `lost`; the loop ends there
            self._run_pings(None)

    def _predict_loop(self) -> None:
        with contextlib.suppress(TimeoutError):
            self._run_predicts(None)


# ---------------------------------------------------------------------------------------------
# Hostile payloads


def heavy_png(size: int = 4096) -> bytes:
    """A valid, highly compressible PNG at the largest accepted size: ~0.25 s to decode here."""
    image = np.zeros((size, size, 3), np.uint8)
    image[::7] = 200
    return encode_image(image)


def jpeg_with_empty_scans(scans: int = 20_000) -> bytes:
    """A 4096x4096 progressive JPEG header with `scans` empty scans appended (each a full pass)."""
    small = np.zeros((4096, 4096, 3), np.uint8)
    jpeg = bytes(cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1])
    return jpeg[:-2] + b"\xff\xda\x00\x08\x01\x01\x00\x00\x3f\x00" * scans + jpeg[-2:]


def png_with_idat(extra: int = 1 << 20) -> bytes:
    frame = np.random.default_rng(2).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    png = bytes(cv2.imencode(".png", frame)[1])
    payload = bytes(extra)
    crc = struct.pack(">I", zlib.crc32(b"IDAT" + payload))
    idat = struct.pack(">I", len(payload)) + b"IDAT" + payload + crc
    end = png.rfind(b"IEND") - 4
    return png[:end] + idat + png[end:]


def exif_rotated_jpeg(width: int = 64, height: int = 48, orientation: int = 6) -> bytes:
    """A JPEG whose EXIF says to rotate it (orientation 6: 90 degrees clockwise)."""
    frame = np.random.default_rng(3).integers(0, 256, (height, width, 3), dtype=np.uint8)
    jpeg = bytes(cv2.imencode(".jpg", frame)[1])
    tiff = b"MM\x00\x2a\x00\x00\x00\x08" + b"\x00\x01" + b"\x01\x12\x00\x03\x00\x00\x00\x01" + \
        struct.pack(">H", orientation) + b"\x00\x00" + b"\x00\x00\x00\x00"
    app1 = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:]


def nil_lists(total_mib: int = 57, field_name: str = "junk") -> bytes:
    """A predict with `total_mib` MiB of nils in lists of the maximum accepted length."""
    per_list = (1 << 22) - 1
    lists = max(1, (total_mib << 20) // per_list)
    body = b"".join(b"\xdd" + struct.pack(">I", per_list) + b"\xc0" * per_list for _ in range(lists))
    head = packb({"cmd": "predict", "session": "attacker"})
    # The map header says one more entry than `head` holds: the list field follows it.
    return bytes([head[0] + 1]) + head[1:] + packb(field_name) + b"\xdd" + struct.pack(">I", lists) + body


def nested_list_image(size: int = 2000) -> bytes:
    """A reference-format predict whose image is nested lists of size x size x 3 ints."""
    row = b"\xdc" + struct.pack(">H", size) + (b"\x93\x01\x02\x03" * size)
    image = b"\xdc" + struct.pack(">H", size) + row * size
    return b"\x82" + packb("state") + packb([0.0] * 10) + packb("observation/image") + image


def zmtp_greeting() -> bytes:
    """A ZMTP 3.0 NULL-mechanism greeting and a READY command for a DEALER."""
    greeting = b"\xff" + b"\x00" * 8 + b"\x7f" + b"\x03\x00" + b"NULL" + b"\x00" * 16 + b"\x00" + b"\x00" * 31
    props = b"\x0bSocket-Type" + struct.pack(">I", 6) + b"DEALER"
    ready = b"\x05READY" + props
    return greeting + b"\x04" + bytes([len(ready)]) + ready


@dataclass
class Attack:
    name: str
    what: str  # one line, as the table in docs/security.md says it
    run: Callable[[zmq.Context, str], dict[str, Any]]  # -> what the attacker saw


def _send_and_collect(ctx: zmq.Context, address: str, bodies: list[list[bytes]], timeout_s: float = 120.0
                      ) -> dict[str, Any]:
    sock = dealer(ctx, address)
    try:
        for body in bodies:
            sock.send_multipart(body)
        replies = receive(sock, len(bodies), timeout_s)
    finally:
        sock.close()
    codes: dict[str, int] = {}
    for r in replies:
        code = r.get("code", "ok") if r.get("status") == "error" else "ok"
        codes[code] = codes.get(code, 0) + 1
    return {"replies": len(replies), "codes": codes, "messages": [r.get("message", "") for r in replies][:3]}


def heavy_images(ctx: zmq.Context, address: str, messages: int = 3) -> dict[str, Any]:
    """The most decoding one request may ask for: two 4096x4096 PNGs (~0.5 s here), 3 times."""
    png = heavy_png()
    msg = {"cmd": "predict", "session": "attacker-heavy", "images": dict.fromkeys(CAMERAS[:2], png),
           "state": np.zeros(10, np.float32)}
    return _send_and_collect(ctx, address, [[packb(msg)]] * messages)


def decoded_pixels(ctx: zmq.Context, address: str) -> dict[str, Any]:
    """Seven 4096x4096 PNGs in one request (350 MB once decoded)."""
    png = heavy_png()
    msg = {"cmd": "predict", "session": "attacker-pixels", "images": dict.fromkeys(CAMERAS, png),
           "tactile": dict.fromkeys(VIEWS, png), "state": np.zeros(10, np.float32)}
    return _send_and_collect(ctx, address, [[packb(msg)]] * 2)


def jpeg_scans(ctx: zmq.Context, address: str) -> dict[str, Any]:
    msg = {"cmd": "predict", "session": "attacker-jpeg", "images": {"base_0_rgb": jpeg_with_empty_scans()},
           "state": np.zeros(10, np.float32)}
    return _send_and_collect(ctx, address, [[packb(msg)]] * 3)


def png_idat(ctx: zmq.Context, address: str) -> dict[str, Any]:
    msg = {"cmd": "predict", "session": "attacker-png", "images": {"base_0_rgb": png_with_idat()},
           "state": np.zeros(10, np.float32)}
    return _send_and_collect(ctx, address, [[packb(msg)]] * 5)


def nils(ctx: zmq.Context, address: str) -> dict[str, Any]:
    return _send_and_collect(ctx, address, [[nil_lists(57, "junk")], [nil_lists(57, "images")]])


def nested_lists(ctx: zmq.Context, address: str) -> dict[str, Any]:
    return _send_and_collect(ctx, address, [[nested_list_image()]])


def million_frames(ctx: zmq.Context, address: str) -> dict[str, Any]:
    return _send_and_collect(ctx, address, [[packb({"cmd": "ping"}), *([b""] * 1_000_000)]])


def reset_flood(ctx: zmq.Context, address: str, resets: int = 20_000) -> dict[str, Any]:
    """One predict, then `resets` resets of one session, replies read only at the end."""
    rng = np.random.default_rng(0)
    predict = {"cmd": "predict", "session": "flood", "images": {"base_0_rgb": rng.integers(
        0, 255, (64, 64, 3), dtype=np.uint8)}, "state": np.zeros(10, np.float32)}
    resets_ = [[packb({"cmd": "reset", "session": "flood", "id": i})] for i in range(resets)]
    bodies = [[packb(predict)], *resets_]
    return _send_and_collect(ctx, address, bodies, timeout_s=300.0)


def predict_flood(ctx: zmq.Context, address: str, predicts: int = 2_000) -> dict[str, Any]:
    rng = np.random.default_rng(1)
    image = {"base_0_rgb": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)}
    bodies = [[packb({"cmd": "predict", "session": f"pf{i % 50}", "id": i, "images": image,
                      "state": np.zeros(10, np.float32)})] for i in range(predicts)]
    return _send_and_collect(ctx, address, bodies, timeout_s=300.0)


def pipelined_order(ctx: zmq.Context, address: str, rounds: int = 5) -> dict[str, Any]:
    """predict then reset (and more) pipelined on one DEALER: do the replies keep that order?"""
    rng = np.random.default_rng(2)
    sock = dealer(ctx, address)
    in_order = 0
    try:
        for r in range(rounds):
            sent = [{"cmd": "predict", "session": "po", "id": f"{r}-0", "state": np.zeros(10, np.float32),
                     "images": {"base_0_rgb": rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)}},
                    {"cmd": "reset", "session": "po", "id": f"{r}-1"},
                    {"cmd": "ping", "id": f"{r}-2"},
                    {"cmd": "predict", "session": "po-b", "id": f"{r}-3", "state": np.zeros(10, np.float32)},
                    {"cmd": "close", "session": "po", "id": f"{r}-4"}]
            for m in sent:
                sock.send(packb(m))
            ids = [reply.get("id") for reply in receive(sock, len(sent))]
            in_order += ids == [m["id"] for m in sent]
    finally:
        sock.close()
    return {"rounds": rounds, "in_order": in_order}


def implicit_session(ctx: zmq.Context, address: str) -> dict[str, Any]:
    victim = dealer(ctx, address, identity=b"victim-1")
    try:
        victim.send(packb({"cmd": "reset"}))
        name = receive(victim, 1)[0]["session"]
    finally:
        victim.close()
    return _send_and_collect(ctx, address, [[packb({"cmd": "reset", "session": name})]])


def exif(ctx: zmq.Context, address: str) -> dict[str, Any]:
    return _send_and_collect(ctx, address, [[packb({"cmd": "predict", "session": "attacker-exif",
                                                    "images": {"base_0_rgb": exif_rotated_jpeg()},
                                                    "state": np.zeros(10, np.float32)})]])


def zmtp_unfinished_multipart(ctx: zmq.Context, address: str, mib: int = 256) -> dict[str, Any]:
    """A raw ZMTP peer streaming 2 MiB frames of a multipart message it never finishes."""
    host, port = address.removeprefix("tcp://").rsplit(":", 1)
    conn = socket.create_connection((host, int(port)), timeout=10)
    sent = 0
    try:
        conn.sendall(zmtp_greeting())
        conn.recv(64)
        frame = b"\x03" + struct.pack(">Q", 2 << 20) + bytes(2 << 20)  # long frame, MORE flag
        for _ in range(mib // 2):
            conn.sendall(frame)
            sent += 2
    except OSError as exc:
        return {"sent_mib": sent, "stopped": f"{type(exc).__name__}: {exc}"}
    finally:
        conn.close()
    return {"sent_mib": sent, "stopped": None}


def long_keys(ctx: zmq.Context, address: str) -> dict[str, Any]:
    """Two 1.2 MiB predicts whose camera map holds one 1 MiB key over 200,000 empty lists (a path
    string per item would cost seconds each), and one with 256 KiB keys nested three deep."""
    key = "k" * (1 << 20)
    flat = {"cmd": "predict", "session": "attacker-keys", "state": [0.0], "images": {key: [[]] * 200_000}}
    k = "n" * (1 << 18)
    nested = {"cmd": "predict", "session": "attacker-keys", "state": [0.0],
              "images": {k: {k + "a": {k + "b": [[]] * 200_000}}}}
    return _send_and_collect(ctx, address, [[packb(flat)], [packb(flat)], [packb(nested)]])


def session_fill(ctx: zmq.Context, address: str, sessions: int = 64) -> dict[str, Any]:
    """One connection resets `sessions` sessions of its own naming (1.5 KB in all), then closes them."""
    resets = [[packb({"cmd": "reset", "session": f"fill{i}"})] for i in range(sessions)]
    seen = _send_and_collect(ctx, address, resets)
    closes = [[packb({"cmd": "close", "session": f"fill{i}"})] for i in range(sessions)]
    _send_and_collect(ctx, address, closes)
    return seen


def costly_connections(ctx: zmq.Context, address: str, connections: int = 16, pipelined: int = 16
                       ) -> dict[str, Any]:
    """`connections` connections, each pipelining `pipelined` predicts of one 4096x4096 PNG (the most
    decoding a camera may ask for): the readers' fairness decides how long a bystander waits."""
    png = heavy_png()
    msg = packb({"cmd": "predict", "session": "attacker-costly", "images": {CAMERAS[0]: png},
                 "state": np.zeros(10, np.float32)})
    socks = [dealer(ctx, address) for _ in range(connections)]
    codes: dict[str, int] = {}
    try:
        for sock in socks:
            for _ in range(pipelined):
                sock.send(msg)
        for sock in socks:
            for r in receive(sock, pipelined, timeout_s=600.0):
                code = r.get("code", "ok") if r.get("status") == "error" else "ok"
                codes[code] = codes.get(code, 0) + 1
    finally:
        for sock in socks:
            sock.close()
    return {"replies": sum(codes.values()), "codes": codes}


def idle_connections(ctx: zmq.Context, address: str, count: int = 64, hold_s: float = 3.0) -> dict[str, Any]:
    """`count` TCP connections that never say a word, held open for `hold_s`."""
    host, port = address.removeprefix("tcp://").rsplit(":", 1)
    conns = []
    try:
        for _ in range(count):
            conns.append(socket.create_connection((host, int(port)), timeout=10))
        time.sleep(hold_s)
        closed = 0
        for conn in conns:
            conn.setblocking(False)
            try:
                while conn.recv(1 << 16):  # the server's greeting, then the end (or nothing yet)
                    pass
                closed += 1
            except BlockingIOError:
                pass
            except OSError:
                closed += 1
        return {"opened": len(conns), "closed_by_server": closed}
    finally:
        for conn in conns:
            conn.close()


def slowloris(ctx: zmq.Context, address: str, timeout_s: float = 120.0) -> dict[str, Any]:
    """A raw ZMTP peer that starts a 100 MB frame and trickles it a byte a second: how long until
    the server closes it (None: not within `timeout_s`)."""
    host, port = address.removeprefix("tcp://").rsplit(":", 1)
    conn = socket.create_connection((host, int(port)), timeout=10)
    started = time.monotonic()
    try:
        conn.sendall(zmtp_greeting())
        conn.recv(64)
        conn.sendall(b"\x02" + struct.pack(">Q", 100 << 20) + bytes(1 << 16))
        while time.monotonic() - started < timeout_s:
            try:
                conn.sendall(b"\x00")
                conn.settimeout(1.0)
                while True:  # heartbeats and the like: read until it closes or goes quiet
                    if conn.recv(1 << 16) == b"":
                        return {"closed_after_s": round(time.monotonic() - started, 1)}
            except TimeoutError:
                continue
            except OSError:
                return {"closed_after_s": round(time.monotonic() - started, 1)}
        return {"closed_after_s": None}
    finally:
        conn.close()


ATTACKS = [
    Attack("heavy-images", "3 predicts of two valid 4096x4096 PNGs each (the most one request may decode)",
           heavy_images),
    Attack("decoded-pixels", "7 valid 4096x4096 PNGs in one predict (350 MB decoded), twice", decoded_pixels),
    Attack("jpeg-scans", "a 4096x4096 progressive JPEG with 20,000 empty scans, 3 times", jpeg_scans),
    Attack("png-idat", "a 16x16 PNG followed by 1 MiB of IDAT, 5 times", png_idat),
    Attack("nil-lists", "57 MiB of msgpack nils in maximum-length lists (unknown field; images)", nils),
    Attack("nested-list-image", "a reference-format image of 2000x2000x3 nested lists", nested_lists),
    Attack("million-frames", "one message of 1,000,000 empty frames", million_frames),
    Attack("reset-flood", "one predict, then 20,000 resets of one session, replies unread", reset_flood),
    Attack("predict-flood", "2,000 predicts pipelined from one connection, replies unread", predict_flood),
    Attack("pipelined-order", "predict, reset, ping, predict, close pipelined on one DEALER, 5 times",
           pipelined_order),
    Attack("implicit-session", "reset of another connection's implicit session zmq:<id>", implicit_session),
    Attack("exif", "a 64x48 JPEG with EXIF orientation 6", exif),
    Attack("zmtp-multipart", "a raw ZMTP peer streaming 2 MiB frames of one unfinished multipart message "
           "(256 MiB)", zmtp_unfinished_multipart),
    Attack("long-keys", "two 1.2 MiB predicts of 200,000 empty lists under a 1 MiB key, one with 256 KiB "
           "keys three deep", long_keys),
    Attack("session-fill", "one connection resets 64 sessions of its own naming", session_fill),
    Attack("costly-connections", "16 connections pipelining 16 predicts of a 4096x4096 PNG each",
           costly_connections),
    Attack("idle-connections", "64 TCP connections that never say a word (server: --max-connections 16)",
           idle_connections),
    Attack("slowloris", "a ZMTP peer trickling one 100 MB frame a byte a second (--idle-timeout-s 3)",
           slowloris),
]


BY_NAME = {a.name: a for a in ATTACKS}


def answered_as(seen: dict[str, Any], codes: dict[str, int], says: str | tuple[str, ...] | None) -> bool:
    """The attacker's replies counted `codes`, and the first one's message holds `says` (one of
    them, for a request refused by whichever bound it meets first; None: any message)."""
    message = seen["messages"][0] if seen["messages"] else ""
    expected = (says,) if isinstance(says, str) else says
    return seen["codes"] == codes and (expected is None or any(s in message for s in expected))
