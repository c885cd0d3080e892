"""Load on one `n0-serve`: N concurrent robot clients, throughput, latency and achieved batches.

    python benchmarks/bench_load.py --preset tiny --clients 1 2 4 8 16 --seconds 20
    python benchmarks/bench_load.py --preset mid --clients 1 2 4 8 --seconds 60
    python benchmarks/bench_load.py --preset tiny --soak-minutes 10 --clients 8

Each client is a thread with its own DEALER socket and session, sending the standard payload
(3 cameras + 4 tactile views at 224x224, 32-d state, prompt) as fast as replies come back. For
every client count, one fresh measurement window on the same server: requests/s, round-trip
p50/p99, and the batch sizes the server reports. Throughput is also given as a ratio to the
one-client figure measured in the same run. The soak mode runs one client count for the given
minutes and prints the server's RSS every minute (growth from the first minute to the end).
"""

from __future__ import annotations

import argparse
import collections
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import standard_predict, start_server
from benchmarks.fuzz_server import rss_mb
from client.codec import packb, unpackb


def run_clients(address: str, clients: int, seconds: float, tag: str) -> dict:
    """`clients` threads for `seconds`; returns latencies, batch sizes and the request count."""
    ctx = zmq.Context.instance()
    stop_at = time.perf_counter() + seconds
    lock = threading.Lock()
    latencies: list[float] = []
    batches: collections.Counter[int] = collections.Counter()
    errors: list[str] = []

    def client(k: int) -> None:
        session = f"{tag}-{k}"
        body = packb(standard_predict(session, seed=k))
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(address)
        sock.send(packb({"cmd": "reset", "session": session}))
        sock.recv()
        mine, my_batches = [], collections.Counter()
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            sock.send(body, copy=False)
            if not sock.poll(120_000):
                errors.append(f"{session}: no reply in 120 s")
                break
            reply = unpackb(sock.recv())
            if reply.get("status") != "ok":
                errors.append(f"{session}: {reply}")
                break
            mine.append((time.perf_counter() - t0) * 1e3)
            my_batches[int(reply.get("batch", 1))] += 1
        sock.close()
        with lock:
            latencies.extend(mine)
            batches.update(my_batches)

    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    started = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - started
    if errors:
        raise SystemExit("FAIL: " + "; ".join(errors[:3]))
    return {"clients": clients, "requests": len(latencies), "seconds": elapsed,
            "rps": len(latencies) / elapsed, "latencies": latencies, "batches": batches}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement window per client count")
    parser.add_argument("--max-batch", type=int, default=16)
    parser.add_argument("--batch-wait-ms", type=float, default=2.0)
    parser.add_argument("--soak-minutes", type=float, default=0.0)
    args = parser.parse_args()

    server = start_server("--preset", args.preset, "--max-batch", str(args.max_batch), "--batch-wait-ms",
                          str(args.batch_wait_ms), "--max-sessions", "256", "--log-interval-s", "3600")
    try:
        run_clients(server.address, 1, min(5.0, args.seconds), "warmup")
        if args.soak_minutes:
            clients = args.clients[0]
            rss = []
            for minute in range(int(np.ceil(args.soak_minutes))):
                # the same robots every minute, each starting a new episode (reset): a fleet at work
                r = run_clients(server.address, clients, 60.0, "soak")
                rss.append(rss_mb(server.proc.pid))
                lat = np.asarray(r["latencies"])
                print(f"minute {minute + 1}: {r['rps']:.1f} req/s, p50 {np.median(lat):.1f} ms, "
                      f"p99 {np.percentile(lat, 99):.1f} ms, server RSS {rss[-1]:.0f} MB", flush=True)
            print(f"soak: {clients} clients, {len(rss)} min; RSS growth from minute 1 to the end: "
                  f"{100 * (rss[-1] / rss[0] - 1):+.1f} %")
            return 0
        print(f"preset {args.preset}, --max-batch {args.max_batch}, --batch-wait-ms {args.batch_wait_ms}, "
              f"{args.seconds:.0f} s per row")
        print(f"{'clients':>7} {'req/s':>8} {'x 1 client':>10} {'p50 ms':>8} {'p99 ms':>8}  "
              "batch sizes (share)")
        base = None
        for n in args.clients:
            r = run_clients(server.address, n, args.seconds, f"c{n}")
            base = base or r["rps"]
            lat = np.asarray(r["latencies"])
            total = sum(r["batches"].values())
            shares = " ".join(f"{b}:{100 * c / total:.0f}%" for b, c in sorted(r["batches"].items()))
            print(f"{n:>7} {r['rps']:>8.2f} {r['rps'] / base:>10.2f} {np.median(lat):>8.1f} "
                  f"{np.percentile(lat, 99):>8.1f}  {shares}", flush=True)
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
