"""The ROUTER loop: every request in, exactly one reply out, each connection's in arrival order.

One thread owns the ROUTER socket and does nothing there that a peer can make slow. It receives
each message (frame by frame, within bounds), numbers it among its connection's requests, and
either answers it itself (a small message, such as `ping`, `info`, `reset` or `close`, of a
connection with nothing being read) or hands it to the request readers (`server.readers`), which
decode, validate and preprocess it on their own threads, one message of a connection at a time.
Predicts are applied to their session (tactile baselines, step counter) in arrival order and
queued for the inference worker (`server.batching`). Replies come back from the readers (an outbox)
and the worker (an inproc PAIR socket), and the socket thread releases each connection's replies
in the order its requests arrived, whoever made them.

Envelopes: `[identity, b"", body...]` (REQ, or a DEALER sending an empty delimiter) and
`[identity, body...]` (plain DEALER); the reply goes back in the envelope the request came in.
The body is one msgpack frame, or a msgpack header plus one frame per array (the multipart wire
mode, `client.codec.pack_frames`); the reply uses the request's mode. Frames are received without
copying, so the arrays of a multipart request are views of the received ZeroMQ frames.

Bounds (docs/security.md): a body above `max_message_bytes` is answered `too_large`, and ZeroMQ's
MAXMSGSIZE (twice that) drops larger frames; a connection may have `max_pending_per_connection`
requests being read and as many predicts queued, and the bytes held are bounded; past a bound the
message is refused `overloaded` at once, saying which bound, and nobody else's requests are.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import zmq

from client.codec import Limits
from client.protocol import (
    BAD_REQUEST,
    IMPLICIT_SESSION_PREFIX,
    INTERNAL,
    NOT_READY,
    OVERLOADED,
    PROTOCOL_VERSION,
    TOO_LARGE,
    WIRE_MODES,
    PredictRequest,
    ProtocolError,
    Request,
    ResetRequest,
    bad_request,
    decode_message,
    encode_body,
    error_reply,
    ok_reply,
    parse_request,
    request_id_of,
    wire_of,
)
from server.batching import Batcher, Job
from server.cli import ServerConfig
from server.readers import Message, RequestReaders
from server.sessions import SessionStore

if TYPE_CHECKING:  # the model stays out of this module (a fleet's front door imports it)
    from server.policy import Frames, Policy

log = logging.getLogger(__name__)

REPLY_ADDRESS = "inproc://n0-replies"
WAKE_ADDRESS = "inproc://n0-readers"
POLL_MS = 50
INLINE_BYTES = 4096  # a message this small (a control command) is read on the socket thread itself
RCVHWM = 64


class ServerStats:
    """Counters for the periodic summary; updated by both threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._order: dict[bytes, _Order] = {}  # connections with replies outstanding (socket thread only)
        self.started = time.monotonic()
        self._reset_window()
        self.total_requests = 0
        self.batch_sizes: Counter[int] = Counter()

    def _reset_window(self) -> None:
        self.window_start = time.monotonic()
        self.window_requests = 0
        self.window_errors: Counter[str] = Counter()
        self.window_latency: deque[float] = deque(maxlen=100_000)

    def record_reply(self, cmd: str, latency_ms: float, code: str | None) -> None:
        with self._lock:
            self.total_requests += 1
            self.window_requests += 1
            if code is not None:
                self.window_errors[code] += 1
            elif cmd == "predict":
                self.window_latency.append(latency_ms)

    def record_batch(self, rows: int) -> None:
        with self._lock:
            self.batch_sizes[rows] += 1

    def summary(self, sessions: int, queued: int) -> str:
        with self._lock:
            elapsed = max(time.monotonic() - self.window_start, 1e-9)
            lat = np.asarray(self.window_latency, dtype=np.float64)
            if lat.size:
                p50, p99 = np.percentile(lat, [50, 99])
                latency = f"predict latency p50 {p50:.1f} ms p99 {p99:.1f} ms over {lat.size}"
            else:
                latency = "no predicts"
            text = (f"{self.window_requests / elapsed:.1f} requests/s, {latency}, "
                    f"errors {dict(self.window_errors)}, "
                    f"sessions {sessions}, queued {queued}, "
                    f"batch sizes {dict(sorted(self.batch_sizes.items()))}")
            self._reset_window()
            return text


def split_envelope(frames: list[Any]) -> tuple[list[bytes], list[Any]]:
    """ROUTER frames (bytes or zmq.Frames) -> (envelope to reply with, as bytes; body frames)."""
    if len(frames) >= 3 and len(frames[1]) == 0:  # a body frame is never empty: the delimiter
        return [_bytes(frames[0]), b""], frames[2:]
    return [_bytes(frames[0])], frames[1:]


def receive_bounded(sock: zmq.Socket, limits: Limits) -> tuple[list[zmq.Frame], list[Any] | None]:
    """One message whose first frame is ready, read frame by frame: frames past the most a request
    can hold (routing identity, delimiter, header and `max_frames` array frames) are read and
    dropped one at a time, empty ones included. (frames, None), or (the frames kept, the
    `too_large` reply to send) when frames were dropped."""
    first = sock.recv(zmq.NOBLOCK, copy=False)
    frames, dropped, more = [first], 0, first.more
    keep = limits.max_frames + 3
    while more:  # a multipart message arrives whole: its frames are all there
        frame = sock.recv(copy=False)
        more = frame.more
        if len(frames) < keep:
            frames.append(frame)
        else:
            dropped += 1
    if not dropped:
        return frames, None
    envelope, body = split_envelope(frames)
    reply = error_reply(TOO_LARGE, f"message has more than {limits.max_frames} array frames "
                        f"({len(frames) + dropped - len(envelope) - 1} after the header)")
    return frames, [*envelope, *encode_body(reply, wire_of(body))]


def _bytes(frame: Any) -> bytes:
    return frame.bytes if isinstance(frame, zmq.Frame) else frame


def _peek_id(body: list[Any]) -> Any:
    """The request id of a message refused unread, where a small single-frame message gives it
    cheaply (None otherwise)."""
    if len(body) != 1 or len(body[0]) > INLINE_BYTES:
        return None
    try:
        return request_id_of(decode_message(body))
    except ProtocolError:
        return None


@dataclass
class _Order:
    """One connection's requests numbered as they arrive and its replies released in that order."""

    next_in: int = 0
    next_out: int = 0
    held: dict[int, tuple[list[Any], Callable[[], None] | None]] = field(default_factory=dict)


def identity_session(identity: bytes) -> str:
    """The session a request without `session` belongs to: its connection's routing identity."""
    return IMPLICIT_SESSION_PREFIX + identity.hex()


class Server:
    def __init__(self, policy: Policy, config: ServerConfig, ctx: zmq.Context | None = None,
                 on_result: Callable[..., None] | None = None,
                 on_close: Callable[[str], None] | None = None,
                 before_bind: Callable[[zmq.Socket], None] | None = None,
                 extra_info: Callable[[], dict[str, Any]] | None = None) -> None:
        """`on_result(job, outcome, timing)` runs on the worker after each predict reply;
        `on_close(session)` on the transport thread when a session is closed or expires;
        `before_bind(router)` may configure the socket (e.g. CURVE) before it binds;
        `extra_info()` adds fields to `info` and the periodic summary (e.g. the Rerun logger's counts)."""
        self._extra_info = extra_info or dict
        self.policy = policy
        self.config = config
        self.ctx = ctx or zmq.Context.instance()
        self.limits = Limits(max_message_bytes=config.max_message_bytes)
        self.sessions = SessionStore(config.max_sessions, config.session_ttl_s)
        self.stats = ServerStats()
        self._rng = np.random.default_rng(config.seed)
        self._stop = threading.Event()
        self._on_close = on_close or (lambda name: None)

        self.router = self.ctx.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 1000)
        self.router.setsockopt(zmq.MAXMSGSIZE, 2 * config.max_message_bytes + (1 << 16))
        # libzmq queues at most this many messages per connection before it stops reading that
        # connection's socket (TCP back-pressure): what a peer can make the server hold before
        # the application sees it (docs/security.md).
        self.router.setsockopt(zmq.RCVHWM, RCVHWM)
        if before_bind is not None:
            before_bind(self.router)
        self.router.bind(config.bind)
        self.address = self.router.getsockopt_string(zmq.LAST_ENDPOINT)
        self.replies = self.ctx.socket(zmq.PAIR)
        self.replies.setsockopt(zmq.LINGER, 0)
        self.replies.bind(REPLY_ADDRESS + f"-{id(self)}")
        self.batcher = Batcher(policy.infer, self.ctx, REPLY_ADDRESS + f"-{id(self)}",
                               max_batch=config.max_batch, batch_wait_s=config.batch_wait_ms / 1000.0,
                               max_queue=config.max_queue, max_bytes=config.max_queue_bytes,
                               on_batch=self.stats.record_batch,
                               on_reply=self.stats.record_reply, on_result=on_result,
                               action_convention=policy.deploy.action_convention)
        self._keep_frames = on_result is not None  # the Rerun hook logs the cameras as received
        self.wake = self.ctx.socket(zmq.PULL)
        self.wake.setsockopt(zmq.LINGER, 0)
        self.wake.bind(WAKE_ADDRESS + f"-{id(self)}")
        self.readers = RequestReaders(self._handle, self.ctx, WAKE_ADDRESS + f"-{id(self)}",
                                      threads=config.readers,
                                      max_per_connection=config.max_pending_per_connection,
                                      max_bytes=config.max_queue_bytes, on_failure=self._answer_failure)
        # Sessions, the noise stream and the queue decisions are shared by the socket thread and the
        # readers: one lock around everything after a request is decoded (decoding runs outside it).
        self._lock = threading.Lock()
        self._order: dict[bytes, _Order] = {}  # connections with replies outstanding (socket thread only)

    def stop(self) -> None:
        """Ask `serve()` to finish (safe from a signal handler or another thread)."""
        self._stop.set()

    def serve(self) -> None:
        """Serve until `stop()`; then answer what is in flight, close the sockets and return."""
        self.batcher.start()
        self.readers.start()
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        poller.register(self.replies, zmq.POLLIN)
        poller.register(self.wake, zmq.POLLIN)
        log.info("serving %s on %s (max batch %d, batch wait %.1f ms)", self.policy.name, self.address,
                 self.config.max_batch, self.config.batch_wait_ms)
        next_summary = time.monotonic() + self.config.log_interval_s
        next_expiry = time.monotonic() + 1.0
        try:
            while not self._stop.is_set():
                events = dict(poller.poll(POLL_MS))
                if self.replies in events or self.wake in events:
                    self._forward_replies()
                if self.router in events:
                    for _ in range(64):  # bounded, so worker replies are forwarded promptly
                        try:
                            frames = self._receive()
                        except zmq.Again:
                            break
                        if frames is not None:
                            self._route(frames)
                now = time.monotonic()
                if now >= next_expiry:
                    for name in self.sessions.expire():
                        log.info("session %r expired after %.0f s idle", name, self.config.session_ttl_s)
                        self._on_close(name)
                    next_expiry = now + 1.0
                if now >= next_summary:
                    extra = "".join(f", {k} {v}" for k, v in self._extra_info().items())
                    log.info("summary: %s%s", self.stats.summary(len(self.sessions), self.batcher.queued()),
                             extra)
                    next_summary = now + self.config.log_interval_s
        finally:
            self._shutdown()

    # ---- shutdown ------------------------------------------------------------------------------
    def _shutdown(self) -> None:
        log.info("shutting down: finishing the running batch, refusing %d queued", self.batcher.queued())
        for message in self.readers.stop():
            self._deliver(message.envelope[0], message.seq, [*message.envelope, *encode_body(error_reply(
                NOT_READY, "the server is shutting down; request not read"), wire_of(message.body))], None)
        self._forward_replies()
        stopper = threading.Thread(target=self.batcher.stop, name="batcher-stop")
        stopper.start()
        # Keep forwarding worker replies (and refusing new requests) until the worker has gone.
        while stopper.is_alive() or self.replies.poll(0):
            if self.replies.poll(POLL_MS):
                self._forward_replies()
            try:
                while True:
                    frames = self.router.recv_multipart(zmq.NOBLOCK, copy=False)
                    envelope, body = split_envelope(frames)
                    self.router.send_multipart([*envelope, *encode_body(error_reply(
                        NOT_READY, "the server is shutting down"), wire_of(body))], copy=False)
            except zmq.Again:
                pass
        stopper.join()
        self._forward_replies()
        self.replies.close()
        self.wake.close()
        self.router.close()
        log.info("stopped")

    def _receive(self) -> list[zmq.Frame] | None:
        """One message, frame by frame: frames past the most a request can hold (routing identity,
        delimiter, header and `max_frames` array frames) are read and dropped one at a time, empty
        ones included, so a message of a million frames never becomes a million objects here; its
        sender gets one `too_large`. None when the message was refused. (libzmq itself holds a
        multipart message until its last frame: docs/security.md.)"""
        frames, refusal = receive_bounded(self.router, self.limits)
        if refusal is None:
            return frames
        self.router.send_multipart(refusal, copy=False)
        self.stats.record_reply("?", 0.0, TOO_LARGE)
        return None

    # ---- replies, in each connection's arrival order ----------------------------------------
    def _forward_replies(self) -> None:
        """Deliver what the readers and the inference worker answered."""
        while True:
            try:
                self.wake.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
        for peer, seq, frames, after in self.readers.drain_outbox():
            self._deliver(peer, seq, frames, after)
        while True:
            try:
                frames = self.replies.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            self._deliver(_bytes(frames[1]), int.from_bytes(_bytes(frames[0]), "little"), frames[1:], None)

    def _deliver(self, peer: bytes, seq: int, frames: list[Any], after: Callable[[], None] | None) -> None:
        """Send the reply to a connection's `seq`-th request once every earlier one has been sent
        (they come from the socket thread, the readers and the inference worker, in any order);
        `after` runs as it leaves. Held replies are bounded by the requests a connection may have
        in flight."""
        order = self._order.get(peer)
        if order is None or seq < order.next_out or seq in order.held:
            # Cannot happen: every numbered request is answered once, while its connection's order
            # is kept. A second answer is a bug, and is dropped rather than sent out of order.
            log.error("a second reply to one request was dropped (seq %d)", seq)
            return
        if seq != order.next_out:
            order.held[seq] = (frames, after)
            return
        while True:
            if after is not None:
                try:
                    after()
                except Exception:  # a hook's failure is logged; the reply still goes
                    log.exception("a reply's hook failed")
            self.router.send_multipart(frames, copy=False)
            order.next_out += 1
            if order.next_out in order.held:
                frames, after = order.held.pop(order.next_out)
                continue
            break
        if order.next_out == order.next_in:  # nothing outstanding: forget the connection
            del self._order[peer]

    def _number(self, peer: bytes) -> int:
        order = self._order.get(peer)
        if order is None:
            order = self._order[peer] = _Order()
        seq = order.next_in
        order.next_in += 1
        return seq

    def _refuse_now(self, envelope: list[bytes], body: list[Any], code: str, message: str) -> None:
        """A refusal of a message that was not taken in (no place in its connection's order): it
        leaves at once, ahead of replies still owed to that connection (docs/protocol.md)."""
        reply = error_reply(code, message, request_id=_peek_id(body))
        self.router.send_multipart([*envelope, *encode_body(reply, wire_of(body))], copy=False)
        self.stats.record_reply("?", 0.0, code)

    def _route(self, frames: list[zmq.Frame]) -> None:
        """A small message of a connection with nothing being read is handled here; any other goes
        to the readers (in its connection's order), or is refused at once when they hold too much
        of that connection's (`overloaded`)."""
        envelope, body = split_envelope(frames)
        peer = envelope[0]
        message = Message(envelope, body, time.perf_counter(), sum(len(f) for f in body))
        order = self._order.get(peer)
        outstanding = order.next_in - order.next_out if order is not None else 0
        limit = 2 * self.config.max_pending_per_connection  # being read + queued for inference
        if outstanding >= limit:
            self._refuse_now(envelope, body, OVERLOADED, f"this connection has {outstanding} replies not "
                             f"yet sent (limit {limit}); read them before sending more")
            return
        message.seq = self._number(peer)
        if message.nbytes <= INLINE_BYTES and self.readers.in_flight(peer) == 0:
            self._handle(message, self._deliver_now)
            return
        refusal = self.readers.admit(message)
        if refusal is not None:  # its number is used by the refusal, in order
            self._deliver(peer, message.seq, [*envelope, *encode_body(
                error_reply(OVERLOADED, refusal, request_id=_peek_id(body)), wire_of(body))], None)
            self.stats.record_reply("?", 0.0, OVERLOADED)

    def _deliver_now(self, peer: bytes, seq: int, frames: list[Any],
                     after: Callable[[], None] | None) -> None:
        """A reply made on the socket thread: the replies already made by others are delivered first."""
        self._forward_replies()
        self._deliver(peer, seq, frames, after)

    # ---- one request ---------------------------------------------------------------------------
    def _handle(self, message: Message, send: Callable[..., None]) -> None:
        """Decode, check and answer one message (socket thread or a reader);
        `send(peer, seq, frames, after)` hands a reply over for delivery."""
        envelope, body, received = message.envelope, message.body, message.received
        wire = wire_of(body)
        msg: Any = None
        cmd = "?"
        session: str | None = None
        try:
            if not body:
                raise bad_request("expected a message after the envelope, got no frames")
            msg = decode_message(body, self.limits)
            request = parse_request(msg, self.policy.spec, self.limits)
            cmd = request.cmd
            session = request.session or identity_session(envelope[0])
            # The costly half of preprocessing touches no session: outside the lock.
            frames = self.policy.frames(request) if isinstance(request, PredictRequest) else None
            decode_ms = (time.perf_counter() - received) * 1000.0
            with self._lock:
                reply = self._dispatch(request, message, decode_ms, wire, frames)
        except ProtocolError as exc:
            reply = exc.reply(request_id_of(msg))
        except Exception as exc:  # a bug must cost one reply, not the server
            log.exception("request failed")
            reply = error_reply(INTERNAL, f"{type(exc).__name__}: {exc}", request_id=request_id_of(msg))
        if reply is None:  # queued for the inference worker, which replies
            return
        # A closed session's hook (its Rerun recording ends) runs as the reply leaves: after the
        # replies, and so the records, of the predicts before it.
        after = (lambda: self._on_close(session)) if cmd == "close" and reply.get("closed") else None
        code = reply.get("code") if reply.get("status") == "error" else None
        send(envelope[0], message.seq, [*envelope, *encode_body(reply, wire)], after)
        self.stats.record_reply(cmd, (time.perf_counter() - received) * 1000.0, code)
        if code is not None and code != BAD_REQUEST:
            log.info("%s -> %s: %s", cmd, code, reply.get("message"))

    def _answer_failure(self, message: Message, send: Callable[..., None]) -> None:
        """A reader's handler failed before replying: the reply its connection is owed, so the
        connection's later replies are not held behind it."""
        reply = error_reply(INTERNAL, "the request could not be handled (a server bug; see its log)")
        frames = [*message.envelope, *encode_body(reply, wire_of(message.body))]
        send(message.envelope[0], message.seq, frames, None)

    def _dispatch(self, request: Request, message: Message, decode_ms: float, wire: str,
                  frames: Frames | None) -> dict[str, Any] | None:
        peer = message.envelope[0]
        name = request.session or identity_session(peer)
        waiting = self.batcher.pending_for_peer(peer)
        if request.cmd == "predict" and waiting >= self.config.max_pending_per_connection:
            raise ProtocolError(OVERLOADED, f"this connection has {waiting} predicts waiting for their "
                                f"replies (limit {self.config.max_pending_per_connection}); read them before "
                                "sending more")
        if request.cmd == "info":
            return ok_reply(request.id, **self.info())
        if request.cmd == "ping":
            return ok_reply(request.id, time=time.time())
        if request.cmd == "reset":
            assert isinstance(request, ResetRequest)
            session = self.sessions.open(name)
            session.reset(request.robot, request.prompt, request.tactile_views)
            return ok_reply(request.id, session=name, episode=session.episode)
        if request.cmd == "close":  # on_close runs as the reply leaves
            return ok_reply(request.id, session=name, closed=self.sessions.close(name))
        assert isinstance(request, PredictRequest) and frames is not None
        return self._predict(request, name, message, decode_ms, wire, frames)

    def _predict(self, request: PredictRequest, name: str, message: Message, decode_ms: float, wire: str,
                 frames: Frames) -> None:
        nbytes = frames.nbytes + (sum(a.nbytes for a in request.images.values()) if self._keep_frames else 0)
        full = self.batcher.why_full(nbytes, message.envelope[0])
        if full is not None:
            raise ProtocolError(OVERLOADED, full)
        created = name not in self.sessions
        started = time.perf_counter()
        observation, implicit = self.policy.prepare_predict(request, self.sessions, name, created, self._rng,
                                                            self.config.probe, frames)
        session = self.sessions.open(name)
        if not self._keep_frames:  # the raw frames are done with: the queue holds the model's inputs
            request.images, request.tactile = {}, {}
        job = Job(envelope=message.envelope, session=name, received=message.received, request=request,
                  observation=observation, seq=message.seq, nbytes=nbytes, step=session.step,
                  captured=list(observation.tactile.captured) if observation.tactile else [],
                  implicit_reset=implicit, episode=session.episode, decode_ms=decode_ms, wire=wire,
                  preprocess_ms=(time.perf_counter() - started) * 1000.0)
        session.step += 1
        self.batcher.submit(job)
        return None

    def info(self) -> dict[str, Any]:
        return {
            "protocol": PROTOCOL_VERSION,
            **self.policy.describe(),
            "max_batch": self.config.max_batch,
            "batch_wait_ms": self.config.batch_wait_ms,
            "max_message_bytes": self.config.max_message_bytes,
            "sessions": len(self.sessions),
            "max_sessions": self.config.max_sessions,
            "batch_sizes": {str(k): v for k, v in sorted(self.stats.batch_sizes.items())},
            "probe": self.config.probe,
            "wire_modes": list(WIRE_MODES),
            **self._extra_info(),
        }
