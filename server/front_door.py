"""A ZeroMQ front door of an `n0-fleet`: the socket loop of `n0-serve` with the replicas behind it.

The door is `server.transport.Transport` — the same ROUTER setup, bounded receive, connection book
(numbering, admission, replies in arrival order), connection guard and readers as n0-serve — with a
handler that, instead of the service core, decodes and validates each request on a reader thread,
answers `ping` and `info` itself (`info` from a fleet view refreshed in the background, never a
fan-out per request) and hands every other request to the replica that holds its session: an
awaited Ray Serve handle call with `session_id` set to the session's name, so Ray's consistent-hash
router picks the same replica from any door. The calls run on an asyncio loop of their own thread.
Requests of one session go out one at a time, in arrival order. A replica lost while it held a
request is retried on the replica the router picks next (which reads the session back from Redis),
so every request gets exactly one reply. What a request holds once decoded is charged to the
connection book, so the door's memory is bounded like n0-serve's.

Started by `n0-fleet` (one process per door): python -m server.front_door --ray-address HOST:PORT --bind ADDR
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import logging
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from typing import Any

from client.cli import HelpFormatter, add_options, options_from
from client.codec import Limits
from client.protocol import (
    NOT_READY,
    OVERLOADED,
    PROTOCOL_VERSION,
    WIRE_MODES,
    ModelSpec,
    PredictRequest,
    ProtocolError,
    decode_message,
    ok_reply,
    parse_request,
    request_id_of,
)
from server.config import WIRE_FIELDS, ServerConfig
from server.readers import Message
from server.replica import SessionLocks
from server.service import identity_session, is_control, reply_for
from server.transport import Transport

log = logging.getLogger(__name__)

APP_NAME = "n0-fleet"
DEPLOYMENT = "PolicyReplica"
PLACEMENT = "consistent hash of the session name (Ray Serve ConsistentHashRouter, experimental)"
REPLICA_ATTEMPTS = 6  # a request whose replica died is sent again this many times at most
RETRY_PAUSE_S = 0.5  # ... this long apart, while Ray notices the death and the ring changes
VIEW_REFRESH_S = 2.0  # the fleet view `info` answers from


class FrontDoor:
    """The door's handler of the socket loop (`server.transport.Handler`)."""

    def __init__(self, handle: Any, spec: ModelSpec, config: ServerConfig, replicas: int,
                 loop: asyncio.AbstractEventLoop) -> None:
        """`loop`: the running loop (of its own thread) every replica call is made on; the handle's
        router lives there (Serve's throughput mode runs it in the caller's loop)."""
        self.deployment = handle
        self.spec = spec
        self.config = config
        self.replicas = replicas
        self.limits = Limits(max_message_bytes=config.max_message_bytes)
        self.loop = loop
        self._sessions = SessionLocks()  # used on the loop only
        self._in_flight: set[concurrent.futures.Future] = set()  # replica calls not yet answered
        self._in_flight_lock = threading.Lock()
        self.retried = 0
        # Implicit sessions are this door's own: the victim's identity presented at another door names
        # another session there (a door's identities are its own too).
        self.scope = uuid.uuid4().hex[:12]
        self._view: dict[str, Any] = {}  # the fleet view: a replica's info and every replica seen
        self._view_task: asyncio.Future | None = None
        # Ray's exceptions, resolved once (Ray is loaded by the time a door is built, not at import).
        from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError
        from ray.serve.exceptions import BackPressureError

        self._replica_lost = (RayActorError, ActorDiedError, ActorUnavailableError)
        self._back_pressure = BackPressureError
        self.transport = Transport(config, self)
        self.address = self.transport.address

    def serve(self) -> None:
        self._view_task = asyncio.run_coroutine_threadsafe(self._refresh_view(), self.loop)
        log.info("front door on %s", self.address)
        self.transport.serve()

    def stop(self) -> None:
        self.transport.stop()

    # ---- the Handler (reader threads) ----------------------------------------------------------
    def control(self, message: Message) -> bool:
        return self._read(message, control=True)

    def handle(self, message: Message) -> None:
        self._read(message, control=False)

    def _read(self, message: Message, control: bool) -> bool:
        """Decode and validate a message, then answer it here or hand it to its replica; False (only
        in the control lane) when it is a predict, for a general reader."""
        msg: Any = None
        try:
            msg = decode_message(message.body, self.limits)
            if control and not is_control(msg):
                return False
            request = parse_request(msg, self.spec, self.limits)
            if request.cmd == "ping":
                message.reply(ok_reply(request.id, time=time.time()))
                return True
            if request.cmd == "info" and not request.session:
                message.reply(self._info(request))
                return True
            if isinstance(request, PredictRequest):  # its decoded frames are held until the reply leaves
                held = sum(a.nbytes for a in (*request.images.values(), *request.tactile.values()))
                refusal = self.transport.book.charge(message.peer, message.seq, held)
                if refusal is not None:
                    raise ProtocolError(OVERLOADED, refusal)
        except Exception as exc:  # the one ladder: the error reply it stands for
            message.reply(reply_for(exc, request_id_of(msg)))
            return True
        received = message.received
        decode_ms = (time.perf_counter() - received) * 1000.0
        name = request.session or identity_session(message.peer, self.scope)
        future = asyncio.run_coroutine_threadsafe(
            self._forward(name, request, decode_ms, message.peer, message.owner), self.loop)
        with self._in_flight_lock:
            self._in_flight.add(future)
        future.add_done_callback(lambda done: self._done(done, message, request.id, received))
        return True

    def _done(self, done: concurrent.futures.Future, message: Message, request_id: Any,
              received: float) -> None:
        with self._in_flight_lock:
            self._in_flight.discard(done)
        message.reply(_result(done, request_id, received))

    def tick(self) -> None:
        pass

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """Let the replica calls in flight finish (up to `timeout_s`); the rest are answered
        `not_ready`, so every request still gets its one reply."""
        with self._in_flight_lock:
            waiting = list(self._in_flight)
        _, late = concurrent.futures.wait(waiting, timeout=timeout_s)
        for future in late:
            future.cancel()  # its reply: not_ready (see _result)
        self.loop.call_soon_threadsafe(self.loop.stop)

    # ---- replica calls (the loop) --------------------------------------------------------------
    async def _forward(self, name: str, request: Any, decode_ms: float, peer: bytes,
                       owner: bytes) -> dict[str, Any]:
        """The session's replica's reply; requests of one session go one at a time, in order."""
        async with self._sessions.hold(name):
            if request.cmd == "info":
                info = await self.deployment.options(session_id=name).info.remote()
                return ok_reply(request.id, **self._fleet_info(info))
            for attempt in range(1, REPLICA_ATTEMPTS + 1):
                try:
                    replica = self.deployment.options(session_id=name)
                    return await replica.handle.remote(name, request, decode_ms, peer, owner)
                except self._back_pressure:
                    raise ProtocolError(OVERLOADED, "the session's replica holds as many requests as it may "
                                        "(--max-ongoing-requests); try again") from None
                except self._replica_lost as exc:
                    if attempt == REPLICA_ATTEMPTS:
                        raise ProtocolError(NOT_READY, f"no replica could take the request after {attempt} "
                                            f"attempts ({type(exc).__name__}); try again") from None
                    self.retried += 1
                    log.warning("%s of session %r: its replica is gone (%s); sending it again (attempt %d)",
                                request.cmd, name, type(exc).__name__, attempt + 1)
                    await asyncio.sleep(RETRY_PAUSE_S)
        raise AssertionError("unreachable")

    async def _refresh_view(self) -> None:
        """Keep the fleet view current: one replica's info, every replica seen, Serve's states."""
        while True:
            try:
                asks = [self.deployment.options(session_id=f"info-{uuid.uuid4().hex}").info.remote()
                        for _ in range(4 * self.replicas)]
                probes = await asyncio.gather(*asks, return_exceptions=True)
                infos = [p for p in probes if isinstance(p, dict)]
                states = await asyncio.get_running_loop().run_in_executor(None, replica_states)
                if infos:
                    seen = {p["replica"]["id"]: {**p["replica"], "sessions": p["sessions"]} for p in infos}
                    self._view = {"info": infos[0], "states": states,
                                  "seen": sorted(seen.values(), key=lambda r: r["id"])}
            except Exception:  # a failed refresh keeps the last view; the next one tries again
                log.exception("refreshing the fleet view failed")
            await asyncio.sleep(VIEW_REFRESH_S)

    def _fleet_info(self, replica_info: dict[str, Any]) -> dict[str, Any]:
        view = self._view
        return {"protocol": PROTOCOL_VERSION, "wire_modes": list(WIRE_MODES),
                **replica_info, "max_message_bytes": self.limits.max_message_bytes,
                "fleet": {"replicas": self.replicas, "replica_states": view.get("states", {}),
                          "placement": PLACEMENT, "replicas_seen": view.get("seen", []),
                          "front_door": self.address, "retried_requests": self.retried,
                          **self.transport.guard.stats()}}

    def _info(self, request: Any) -> dict[str, Any]:
        info = self._view.get("info")
        if info is None:
            return ProtocolError(NOT_READY, "the fleet view is not ready yet; try again").reply(request.id)
        return ok_reply(request.id, **self._fleet_info(info))


def _result(done: Any, request_id: Any, received: float) -> dict[str, Any]:
    """A finished replica call -> its reply (an exception through the ladder), timed as the fleet's."""
    try:
        reply = done.result()
    except concurrent.futures.CancelledError:
        return ProtocolError(NOT_READY, "the front door is shutting down; request not answered by its "
                             "replica in time").reply(request_id)
    except Exception as exc:
        return reply_for(exc, request_id, "a replica call")
    timing = reply.get("timing") if isinstance(reply, dict) else None
    if isinstance(timing, dict):  # the fleet's whole time, the hop to the replica included
        timing["total_ms"] = (time.perf_counter() - received) * 1000.0
        if "infer_time_ms" in reply:
            reply["infer_time_ms"] = timing["total_ms"]
    return reply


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
    p.add_argument("--replicas", type=int, required=True, help="replicas the fleet was started with")
    add_options(p, ServerConfig, only=WIRE_FIELDS)
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s front-door: %(message)s",
                        stream=sys.stderr)
    import signal

    import ray
    from ray import serve

    ray.init(address=args.ray_address, include_dashboard=False, logging_level=logging.WARNING,
             log_to_driver=False)
    config = ServerConfig(**options_from(args, ServerConfig, only=WIRE_FIELDS))
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, name="replica-calls", daemon=True).start()

    async def connect() -> tuple[Any, dict[str, Any]]:  # on the loop the handle will be used from
        handle = serve.get_deployment_handle(DEPLOYMENT, app_name=APP_NAME)
        return handle, await handle.info.remote()

    handle, info = asyncio.run_coroutine_threadsafe(connect(), loop).result(timeout=300)
    door = FrontDoor(handle, ModelSpec.from_info(info), config, args.replicas, loop)
    signal.signal(signal.SIGINT, lambda *_: door.stop())
    signal.signal(signal.SIGTERM, lambda *_: door.stop())
    print(f"n0-fleet front door listening on {door.address}", flush=True)
    door.serve()
    return 0


if __name__ == "__main__":
    sys.exit(main())
