"""Long fuzz run against a live `n0-serve`: hostile requests, a bystander session, memory over time.

    python benchmarks/fuzz_server.py --cases 100000

Starts `n0-serve --preset tiny` on loopback, resets a well-behaved session and records its
actions for fixed noise, then sends `--cases` hostile requests (random bytes, mutations of a
valid predict, forged arrays and pickles, wrong types in every field, unknown commands, broken
multipart messages: missing, repeated, extra or truncated array frames, forged frame references) from a
second socket, one at a time, checking that each gets exactly one well-formed reply. Every
`--check-every` cases the bystander asks again and must get identical actions. Prints the
rate, the error codes seen and the server's RSS at the start, middle and end.
"""

from __future__ import annotations

import argparse
import collections
import random
import sys
import time
from pathlib import Path

import numpy as np
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from client.codec import packb, unpack_body
from client.local_server import start_server
from tests.fuzzing import hostile_messages, valid_predict


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=100_000)
    parser.add_argument("--check-every", type=int, default=5_000)
    parser.add_argument("--timeout-s", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    server = start_server("--preset", "tiny", "--log-interval-s", "3600")
    ctx = zmq.Context.instance()
    good, hostile = ctx.socket(zmq.DEALER), ctx.socket(zmq.DEALER)
    for sock in (good, hostile):
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.address)

    def ask(sock: zmq.Socket, body: bytes | list[bytes]) -> dict:
        sock.send_multipart([body] if isinstance(body, bytes) else body)
        if not sock.poll(int(args.timeout_s * 1000)):
            raise SystemExit(f"FAIL: no reply within {args.timeout_s} s")
        replies = [sock.recv_multipart()]
        while sock.poll(0):  # exactly one reply per request
            replies.append(sock.recv_multipart())
        if len(replies) != 1:
            raise SystemExit(f"FAIL: {len(replies)} replies to one request")
        frames = replies[0]
        if len(frames) > 1 and frames[0] == b"":  # a body opening with an empty frame reads as a REQ envelope
            frames = frames[1:]
        reply = unpack_body(frames)
        if not isinstance(reply, dict) or reply.get("status") not in ("ok", "error"):
            raise SystemExit(f"FAIL: malformed reply {reply!r}")
        return reply

    try:
        bystander = valid_predict(np.random.default_rng(args.seed), session="bystander", noise=True)
        ask(good, packb({"cmd": "reset", "session": "bystander"}))
        ask(good, packb(bystander))
        expected = ask(good, packb(bystander))["actions"]
        rss = [("start", 0, rss_mb(server.proc.pid))]
        codes: collections.Counter[str] = collections.Counter()
        started = time.perf_counter()
        gen = hostile_messages(random.Random(args.seed), np.random.default_rng(args.seed + 1), n=args.cases)
        for i, body in enumerate(gen, 1):
            reply = ask(hostile, body)
            codes[reply.get("code", "ok")] += 1
            if reply.get("code") == "internal":  # hostile input must be refused, never reach a bug
                raise SystemExit(f"FAIL: case {i} got an internal error: {reply.get('message')}")
            if i % args.check_every == 0:
                again = ask(good, packb(bystander))
                if not np.array_equal(again["actions"], expected) or again["implicit_reset"]:
                    raise SystemExit(f"FAIL: bystander actions changed after {i} hostile cases")
                rss.append(("after", i, rss_mb(server.proc.pid)))
        elapsed = time.perf_counter() - started
        if not server.alive():
            raise SystemExit("FAIL: server died")
    finally:
        server.kill()
    print(f"hostile cases: {args.cases}, all answered once and well formed, in {elapsed:.1f} s "
          f"({args.cases / elapsed:.0f} cases/s)")
    print("replies: " + ", ".join(f"{k} {v}" for k, v in codes.most_common()))
    print("bystander: actions identical at every check")
    first_after = rss[1][2] if len(rss) > 1 else rss[0][2]
    print("server RSS MB: " + ", ".join(f"{int(n)}: {mb:.0f}" for _, n, mb in rss[:: max(1, len(rss) // 8)]))
    print(f"RSS growth from the first check to the end: {100 * (rss[-1][2] / first_after - 1):+.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
