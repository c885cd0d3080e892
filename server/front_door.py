"""A ZeroMQ front door of an `n0-fleet`: protocol v1 (and the reference format) in, Ray Serve out.

One asyncio loop owns the ROUTER socket (`zmq.asyncio`). It reads each message frame by frame within
the transport's bounds (`server.transport`), numbers it among its connection's requests and starts
a task for it; the task decodes and validates it (on a reader thread unless it is small, one
message of a connection at a time), answers `ping` itself, and hands every other request to the
replica that holds its session, awaiting a Ray Serve handle call with `session_id` set to the
session's name, so Ray's consistent-hash router picks the same replica from any door. Requests of
one session go out one at a time, in arrival order; each connection's replies leave in the order its
requests came. A replica lost while it held a request is retried on the replica the router picks
next (which reads the session back from Redis), so every request gets exactly one reply.

Started by `n0-fleet` (one process per door): python -m server.front_door --ray-address HOST:PORT --bind ADDR
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import time
import uuid
from collections import deque
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import zmq
import zmq.asyncio

from client.cli import HelpFormatter
from client.codec import Limits
from client.protocol import (
    INTERNAL,
    NOT_READY,
    OVERLOADED,
    PROTOCOL_VERSION,
    TOO_LARGE,
    WIRE_MODES,
    ModelSpec,
    ProtocolError,
    bad_request,
    decode_message,
    encode_body,
    error_reply,
    ok_reply,
    parse_request,
    request_id_of,
    wire_of,
)
from server.fleet import APP_NAME, DEPLOYMENT, PLACEMENT, SessionLocks
from server.transport import INLINE_BYTES, RCVHWM, identity_session, receive_bounded, split_envelope

log = logging.getLogger(__name__)

REPLICA_ATTEMPTS = 6  # a request whose replica died is sent again this many times at most
RETRY_PAUSE_S = 0.5  # ... this long apart, while Ray notices the death and the ring changes


@dataclass
class _Connection:
    """One peer's replies, in the order its requests arrived, and what it has in flight."""

    replies: deque = field(default_factory=deque)  # futures of frames, in arrival order
    nbytes: int = 0
    reading: asyncio.Lock = field(default_factory=asyncio.Lock)  # one message of a peer decoded at a time


class FrontDoor:
    def __init__(self, handle: Any, spec: ModelSpec, bind: str, *, max_message_bytes: int,
                 max_pending_per_connection: int, max_queue_bytes: int, readers: int,
                 replicas: int, ctx: zmq.asyncio.Context | None = None) -> None:
        self.handle = handle
        self.spec = spec
        self.limits = Limits(max_message_bytes=max_message_bytes)
        self.max_pending = max_pending_per_connection
        self.max_queue_bytes = max_queue_bytes
        self.replicas = replicas
        self.ctx = ctx or zmq.asyncio.Context()
        self.router = self.ctx.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 1000)
        self.router.setsockopt(zmq.MAXMSGSIZE, 2 * max_message_bytes + (1 << 16))
        self.router.setsockopt(zmq.RCVHWM, RCVHWM)
        self.router.bind(bind)
        self.address = self.router.getsockopt_string(zmq.LAST_ENDPOINT)
        # The same socket, for the non-blocking reads and sends between awaits (no future each).
        self._sync = zmq.Socket.shadow(self.router.underlying)
        self._readers = ThreadPoolExecutor(readers, thread_name_prefix="reader")
        self._connections: dict[bytes, _Connection] = {}
        self._sessions = SessionLocks()
        self._nbytes = 0
        self._tasks: set[asyncio.Task] = set()
        self.retried = 0
        # Ray's exceptions, resolved once (Ray is loaded by the time a door is built, not at import).
        from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError
        from ray.serve.exceptions import BackPressureError

        self._replica_lost = (RayActorError, ActorDiedError, ActorUnavailableError)
        self._back_pressure = BackPressureError
        self._stop = asyncio.Event()

    def stop(self) -> None:
        self._stop.set()

    async def serve(self) -> None:
        log.info("front door on %s", self.address)
        try:
            while not self._stop.is_set():
                if not await self.router.poll(100, zmq.POLLIN):
                    continue
                for _ in range(64):  # bounded, so tasks waiting to send get the loop back
                    try:
                        frames = self._receive()
                    except zmq.Again:
                        break
                    if frames is not None:
                        self._admit(frames)
                await asyncio.sleep(0)
        finally:
            for task in list(self._tasks):
                task.cancel()
            self.router.close(linger=1000)

    # ---- in ----------------------------------------------------------------------------------
    def _receive(self) -> list[Any] | None:
        """One message, within the transport's bounds (`server.transport.receive_bounded`)."""
        frames, refusal = receive_bounded(self._sync, self.limits)
        if refusal is None:
            return frames
        self._send(refusal)
        return None

    def _admit(self, frames: list[Any]) -> None:
        envelope, body = split_envelope(frames)
        peer = envelope[0]
        nbytes = sum(len(f) for f in body)
        conn = self._connections.get(peer)
        outstanding = len(conn.replies) if conn is not None else 0
        refusal = None  # a message over max_message_bytes is answered too_large in its turn (_answer)
        if outstanding >= 2 * self.max_pending:
            refusal = (f"this connection has {outstanding} replies not yet sent (limit "
                       f"{2 * self.max_pending}); read them before sending more")
        elif nbytes <= self.limits.max_message_bytes and (
                self._nbytes + nbytes > self.max_queue_bytes or
                (conn is not None and conn.nbytes + nbytes > self.max_queue_bytes // 4)):
            refusal = (f"the front door holds {self._nbytes >> 20} MiB of requests (limit "
                       f"{self.max_queue_bytes >> 20} MiB, a quarter per connection)")
        if refusal is not None:
            self._send([*envelope, *encode_body(error_reply(OVERLOADED, refusal), wire_of(body))])
            return
        if conn is None:
            conn = self._connections[peer] = _Connection()
        slot: asyncio.Future = asyncio.get_running_loop().create_future()
        conn.replies.append(slot)
        conn.nbytes += nbytes
        self._nbytes += nbytes
        task = asyncio.ensure_future(self._answer(peer, conn, envelope, body, nbytes, slot))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # ---- one request ---------------------------------------------------------------------------
    async def _answer(self, peer: bytes, conn: _Connection, envelope: list[bytes], body: list[Any],
                      nbytes: int, slot: asyncio.Future) -> None:
        received = time.perf_counter()
        wire = wire_of(body)
        msg: Any = None
        try:
            if nbytes > self.limits.max_message_bytes:
                raise ProtocolError(TOO_LARGE, f"message is {nbytes} bytes (limit "
                                    f"{self.limits.max_message_bytes})")
            async with conn.reading:
                if nbytes <= INLINE_BYTES:
                    msg, request = self._decode(body)
                else:
                    msg, request = await asyncio.get_running_loop().run_in_executor(
                        self._readers, self._decode, body)
            self._release(conn, nbytes)
            nbytes = 0
            decode_ms = (time.perf_counter() - received) * 1000.0
            if request.cmd == "ping":
                reply = ok_reply(request.id, time=time.time())
            elif request.cmd == "info":
                reply = await self._info(request)
            else:
                reply = await self._forward(request.session or identity_session(peer), request, decode_ms)
                timing = reply.get("timing")
                if isinstance(timing, dict):  # the fleet's whole time, the hop to the replica included
                    timing["total_ms"] = (time.perf_counter() - received) * 1000.0
                    if "infer_time_ms" in reply:
                        reply["infer_time_ms"] = timing["total_ms"]
        except ProtocolError as exc:
            reply = exc.reply(request_id_of(msg))
        except Exception as exc:  # a bug must cost one reply, not the door
            log.exception("request failed")
            reply = error_reply(INTERNAL, f"{type(exc).__name__}: {exc}", request_id=request_id_of(msg))
        finally:
            if nbytes:
                self._release(conn, nbytes)
        try:
            out = [*envelope, *encode_body(reply, wire)]
        except (TypeError, ValueError) as exc:
            log.exception("cannot encode a reply")
            out = [*envelope, *encode_body(error_reply(INTERNAL, f"reply could not be encoded: {exc}"), wire)]
        slot.set_result(out)
        self._flush(peer, conn)

    def _decode(self, body: list[Any]) -> tuple[Any, Any]:
        if not body:
            raise bad_request("expected a message after the envelope, got no frames")
        msg = decode_message(body, self.limits)
        return msg, parse_request(msg, self.spec, self.limits)

    def _release(self, conn: _Connection, nbytes: int) -> None:
        conn.nbytes -= nbytes
        self._nbytes -= nbytes

    async def _forward(self, session: str, request: Any, decode_ms: float) -> dict[str, Any]:
        """The session's replica's reply; requests of one session go one at a time, in order."""
        async with self._sessions.hold(session):
            return await self._call(session, request, decode_ms)

    async def _call(self, session: str, request: Any, decode_ms: float) -> dict[str, Any]:
        for attempt in range(1, REPLICA_ATTEMPTS + 1):
            try:
                replica = self.handle.options(session_id=session)
                return await replica.handle.remote(session, request, decode_ms)
            except self._back_pressure:
                raise ProtocolError(OVERLOADED, "the session's replica holds as many requests as it may "
                                    "(--max-ongoing-requests); try again") from None
            except self._replica_lost as exc:
                if attempt == REPLICA_ATTEMPTS:
                    raise ProtocolError(NOT_READY, f"no replica could take the request after {attempt} "
                                        f"attempts ({type(exc).__name__}); try again") from None
                self.retried += 1
                log.warning("%s of session %r: its replica is gone (%s); sending it again (attempt %d)",
                            request.cmd, session, type(exc).__name__, attempt + 1)
                await asyncio.sleep(RETRY_PAUSE_S)
        raise AssertionError("unreachable")

    async def _info(self, request: Any) -> dict[str, Any]:
        """The model's `info` from a replica (the session's, when the request names one) and the fleet's."""
        session = request.session or f"info-{uuid.uuid4().hex}"
        replica = await self.handle.options(session_id=session).info.remote()
        states = await asyncio.get_running_loop().run_in_executor(None, replica_states)
        # Every replica's own description: random names land on every replica of the ring soon.
        asks = [self.handle.options(session_id=f"info-{uuid.uuid4().hex}").info.remote()
                for _ in range(4 * self.replicas)]
        probes = await asyncio.gather(*asks, return_exceptions=True)
        seen = {p["replica"]["id"]: {**p["replica"], "sessions": p["sessions"]}
                for p in (replica, *probes) if isinstance(p, dict)}
        return ok_reply(request.id, protocol=PROTOCOL_VERSION, wire_modes=list(WIRE_MODES),
                        max_message_bytes=self.limits.max_message_bytes, **replica,
                        fleet={"replicas": self.replicas, "replica_states": states, "placement": PLACEMENT,
                               "replicas_seen": sorted(seen.values(), key=lambda r: r["id"]),
                               "front_door": self.address, "retried_requests": self.retried})

    # ---- out ---------------------------------------------------------------------------------
    def _flush(self, peer: bytes, conn: _Connection) -> None:
        """Send the connection's replies that are ready, in arrival order."""
        while conn.replies and conn.replies[0].done():
            self._send(conn.replies.popleft().result())
        if not conn.replies and self._connections.get(peer) is conn:
            del self._connections[peer]

    def _send(self, frames: list[Any]) -> None:
        try:
            self._sync.send_multipart(frames, zmq.NOBLOCK, copy=False)
        except zmq.Again:  # the peer's pipe is full (it does not read): its reply is dropped
            log.warning("a reply was dropped: its connection does not read")


def replica_states() -> dict[str, int]:
    """How many of the fleet's replicas are in each state (RUNNING, STARTING, ...), from Serve."""
    from ray import serve

    app = serve.status().applications.get(APP_NAME)
    if app is None or DEPLOYMENT not in app.deployments:
        return {}
    return {str(state): count for state, count in app.deployments[DEPLOYMENT].replica_states.items()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m server.front_door", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--ray-address", required=True, help="the Ray cluster the fleet runs on")
    p.add_argument("--bind", required=True, help="ZeroMQ endpoint of this door")
    p.add_argument("--replicas", type=int, required=True, help="replicas the fleet was started with")
    p.add_argument("--max-message-mb", type=float, default=64.0)
    p.add_argument("--max-pending-per-connection", type=int, default=16)
    p.add_argument("--max-queue-mb", type=float, default=1024.0)
    p.add_argument("--readers", type=int, default=2)
    p.add_argument("--redis", default=None, help="(reported only; the replicas use it)")
    p.add_argument("--log-level", default="INFO")
    return p


async def _run(args: argparse.Namespace) -> None:
    from ray import serve

    handle = serve.get_deployment_handle(DEPLOYMENT, app_name=APP_NAME)
    spec = ModelSpec.from_info(await handle.info.remote())
    door = FrontDoor(handle, spec, args.bind, max_message_bytes=int(args.max_message_mb * (1 << 20)),
                     max_pending_per_connection=args.max_pending_per_connection,
                     max_queue_bytes=int(args.max_queue_mb * (1 << 20)), readers=args.readers,
                     replicas=args.replicas)
    loop = asyncio.get_running_loop()
    import signal

    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, door.stop)
    print(f"n0-fleet front door listening on {door.address}", flush=True)
    await door.serve()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s front-door: %(message)s",
                        stream=sys.stderr)
    import ray

    ray.init(address=args.ray_address, include_dashboard=False, logging_level=logging.WARNING,
             log_to_driver=False)
    asyncio.run(_run(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
