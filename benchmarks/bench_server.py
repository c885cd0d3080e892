"""Per-request cost of `n0-serve`: round trip, server total, inference, and the overhead around it.

    python benchmarks/bench_server.py                     # starts n0-serve --preset tiny itself
    python benchmarks/bench_server.py --checkpoint model/assets/grasp-tiny   # the bundled default
    python benchmarks/bench_server.py --address tcp://127.0.0.1:5556 --requests 200

Each request is a predict with a frame for every camera the model takes and for its first two
tactile views (224x224 RGB, raw arrays; the tiny preset: 3 cameras + 2 views) and a 10-d state,
sent from one DEALER and answered before the next is sent (no batching).
Printed per quantity: median, p99, mean, in milliseconds; first, the round trip of the very first
predict a freshly started server answers (its lazy initialization included).
  round_trip      client send -> reply decoded
  total           server: message received -> reply ready (timing.total_ms)
  infer           server: the forward pass (timing.infer_ms)
  server_overhead total - infer: decode, validation, preprocessing, queueing, reply assembly
  outside_infer   round_trip - infer: everything that is not the model, transport included
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import zmq

from client.codec import packb, unpackb
from client.local_server import start_server
from client.protocol import ModelSpec, check_reply, predict_request, reset_request


def request(sock: zmq.Socket, msg: dict, timeout_s: float = 120.0) -> dict:
    sock.send(packb(msg))
    if not sock.poll(int(timeout_s * 1000)):
        raise TimeoutError("no reply")
    return check_reply(unpackb(sock.recv()))


def stats(values: list[float]) -> str:
    a = np.asarray(values)
    return f"median {np.median(a):8.2f}  p99 {np.percentile(a, 99):8.2f}  mean {a.mean():8.2f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--address", help="an already running server; default: start n0-serve here")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--preset", default="tiny", help="preset of the server started here (default: tiny)")
    source.add_argument("--checkpoint", help="checkpoint directory of the server started here")
    p.add_argument("--requests", type=int, default=100)
    p.add_argument("--warmup", type=int, default=5)
    args = p.parse_args()

    server = None
    address = args.address
    if address is None:
        what = ("--checkpoint", args.checkpoint) if args.checkpoint else ("--preset", args.preset)
        server = start_server(*what, "--batch-wait-ms", "0", "--log-level", "WARNING")
        address = server.address
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(address)
    try:
        request(sock, {"cmd": "ping"})
        spec = ModelSpec.from_info(request(sock, {"cmd": "info"}))
        rng = np.random.default_rng(0)
        # Every camera the model takes and its first two tactile views (one gripper's pads).
        images = {cam: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for cam in spec.cameras}
        views = spec.tactile_views[:2]
        tactile = {v: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for v in views}
        state = rng.uniform(-1, 1, 10).astype(np.float32)
        request(sock, reset_request("bench"))
        rows: dict[str, list[float]] = {k: [] for k in ("round_trip", "total", "infer", "server_overhead",
                                                        "outside_infer")}
        first_ms = None
        for i in range(args.warmup + args.requests):
            msg = predict_request("bench", images=images, tactile=tactile, state=state)
            started = time.perf_counter()
            reply = request(sock, msg)
            round_trip = (time.perf_counter() - started) * 1000.0
            first_ms = round_trip if first_ms is None else first_ms
            if i < args.warmup:
                continue
            t = reply["timing"]
            rows["round_trip"].append(round_trip)
            rows["total"].append(t["total_ms"])
            rows["infer"].append(t["infer_ms"])
            rows["server_overhead"].append(t["total_ms"] - t["infer_ms"])
            rows["outside_infer"].append(round_trip - t["infer_ms"])
        print(f"n0-serve {spec.model} on {spec.device} ({spec.dtype}), {args.requests} sequential "
              f"predicts, {len(images)} cameras + {len(tactile)} tactile views at 224x224 (ms):")
        if server is not None:
            print(f"  {'first_predict':16s} {first_ms:8.2f}  (round trip, cold server)")
        for name, values in rows.items():
            print(f"  {name:16s} {stats(values)}")
    finally:
        sock.close()
        if server is not None:
            server.stop()


if __name__ == "__main__":
    main()
