"""Transport cost of a predict against the floor: a raw ZeroMQ echo of the same bytes.

    python benchmarks/bench_transport.py [--requests 200]

The standard payload: 3 cameras and 4 tactile views at 224x224x3 uint8, a 32-d state, a prompt
(about 1.05 MB). Both sides run as separate processes on loopback, one request at a time, in both
wire modes: "msgpack" (one msgpack frame) and "frames" (a msgpack header plus one zero-copy frame
per array, negotiated through `info`).

  ours   = client encode + round trip + client decode, minus the server's own compute
           (preprocess_ms + infer_ms): what the wire format and the server's plumbing cost,
           the hand-over to the inference thread included.
  floor  = a bare ROUTER process that receives the same request frames and answers with the same
           reply frames our server sends (no encode, no decode, no validation), per wire mode.
Prints median / p99 / mean of each, the ratios of medians, and where "ours" goes: client encode,
server decode + validation (`decode_ms`), the hand-over to the inference thread (`queue_ms`), the
rest inside the server's `total_ms`, the wire both ways plus the reply's way out (round trip
outside `total_ms`), client decode.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import figures, standard_predict, start_server
from client.codec import unpack_body
from client.protocol import WIRE_MODES, encode_body


def echo_server(address_file: str, reply_dir: str) -> None:
    """Bare ROUTER: answer every request with the saved reply frames, in the envelope it came in."""
    reply = [p.read_bytes() for p in sorted(Path(reply_dir).glob("frame.*"), key=lambda p: int(p.suffix[1:]))]
    ctx = zmq.Context()
    sock = ctx.socket(zmq.ROUTER)
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    Path(address_file).write_text(f"tcp://127.0.0.1:{port}")
    while True:
        frames = sock.recv_multipart(copy=False)
        if frames[-1].bytes == b"stop":
            break
        sock.send_multipart([frames[0], *reply], copy=False)


PARTS = ("client encode", "server decode + validate", "hand-over to the inference thread",
         "rest inside the server", "wire both ways + reply path", "client decode")


def measure_ours(address: str, wire: str, msg: dict, warmup: int, requests: int
                 ) -> tuple[list[float], list[float], list[bytes], np.ndarray]:
    """(transport ms, server compute ms, the last reply's frames, per-request PARTS in ms)."""
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(address)
    sock.send_multipart(encode_body({"cmd": "reset", "session": f"transport-{wire}"}))
    sock.recv_multipart()
    msg = {**msg, "session": f"transport-{wire}"}
    ours, compute, reply_frames, parts = [], [], [], []
    for i in range(warmup + requests):
        t0 = time.perf_counter()
        body = encode_body(msg, wire)
        t_encoded = time.perf_counter()
        sock.send_multipart(body, copy=False)
        frames = sock.recv_multipart(copy=False)
        t_received = time.perf_counter()
        reply = unpack_body(frames)
        t_decoded = time.perf_counter()
        rt = (t_decoded - t0) * 1e3
        assert reply["status"] == "ok", reply
        timing = reply["timing"]
        server_compute = timing["preprocess_ms"] + timing["infer_ms"]
        if i >= warmup:
            ours.append(rt - server_compute)
            compute.append(server_compute)
            inside = timing["total_ms"] - timing["decode_ms"] - timing["queue_ms"] - server_compute
            outside = (t_received - t_encoded) * 1e3 - timing["total_ms"]
            parts.append([(t_encoded - t0) * 1e3, timing["decode_ms"], timing["queue_ms"], inside, outside,
                          (t_decoded - t_received) * 1e3])
        reply_frames = [f.bytes for f in frames]
    sock.close()
    return ours, compute, reply_frames, np.asarray(parts)


def measure_floor(request: list, reply: list[bytes], warmup: int, requests: int) -> list[float]:
    tmp = Path(f"/tmp/n0-bench-transport-{time.time_ns()}")
    tmp.mkdir()
    for k, frame in enumerate(reply):
        (tmp / f"frame.{k}").write_bytes(frame)
    echo = subprocess.Popen([sys.executable, __file__, "--echo-server", str(tmp / "address"), str(tmp)])
    try:
        while not (tmp / "address").exists() or not (tmp / "address").read_text():
            time.sleep(0.05)
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect((tmp / "address").read_text())
        floor = []
        for i in range(warmup + requests):
            t0 = time.perf_counter()
            sock.send_multipart(request, copy=False)
            sock.recv_multipart(copy=False)
            if i >= warmup:
                floor.append((time.perf_counter() - t0) * 1e3)
        sock.send(b"stop")
        sock.close()
    finally:
        echo.wait(10)
    return floor


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--echo-server", nargs=2, metavar=("ADDRESS_FILE", "REPLY_DIR"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo_server:
        echo_server(*args.echo_server)
        return 0

    msg = standard_predict("transport")
    results = {}
    server = start_server("--preset", "tiny", "--batch-wait-ms", "0", "--log-interval-s", "3600")
    try:
        for wire in WIRE_MODES:
            results[wire] = measure_ours(server.address, wire, msg, args.warmup, args.requests)
    finally:
        server.stop()
    floors = {wire: measure_floor(encode_body({**msg, "session": f"transport-{wire}"}, wire),
                                  results[wire][2], args.warmup, args.requests) for wire in WIRE_MODES}

    for wire in WIRE_MODES:
        ours, compute, reply, parts = results[wire]
        request = encode_body(msg, wire)
        size = sum(memoryview(f).nbytes for f in request)
        print(f"[{wire}] request {size / 1e6:.2f} MB in {len(request)} frame(s), reply "
              f"{sum(len(f) for f in reply) / 1e3:.1f} kB in {len(reply)} frame(s), {args.requests} requests")
        print(f"  ours (transport + codec + plumbing) ms  {figures(ours)}")
        print(f"  floor (raw ZeroMQ echo) ms             {figures(floors[wire])}")
        print(f"  server compute (excluded) ms           {figures(compute)}")
        print(f"  ratio of medians ours / floor: {np.median(ours) / np.median(floors[wire]):.2f}x")
        print("  where ours goes (medians, ms): " + ", ".join(
            f"{name} {value:.3f}" for name, value in zip(PARTS, np.median(parts, axis=0), strict=True)))
    frames_ours, msgpack_ours = np.median(results["frames"][0]), np.median(results["msgpack"][0])
    print(f"frames vs msgpack, ours: {frames_ours / msgpack_ours:.2f}x; frames ours vs the msgpack floor: "
          f"{frames_ours / np.median(floors['msgpack']):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
