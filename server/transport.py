"""The socket loop: every request in, exactly one reply out, each connection's in arrival order.

One thread owns the ROUTER socket and does nothing there that a peer can make slow: it receives
each message frame by frame within the size and frame bounds (`server.wire.receive_bounded`),
admits it into the connection book (numbered, or refused `overloaded` at once) and hands it to the
request readers (`server.readers`). Whoever answers it — a reader, the inference worker, a replica
call — puts the reply in an outbox the socket thread drains (woken through an inproc socket),
and the book releases every connection's replies in the order its requests arrived.

`Transport` is this loop with a `Handler` plugged in; `n0-serve` (`Server` below) plugs in the
service core, a fleet's front door (`server.front_door`) one that forwards to the replicas.

The body is one msgpack frame, or a msgpack header plus one frame per array (the multipart wire
mode, `client.codec.pack_frames`); the reply uses the request's mode. Frames are received without
copying, so the arrays of a multipart request are views of the received ZeroMQ frames.
"""

from __future__ import annotations

import contextlib
import hmac
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import zmq

from client.codec import Limits
from client.protocol import INTERNAL, NOT_READY, encode_body, error_reply, wire_of
from server.config import ServerConfig
from server.readers import READER_NICE, Message, RequestReaders
from server.wire import (
    RELAY_HEADER_BYTES,
    ConnectionBook,
    ConnectionGuard,
    RelayHeader,
    connection_limit,
    make_router,
    parse_relay_header,
    receive_bounded,
    relay_reply_ref,
    split_envelope,
)

if TYPE_CHECKING:  # the model stays out of this module (a fleet's front door imports it)
    from server.batching import Job
    from server.policy import Policy
    from server.service import Answer

log = logging.getLogger(__name__)

WAKE_ADDRESS = "inproc://n0-outbox"
POLL_MS = 250  # the loop wakes for every message and reply; this is only its idle tick
RECEIVE_BURST = 64  # messages read per wake-up, so replies are forwarded promptly


class Handler(Protocol):
    """What a shell plugs into the socket loop. `handle` and `control` run on reader threads and
    answer their message through `message.reply(reply_dict, after=None)` (now or later, from any
    thread, exactly once); `control` returns False to hand a small message to a general reader."""

    def handle(self, message: Message) -> None: ...

    def control(self, message: Message) -> bool: ...

    def tick(self) -> None: ...  # about once a second, on the socket thread

    def shutdown(self) -> None: ...  # after the readers stopped: answer what is still owed


class Transport:
    def __init__(self, config: ServerConfig, handler: Handler, ctx: zmq.Context | None = None,
                 before_bind: Callable[[zmq.Socket], None] | None = None,
                 on_summary: Callable[[], str] | None = None, relay_token: str | None = None,
                 reader_nice: int | None = None) -> None:
        """`relay_token`: serve a fleet's front doors instead of clients (a replica's data endpoint,
        `server.wire`'s relay framing); messages without this token are dropped. `reader_nice`: the
        readers' niceness (default `server.readers.READER_NICE`: they yield to inference)."""
        self.config = config
        self.handler = handler
        self.ctx = ctx or zmq.Context.instance()
        self.limits = Limits(max_message_bytes=config.max_message_bytes)
        self.relay_token = relay_token
        self.relay_refused = 0  # relayed messages dropped: no valid header or the wrong token
        if relay_token is not None:  # room for the relay header beside the client's frames
            self.limits = Limits(max_message_bytes=config.max_message_bytes + RELAY_HEADER_BYTES,
                                 max_frames=self.limits.max_frames + 1)
        self._on_summary = on_summary
        self._stop = threading.Event()
        self.router = make_router(self.ctx, config, before_bind)
        self.address = self.router.getsockopt_string(zmq.LAST_ENDPOINT)
        self.book = ConnectionBook(self._send, 2 * config.max_pending_per_connection, config.max_queue_bytes)
        self.guard = ConnectionGuard(self.router, connection_limit(config.max_connections),
                                     config.idle_timeout_s, self.book.outstanding)
        self._outbox: deque[tuple[bytes, int, list[Any], Callable[[], None] | None]] = deque()
        self._outbox_lock = threading.Lock()
        wake_address = f"{WAKE_ADDRESS}-{id(self)}"
        self._wake = self.ctx.socket(zmq.PULL)
        self._wake.setsockopt(zmq.LINGER, 0)
        self._wake.bind(wake_address)
        self._wakers = threading.local()  # one PUSH socket per thread that replies
        self._waker_sockets: list[zmq.Socket] = []
        self._wake_address = wake_address
        self.readers = RequestReaders(handler.handle, handler.control, threads=config.readers,
                                      on_failure=self._answer_failure,
                                      nice=READER_NICE if reader_nice is None else reader_nice)
        self.curve = False  # set when CURVE is on: sessions are then owned by the client's key

    # ---- replies, from any thread --------------------------------------------------------------
    def _reply_for(self, message: Message) -> Callable[..., None]:
        sent = threading.Event()
        wire = wire_of(message.body)

        def reply(body: dict[str, Any], after: Callable[[], None] | None = None) -> None:
            if sent.is_set():
                log.error("a second reply to one request was dropped (%s)", body.get("code", "ok"))
                return
            sent.set()
            try:
                frames = [*message.envelope, *encode_body(body, wire)]
            except (TypeError, ValueError) as exc:  # a reply we cannot encode is our bug: say so
                log.exception("cannot encode a reply")
                frames = [*message.envelope, *encode_body(error_reply(
                    INTERNAL, f"reply could not be encoded: {exc}", request_id=body.get("id")), wire)]
            with self._outbox_lock:
                self._outbox.append((message.peer, message.seq, frames, after))
            self._wake_up()

        return reply

    def _wake_up(self) -> None:
        sock = getattr(self._wakers, "sock", None)
        if sock is None:
            sock = self._wakers.sock = self.ctx.socket(zmq.PUSH)
            sock.setsockopt(zmq.LINGER, 0)
            sock.connect(self._wake_address)
            self._waker_sockets.append(sock)
        with contextlib.suppress(zmq.Again):  # the socket thread has wake-ups queued already
            sock.send(b"", zmq.NOBLOCK)

    def _answer_failure(self, message: Message) -> None:
        """A reader's handler raised before replying: the reply its connection is owed."""
        if message.reply is not None:
            message.reply(error_reply(INTERNAL, "the request could not be handled (a server bug; see its "
                                      "log)"))

    # ---- the socket thread ---------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def serve(self) -> None:
        """Run until `stop()`; then answer what is owed and close."""
        self.readers.start()
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        poller.register(self._wake, zmq.POLLIN)
        poller.register(self.guard.monitor, zmq.POLLIN)
        log.info("listening on %s", self.address)
        next_summary = time.monotonic() + self.config.log_interval_s
        next_tick = time.monotonic() + 1.0
        try:
            while not self._stop.is_set():
                events = dict(poller.poll(POLL_MS))
                if self.guard.monitor in events:
                    self.guard.events()
                if self._wake in events:
                    self._forward_replies()
                if self.router in events:
                    for _ in range(RECEIVE_BURST):
                        try:
                            frames, refusal = receive_bounded(self.router, self.limits)
                        except zmq.Again:
                            break
                        self._take(frames, refusal)
                now = time.monotonic()
                if now >= next_tick:
                    self.guard.sweep()
                    self.handler.tick()
                    next_tick = now + 1.0
                if now >= next_summary and self._on_summary is not None:
                    log.info("summary: %s, %s", self._on_summary(), self.guard.stats())
                    next_summary = now + self.config.log_interval_s
        finally:
            self._shutdown()

    def _take(self, frames: list[zmq.Frame], refusal: list[Any] | None) -> None:
        envelope, body = split_envelope(frames)
        self.guard.seen(frames[0], envelope[0])
        header = None
        if self.relay_token is not None:
            taken = self._relayed(envelope, body)
            if taken is None:
                return
            if refusal is not None:  # the refusal's body, behind the relay envelope
                refusal = [*taken[0], *refusal[len(envelope):]]
            envelope, body, header = taken
        if refusal is not None:  # too large: answered at once, never admitted
            self._send(refusal)
            return
        nbytes = sum(len(f) for f in body)
        peer = envelope[0] + b"\0" + header.peer if header is not None else envelope[0]
        admitted = self.book.admit(peer, nbytes)
        if isinstance(admitted, str):
            self.book.refuse(envelope, body, admitted)
            return
        now = time.perf_counter()
        if header is None:
            message = Message(envelope, body, now, nbytes, admitted, owner=self._owner(frames))
        else:
            message = Message(envelope, body, now, nbytes, admitted, owner=header.owner, relayed_from=peer,
                              session=header.session, placed=header.placed, last_step=header.last_step,
                              last_episode=header.last_episode)
        message.reply = self._reply_for(message)
        if not self.readers.submit(message):
            message.reply(error_reply(NOT_READY, "the server is shutting down; request not read"))

    def _relayed(self, envelope: list[bytes], body: list[Any]
                 ) -> tuple[list[bytes], list[Any], RelayHeader] | None:
        """A door's message -> (the envelope its reply goes back in, the client's body, the relay
        header); None (dropped, counted) without a valid header and the fleet's token."""
        try:
            if not body:
                raise ValueError("no relay header")
            header = parse_relay_header(body[0])
            if not hmac.compare_digest(header.token, self.relay_token or ""):
                raise ValueError("wrong fleet token")
        except ValueError as exc:
            self.relay_refused += 1
            if self.relay_refused <= 10 or self.relay_refused % 1000 == 0:
                log.warning("a message on the replica endpoint was dropped (%d so far): %s",
                            self.relay_refused, exc)
            return None
        return [envelope[0], b"", relay_reply_ref(header.ref)], body[1:], header

    def _owner(self, frames: list[zmq.Frame]) -> bytes:
        """Whose sessions a message may create: its CURVE key where CURVE names one, else its connection."""
        if self.curve and len(frames) > 1:
            with contextlib.suppress(zmq.ZMQError, KeyError):
                user = frames[-1].get("User-Id")
                if user:
                    return b"curve:" + user.encode()
        return _bytes(frames[0])

    def _forward_replies(self) -> None:
        while True:
            try:
                self._wake.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
        while True:
            with self._outbox_lock:
                if not self._outbox:
                    return
                peer, seq, frames, after = self._outbox.popleft()
            self.book.deliver(peer, seq, frames, after)

    def _send(self, frames: list[Any]) -> None:
        try:
            self.router.send_multipart(frames, zmq.NOBLOCK, copy=False)
        except zmq.Again:  # the peer's pipe is full (it does not read): its reply is dropped
            log.warning("a reply was dropped: its connection does not read")
        except zmq.ZMQError as exc:  # the peer has gone (EHOSTUNREACH): nobody to answer
            log.debug("a reply was not sent: %s", exc)

    def _shutdown(self) -> None:
        log.info("shutting down: answering what is owed")
        for message in self.readers.stop():
            message.reply(error_reply(NOT_READY, "the server is shutting down; request not read"))
        stopper = threading.Thread(target=self.handler.shutdown, name="handler-shutdown")
        stopper.start()
        # Keep forwarding replies (and refusing new requests) until the handler has answered its own.
        while stopper.is_alive():
            if self._wake.poll(POLL_MS):
                self._forward_replies()
            while True:
                try:
                    frames, _ = receive_bounded(self.router, self.limits)
                except zmq.Again:
                    break
                envelope, body = split_envelope(frames)
                if self.relay_token is not None:
                    taken = self._relayed(envelope, body)
                    if taken is None:
                        continue
                    envelope, body, _ = taken
                self._send([*envelope, *encode_body(error_reply(NOT_READY, "the server is shutting down"),
                                                    wire_of(body))])
        stopper.join()
        self._forward_replies()
        self.guard.close()
        for sock in self._waker_sockets:
            sock.close()
        self._wake.close()
        self.router.close()
        log.info("stopped")


def _bytes(frame: Any) -> bytes:
    return frame.bytes if isinstance(frame, zmq.Frame) else frame


# ---------------------------------------------------------------------------------------------
# n0-serve: the socket loop over the service core


class Server:
    """`n0-serve`: the service core (`server.service`) behind the socket loop.

    `on_result(job, outcome, timing)` runs on the worker after each predict reply is made;
    `on_close(session)` when a session is closed or expires; `before_bind(router)` may configure
    the socket (e.g. CURVE) before it binds; `extra_info()` adds fields to `info` and the summary.
    A fleet replica runs one too, on its data endpoint: `relay_token` set (its clients are the
    fleet's front doors) and `reply_extra` naming it in every predict reply; `direct` (the robots'
    endpoint of a replica, `n0-fleet --direct`) adds a second socket loop, bounded by its own config,
    for robots' requests that name their session, served by the same core."""

    def __init__(self, policy: Policy, config: ServerConfig, ctx: zmq.Context | None = None,
                 on_result: Callable[..., None] | None = None,
                 on_close: Callable[[str], None] | None = None,
                 before_bind: Callable[[zmq.Socket], None] | None = None,
                 extra_info: Callable[[], dict[str, Any]] | None = None, curve: bool = False,
                 relay_token: str | None = None, reply_extra: dict[str, Any] | None = None,
                 direct: ServerConfig | None = None) -> None:
        from server.service import Service

        self.config = config
        self.service = Service(policy, config, self._deliver, on_result=on_result, on_close=on_close,
                               extra_info=lambda: {**(extra_info() if extra_info else {}),
                                                   **self.transport.guard.stats()},
                               reply_extra=reply_extra)
        self.transport = Transport(config, self, ctx, before_bind, on_summary=self.service.summary,
                                   relay_token=relay_token)
        self.transport.curve = curve
        self.address = self.transport.address
        self.policy = policy
        self.direct = Transport(direct, _NamedSessionsOnly(self), ctx) if direct is not None else None
        self._direct_reading = threading.Event()  # set once the robots' endpoint reads no more
        self._core_stopped = threading.Event()

    @property
    def sessions(self):
        return self.service.sessions

    def serve(self) -> None:
        self.service.start()
        log.info("serving %s on %s (max batch %d, batch wait %.1f ms)", self.policy.name, self.address,
                 self.config.max_batch, self.config.batch_wait_ms)
        direct = None
        if self.direct is not None:
            direct = threading.Thread(target=self.direct.serve, name="direct-endpoint", daemon=True)
            direct.start()
        try:
            self.transport.serve()
        finally:
            if direct is not None:
                direct.join(60)

    def stop(self) -> None:
        self.transport.stop()

    # ---- the Handler -----------------------------------------------------------------------
    def handle(self, message: Message, named_only: bool = False) -> None:
        answer = self.service.handle(message.body, peer=message.peer, owner=message.owner,
                                     received=message.received, reply_to=message, wire=wire_of(message.body),
                                     **self._scope(message, named_only))
        if answer is not None:
            message.reply(answer.reply, answer.after)

    def control(self, message: Message, named_only: bool = False) -> bool:
        answer: Answer | None = self.service.control(message.body, peer=message.peer, owner=message.owner,
                                                     received=message.received,
                                                     **self._scope(message, named_only))
        if answer is None:
            return False
        message.reply(answer.reply, answer.after)
        return True

    @staticmethod
    def _scope(message: Message, named_only: bool) -> dict[str, Any]:
        """Which session a request may address: on the robots' endpoint only one it names (with
        ownership as a door left it); otherwise the door's relayed name and placement, if any."""
        if named_only:
            return {"placement": DIRECT_PLACEMENT, "implicit": False}
        return {"name": message.session, "placement": message.placement}

    def tick(self) -> None:
        self.service.batcher.watch()
        self.service.expire()

    def shutdown(self) -> None:
        if self.direct is not None:  # the robots' endpoint stops reading first: nothing new reaches the core
            self.direct.stop()
            self._direct_reading.wait(30)
        self.service.stop()
        self._core_stopped.set()

    def _deliver(self, job: Job, reply: dict[str, Any]) -> None:
        message: Message = job.reply_to
        message.reply(reply)


class _NamedSessionsOnly:
    """The handler of a replica's endpoint for robots: the server's own core, for requests that name
    their session (an implicit session is a front door's: the door scopes it to its connections)."""

    def __init__(self, server: Server) -> None:
        self.server = server

    def handle(self, message: Message) -> None:
        self.server.handle(message, named_only=True)

    def control(self, message: Message) -> bool:
        return self.server.control(message, named_only=True)

    def tick(self) -> None:
        pass  # the server's own endpoint ticks the core

    def shutdown(self) -> None:
        """Replies owed here come from the core, which the server's own endpoint stops: wait for it."""
        self.server._direct_reading.set()
        self.server._core_stopped.wait(60)


# A robot reaches a replica directly only after a door placed its session there and named the
# replica in a reply: ownership is unchanged, so the mirror is not asked (a copy another replica has
# since changed is found stale by the next step write and read back at the following request).
DIRECT_PLACEMENT = (False, -1, "")
