"""Hostile peers against a live `n0-serve`: the attack table, then a long random fuzz run.

    python benchmarks/fuzz_server.py --cases 100000           # both parts
    python benchmarks/fuzz_server.py --cases 0                # the attack table only
    python benchmarks/fuzz_server.py --skip-attacks           # the fuzz run only
    python benchmarks/fuzz_server.py --fairness-only          # N costly connections, a bystander

The attack table (tests/attacks.py, the table of docs/security.md): each attack runs from its own
connection while a bystander session pings every 10 ms and predicts back to back with fixed noise.
Per attack it prints the longest bystander ping and how much longer that is than the unattacked
median ping, the bystander's median predict round trip against the unattacked one (ratio),
whether the bystander was ever refused, the server's RSS high-water mark above its level before
the attack, the largest difference of the bystander's actions from the unattacked ones, and what
the attacker was answered. A second server with `--rerun save:DIR` takes the Rerun attacks:
colliding session names, 200 sessions opened and closed (threads and RSS), closes pipelined
behind predicts (complete files, no orphans).

The fuzz run: `n0-serve --preset tiny` on loopback, a well-behaved session records its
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
from tests.attacks import ATTACKS, Bystander, dealer, receive, reset_peak_rss, rss_mb
from tests.fuzzing import hostile_messages, valid_predict


def attack_table() -> None:
    # Connection bounds low enough for the idle-connections and slowloris attacks to meet them.
    server = start_server("--preset", "tiny", "--log-interval-s", "3600", "--max-connections", "32",
                          "--idle-timeout-s", "3")
    ctx = zmq.Context.instance()
    pid = server.proc.pid
    try:
        bystander = unattacked(ctx, server.address)
        base_ping, base_predict = np.median(bystander.pings), np.median(bystander.predicts)
        print(f"n0-serve --preset tiny, pid {pid}; unattacked bystander: ping median {base_ping * 1e3:.2f} "
              "ms "
              f"(max {max(bystander.pings) * 1e3:.1f} ms), predict median {base_predict * 1e3:.1f} ms, "
              f"RSS {rss_mb(pid):.0f} MB")
        print(f"{'attack':18s} {'ping max':>9s} {'stall':>8s} {'predict':>8s} {'refused':>8s} "
              f"{'RSS peak':>9s} {'actions':>9s}  attacker saw")
        for attack in ATTACKS:
            before = rss_mb(pid)
            peak_reset = reset_peak_rss(pid)
            bystander.start()
            started = time.perf_counter()
            seen = attack.run(ctx, server.address)
            time.sleep(0.5)  # the bystander keeps going while the server finishes the attack's work
            bystander.stop()
            took = time.perf_counter() - started
            peak = rss_mb(pid, "VmHWM") if peak_reset else max(before, rss_mb(pid))
            ping_max = max(bystander.pings)
            ratio = np.median(bystander.predicts) / base_predict if bystander.predicts else float("nan")
            diff = "identical" if bystander.actions_changed == 0 else f"{bystander.max_action_diff:.0e}"
            refused = f"yes {len(bystander.refused)}" if bystander.refused else "no"
            print(f"{attack.name:18s} {ping_max * 1e3:7.1f}ms {(ping_max - base_ping) * 1e3:6.1f}ms "
                  f"{ratio:7.2f}x {refused:>8s} "
                  f"{peak - before:+7.0f}MB {diff:>9s}  {_seen(seen)} ({took:.1f} s)")
            if not server.alive():
                raise SystemExit(f"FAIL: the server died under {attack.name}")
        print("actions: 'identical', or the largest |difference| (a batch-mate changes the kernels' "
              "rounding)")
        fairness(ctx, server.address, bystander, base_predict)
    finally:
        server.kill()
    rerun_attacks()


def fairness(ctx: zmq.Context, address: str, bystander: Bystander, base_predict: float) -> None:
    """The bystander's predict round trip while N connections pipeline 16 costly predicts each."""
    from tests.attacks import costly_connections

    print("\nfair readers: N connections x 16 predicts of a 4096x4096 PNG; bystander predict round trip")
    print(f"{'N':>3s} {'median':>9s} {'p99':>9s} {'ratio':>7s}  attacker saw")
    for n in (1, 4, 16):
        bystander.start()
        seen = costly_connections(ctx, address, connections=n)
        bystander.stop()
        rtt = np.asarray(bystander.predicts)
        median, p99 = np.median(rtt), np.percentile(rtt, 99)
        print(f"{n:3d} {median * 1e3:7.1f}ms {p99 * 1e3:7.1f}ms {median / base_predict:6.2f}x  {_seen(seen)}")


def _seen(seen: dict) -> str:
    if "codes" in seen:
        return ", ".join(f"{k} {v}" for k, v in sorted(seen["codes"].items()))
    return ", ".join(f"{k} {v}" for k, v in seen.items())


def rerun_attacks() -> None:
    import tempfile

    from tests.rrd import read_rrd

    out = Path(tempfile.mkdtemp(prefix="n0-fuzz-rerun-"))
    server = start_server("--preset", "tiny", "--log-interval-s", "3600", "--rerun", f"save:{out}")
    ctx = zmq.Context.instance()
    pid = server.proc.pid
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
    predict = {"cmd": "predict", "images": {"base_0_rgb": image}, "state": np.zeros(10, np.float32)}
    sock = dealer(ctx, server.address)
    try:
        names = ["cell/1", "cell_1", "arm.1", "arm", "x" * 100 + "a", "x" * 100 + "b"]
        for name in names:
            sock.send(packb({**predict, "session": name}))
        receive(sock, len(names))
        sock.send(packb({"cmd": "close", "session": "arm"}))
        sock.send(packb({**predict, "session": "arm"}))
        receive(sock, 2)

        def threads() -> int:
            return len(list(Path(f"/proc/{pid}/task").iterdir()))

        def open_and_close(prefix: str, count: int) -> None:
            for start in range(0, count, 8):  # 8 at a time: within the per-connection limits
                names_ = [f"{prefix}{i}" for i in range(start, min(count, start + 8))]
                for name in names_:
                    sock.send(packb({**predict, "session": name}))
                    sock.send(packb({"cmd": "close", "session": name}))
                replies = receive(sock, 2 * len(names_), timeout_s=300)
                if any(r["status"] != "ok" for r in replies):
                    raise SystemExit(f"FAIL: {[r for r in replies if r['status'] != 'ok'][:2]}")

        open_and_close("warm", 20)  # warm-up: the logger's first streams
        time.sleep(1.0)
        t0, m0 = threads(), rss_mb(pid)
        open_and_close("s", 200)
        time.sleep(2.0)
        t1, m1 = threads(), rss_mb(pid)
        for episode in range(3):  # closes pipelined behind predicts
            for step in range(3):
                sock.send(packb({**predict, "session": "ep", "id": f"{episode}.{step}"}))
            sock.send(packb({"cmd": "close", "session": "ep"}))
        receive(sock, 12)
    finally:
        sock.close()
        server.stop()
    files = sorted(out.glob("*.rrd"))
    unreadable = []
    for path in files:
        try:
            read_rrd(path)
        except Exception as exc:  # a file another session wrote over, or left without a footer
            unreadable.append(f"{path.name}: {type(exc).__name__}")
    episodes = sorted(p.name for p in files if p.name.startswith("ep"))
    steps = [sorted(read_rrd(out / name).get("/state", {})) for name in episodes]
    print(f"rerun save: {len(files)} files for {len(names) + 1 + 20 + 200 + 3} recordings, "
          f"{len(unreadable)} unreadable {unreadable[:3]}")
    print(f"rerun save: 200 sessions opened and closed: {t1 - t0:+d} threads, {m1 - m0:+.1f} MB RSS")
    print(f"rerun save: closes pipelined behind predicts: files {episodes}, steps {steps}")


def unattacked(ctx: zmq.Context, address: str) -> Bystander:
    """A calibrated bystander and its figures with nothing else going on (3 s), in the same process."""
    bystander = Bystander(ctx, address)
    bystander.calibrate()
    bystander.start()
    time.sleep(3.0)
    bystander.stop()
    return bystander


def fairness_only() -> None:
    server = start_server("--preset", "tiny", "--log-interval-s", "3600")
    ctx = zmq.Context.instance()
    try:
        bystander = unattacked(ctx, server.address)
        fairness(ctx, server.address, bystander, float(np.median(bystander.predicts)))
    finally:
        server.kill()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=100_000)
    parser.add_argument("--check-every", type=int, default=5_000)
    parser.add_argument("--timeout-s", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-attacks", action="store_true", help="only the random fuzz run")
    parser.add_argument("--fairness-only", action="store_true",
                        help="only the fair-readers figures (N costly connections beside a bystander)")
    args = parser.parse_args()
    if args.fairness_only:
        fairness_only()
        return 0
    if not args.skip_attacks:
        attack_table()
    if args.cases <= 0:
        return 0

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
