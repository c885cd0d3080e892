"""The ROUTER loop: every request in, exactly one reply out.

One thread owns the ROUTER socket. It decodes and validates each message, answers `info`,
`ping`, `reset` and `close` itself (also while inference runs), applies each predict to its
session (tactile baselines, step counter) in arrival order, and queues it for the inference
worker, whose replies come back over an inproc PAIR socket and are forwarded here.

Envelopes: `[identity, b"", body...]` (REQ, or a DEALER sending an empty delimiter) and
`[identity, body...]` (plain DEALER); the reply goes back in the envelope the request came in.
The body is one msgpack frame, or a msgpack header plus one frame per array (the multipart wire
mode, `client.codec.pack_frames`); the reply uses the request's mode. Frames are received without
copying, so the arrays of a multipart request are views of the received ZeroMQ frames.

Oversize messages: a body above `max_message_bytes` is answered `too_large`. ZeroMQ's own
MAXMSGSIZE is set to twice that as a backstop against memory exhaustion; a message above it is
dropped by ZeroMQ and the peer disconnected, without a reply (nothing can be sent then).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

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
from server.policy import Policy
from server.sessions import SessionStore

log = logging.getLogger(__name__)

REPLY_ADDRESS = "inproc://n0-replies"
POLL_MS = 50


class ServerStats:
    """Counters for the periodic summary; updated by both threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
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


def _bytes(frame: Any) -> bytes:
    return frame.bytes if isinstance(frame, zmq.Frame) else frame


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
        if before_bind is not None:
            before_bind(self.router)
        self.router.bind(config.bind)
        self.address = self.router.getsockopt_string(zmq.LAST_ENDPOINT)
        self.replies = self.ctx.socket(zmq.PAIR)
        self.replies.setsockopt(zmq.LINGER, 0)
        self.replies.bind(REPLY_ADDRESS + f"-{id(self)}")
        self.batcher = Batcher(policy.infer, self.ctx, REPLY_ADDRESS + f"-{id(self)}",
                               max_batch=config.max_batch, batch_wait_s=config.batch_wait_ms / 1000.0,
                               max_queue=config.max_queue, on_batch=self.stats.record_batch,
                               on_reply=self.stats.record_reply, on_result=on_result,
                               action_convention=policy.deploy.action_convention)

    def stop(self) -> None:
        """Ask `serve()` to finish (safe from a signal handler or another thread)."""
        self._stop.set()

    def serve(self) -> None:
        """Serve until `stop()`; then answer what is in flight, close the sockets and return."""
        self.batcher.start()
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        poller.register(self.replies, zmq.POLLIN)
        log.info("serving %s on %s (max batch %d, batch wait %.1f ms)", self.policy.name, self.address,
                 self.config.max_batch, self.config.batch_wait_ms)
        next_summary = time.monotonic() + self.config.log_interval_s
        next_expiry = time.monotonic() + 1.0
        try:
            while not self._stop.is_set():
                events = dict(poller.poll(POLL_MS))
                if self.replies in events:
                    self._forward_replies()
                if self.router in events:
                    for _ in range(64):  # bounded, so worker replies are forwarded promptly
                        try:
                            frames = self._receive()
                        except zmq.Again:
                            break
                        if frames is not None:
                            self._handle(frames)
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
        self.replies.close()
        self.router.close()
        log.info("stopped")

    def _receive(self) -> list[zmq.Frame] | None:
        """One message, frame by frame: frames past the most a request can hold (routing identity,
        delimiter, header and `max_frames` array frames) are read and dropped one at a time, empty
        ones included, so a message of a million frames never becomes a million objects here; its
        sender gets one `too_large`. None when the message was refused. (libzmq itself holds a
        multipart message until its last frame: docs/security.md.)"""
        first = self.router.recv(zmq.NOBLOCK, copy=False)
        frames, dropped, more = [first], 0, first.more
        keep = self.limits.max_frames + 3
        while more:  # a multipart message arrives whole: its frames are all there
            frame = self.router.recv(copy=False)
            more = frame.more
            if len(frames) < keep:
                frames.append(frame)
            else:
                dropped += 1
        if not dropped:
            return frames
        envelope, body = split_envelope(frames)
        reply = error_reply(TOO_LARGE, f"message has more than {self.limits.max_frames} array frames "
                            f"({len(frames) + dropped - len(envelope) - 1} after the header)")
        self.router.send_multipart([*envelope, *encode_body(reply, wire_of(body))], copy=False)
        self.stats.record_reply("?", 0.0, TOO_LARGE)
        return None

    def _forward_replies(self) -> None:
        while True:
            try:
                frames = self.replies.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            self.router.send_multipart(frames, copy=False)

    # ---- one request ---------------------------------------------------------------------------
    def _handle(self, frames: list[zmq.Frame]) -> None:
        received = time.perf_counter()
        envelope, body = split_envelope(frames)
        wire = wire_of(body)
        msg: Any = None
        cmd = "?"
        session: str | None = None
        try:
            if not body:
                raise bad_request("expected a message after the envelope, got no frames")
            msg = decode_message(body, self.limits)
            request = parse_request(msg, self.policy.spec, self.limits)
            decode_ms = (time.perf_counter() - received) * 1000.0
            cmd = request.cmd
            session = request.session or identity_session(envelope[0])
            if cmd != "predict" and self.batcher.pending_for_peer(envelope[0]) >= self.config.max_queue:
                raise ProtocolError(OVERLOADED, f"this connection has {self.config.max_queue} requests "
                                    "waiting for their replies; read them before sending more")
            reply = self._dispatch(request, envelope, received, decode_ms, wire)
        except ProtocolError as exc:
            reply = exc.reply(request_id_of(msg))
        except Exception as exc:  # a bug must cost one reply, not the server
            log.exception("request failed")
            reply = error_reply(INTERNAL, f"{type(exc).__name__}: {exc}", request_id=request_id_of(msg))
        if reply is None:  # queued for the inference worker, which replies
            return
        code = reply.get("code") if reply.get("status") == "error" else None
        # A closed session's hook (its Rerun recording ends) runs after the session's last predict
        # was answered, where its reply leaves.
        after = (lambda: self._on_close(session)) if cmd == "close" and reply.get("closed") else None
        if self.batcher.pending(session, envelope[0]) and code != OVERLOADED:
            # Behind this session's or this connection's queued predicts: the reply waits its turn,
            # so a connection's replies leave in the order its requests arrived.
            self.batcher.submit(Job(envelope=envelope, session=session or f"\x00reply-{id(reply)}",
                                    received=received, cmd=cmd, reply=reply, wire=wire, after=after))
            return
        if after is not None:
            after()
        self._forward_replies()  # worker replies already handed over go first
        self.router.send_multipart([*envelope, *encode_body(reply, wire)], copy=False)
        self.stats.record_reply(cmd, (time.perf_counter() - received) * 1000.0, code)
        if code is not None and code != BAD_REQUEST:
            log.info("%s -> %s: %s", cmd, code, reply.get("message"))

    def _dispatch(self, request: Request, envelope: list[bytes], received: float,
                  decode_ms: float, wire: str) -> dict[str, Any] | None:
        name = request.session or identity_session(envelope[0])
        if request.cmd == "info":
            return ok_reply(request.id, **self.info())
        if request.cmd == "ping":
            return ok_reply(request.id, time=time.time())
        if request.cmd == "reset":
            assert isinstance(request, ResetRequest)
            session = self.sessions.open(name)
            session.reset(request.robot, request.prompt, request.tactile_views)
            return ok_reply(request.id, session=name)
        if request.cmd == "close":  # `_handle` runs on_close once the session's last reply has gone
            return ok_reply(request.id, session=name, closed=self.sessions.close(name))
        assert isinstance(request, PredictRequest)
        return self._predict(request, name, envelope, received, decode_ms, wire)

    def _predict(self, request: PredictRequest, name: str, envelope: list[bytes], received: float,
                 decode_ms: float, wire: str) -> None:
        if not self.batcher.has_room():
            raise ProtocolError(OVERLOADED, f"{self.batcher.queued()} predicts are queued (limit "
                                f"{self.config.max_queue}); retry later")
        created = name not in self.sessions
        session = self.sessions.open(name)
        implicit = not session.was_reset
        if implicit:
            session.reset(None, None, None)
        started = time.perf_counter()
        noise = self._rng.standard_normal((self.policy.spec.action_horizon, self.policy.spec.action_dim)) \
            .astype(np.float32)
        try:
            if request.probe is None and self.config.probe is not None:
                request.probe = self.config.probe
            observation = self.policy.prepare(request, session, noise)
        except ProtocolError:  # a refused request changes no session
            if created:
                self.sessions.close(name)
            elif implicit:
                session.was_reset = False
            raise
        job = Job(envelope=envelope, session=name, received=received, request=request,
                  observation=observation, step=session.step,
                  captured=list(observation.tactile.captured) if observation.tactile else [],
                  implicit_reset=implicit, decode_ms=decode_ms, wire=wire,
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
