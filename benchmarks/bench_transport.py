"""Transport cost of a predict against the floor: a raw ZeroMQ echo of the same bytes.

    python benchmarks/bench_transport.py [--requests 200]

The standard payload: 3 cameras and 4 tactile views at 224x224x3 uint8, a 32-d state, a prompt
(about 1.05 MB). Both sides run as separate processes on loopback, one request at a time.

  ours   = client encode + round trip + client decode, minus the server's own compute
           (preprocess_ms + infer_ms): what the wire format and the server's plumbing cost,
           the hand-over to the inference thread included.
  floor  = a bare ROUTER process that receives the same request bytes and answers with the same
           reply bytes our server sends (no encode, no decode, no validation).
Prints median / p99 / mean of each and the ratio of medians.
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
from client.codec import packb, unpackb


def echo_server(address_file: str, reply_file: str) -> None:
    """Bare ROUTER: answer every request with the reply bytes, in the envelope it came in."""
    reply = Path(reply_file).read_bytes()
    ctx = zmq.Context()
    sock = ctx.socket(zmq.ROUTER)
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    Path(address_file).write_text(f"tcp://127.0.0.1:{port}")
    while True:
        frames = sock.recv_multipart(copy=False)
        if frames[-1].bytes == b"stop":
            break
        sock.send_multipart([*frames[:-1], reply], copy=False)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--echo-server", nargs=2, metavar=("ADDRESS_FILE", "REPLY_FILE"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo_server:
        echo_server(*args.echo_server)
        return 0

    msg = standard_predict("transport")
    request_bytes = packb(msg)
    ctx = zmq.Context.instance()

    server = start_server("--preset", "tiny", "--batch-wait-ms", "0", "--log-interval-s", "3600")
    try:
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.address)
        sock.send(packb({"cmd": "reset", "session": "transport"}))
        sock.recv()
        ours, compute, reply_bytes = [], [], b""
        for i in range(args.warmup + args.requests):
            t0 = time.perf_counter()
            sock.send(packb(msg), copy=False)
            reply_bytes = sock.recv()
            reply = unpackb(reply_bytes)
            rt = (time.perf_counter() - t0) * 1e3
            timing = reply["timing"]
            server_compute = timing["preprocess_ms"] + timing["infer_ms"]
            if i >= args.warmup:
                ours.append(rt - server_compute)
                compute.append(server_compute)
        sock.close()
    finally:
        server.stop()

    tmp = Path(f"/tmp/n0-bench-transport-{time.time_ns()}")
    tmp.mkdir()
    (tmp / "reply").write_bytes(reply_bytes)
    echo = subprocess.Popen([sys.executable, __file__, "--echo-server", str(tmp / "address"),
                             str(tmp / "reply")])
    try:
        while not (tmp / "address").exists() or not (tmp / "address").read_text():
            time.sleep(0.05)
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect((tmp / "address").read_text())
        floor = []
        for i in range(args.warmup + args.requests):
            t0 = time.perf_counter()
            sock.send(request_bytes, copy=False)
            sock.recv(copy=False)
            if i >= args.warmup:
                floor.append((time.perf_counter() - t0) * 1e3)
        sock.send(b"stop")
        sock.close()
    finally:
        echo.wait(10)

    print(f"payload: request {len(request_bytes) / 1e6:.2f} MB, reply {len(reply_bytes) / 1e3:.1f} kB, "
          f"{args.requests} requests each")
    print(f"ours (transport + codec + plumbing) ms  {figures(ours)}")
    print(f"floor (raw ZeroMQ echo) ms             {figures(floor)}")
    print(f"server compute (excluded) ms           {figures(compute)}")
    print(f"ratio of medians ours / floor: {np.median(ours) / np.median(floor):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
