"""Cost of inspection: predict with the probe vs without, and throughput with Rerun logging on vs off.

    python benchmarks/bench_probe.py [--preset tiny] [--requests 100]

1. One server; requests alternate between probe and no probe (same session, standard payload,
   fixed noise), so both see the same machine state. Compared: the server's infer_ms.
2. The same load (one client, back to back) against a server without and one with
   `--rerun save:DIR`: requests/s and round-trip latency.
Prints median / p99 and the ratios of medians.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import figures, standard_predict, start_server
from client.local_server import call


def probe_cost(preset: str, requests: int) -> None:
    msg = standard_predict("probe")
    msg["noise"] = np.random.default_rng(0).standard_normal((50, 32)).astype(np.float32)
    plain, probed = [], []
    with start_server("--preset", preset, "--batch-wait-ms", "0", "--log-interval-s", "3600") as server:
        call(server.address, {"cmd": "reset", "session": "probe"})
        for i in range(requests + 5):
            for probe, out in ((False, plain), (True, probed)):
                reply = call(server.address, {**msg, "probe": probe}, timeout_s=600)
                if i >= 5:
                    out.append(reply["timing"]["infer_ms"])
    print(f"[{preset}] infer_ms without probe  {figures(plain)}")
    print(f"[{preset}] infer_ms with probe     {figures(probed)}")
    print(f"[{preset}] probe / plain (medians): {np.median(probed) / np.median(plain):.2f}x")


def logging_cost(preset: str, requests: int) -> None:
    msg = standard_predict("logged")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, extra in (("logging off", []), ("logging on", ["--rerun", f"save:{tmp}"])):
            with start_server("--preset", preset, "--batch-wait-ms", "0", "--log-interval-s", "3600",
                              *extra) as server:
                call(server.address, {"cmd": "reset", "session": "logged"})
                for _ in range(5):
                    call(server.address, msg, timeout_s=600)
                latencies = []
                started = time.perf_counter()
                for _ in range(requests):
                    t0 = time.perf_counter()
                    call(server.address, msg, timeout_s=600)
                    latencies.append((time.perf_counter() - t0) * 1e3)
                rps = requests / (time.perf_counter() - started)
                info = call(server.address, {"cmd": "info"})
            results[label] = rps
            dropped = info.get("rerun", {}).get("dropped", "-")
            print(f"[{preset}] {label:12s} {rps:6.2f} req/s  round trip {figures(latencies)}  "
                  f"dropped {dropped}")
    print(f"[{preset}] throughput on / off: {results['logging on'] / results['logging off']:.2f}x")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--requests", type=int, default=100)
    args = parser.parse_args()
    probe_cost(args.preset, args.requests)
    logging_cost(args.preset, args.requests)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
