"""The inference worker: one thread owns the model and batches predicts of different sessions.

The transport thread `submit()`s jobs; the worker takes the oldest job, waits up to
`batch_wait_s` (counted from that job's arrival) for jobs of other sessions, runs them as one
forward pass of at most `max_batch` rows, and sends each reply back over an inproc PAIR socket
that the transport thread forwards to the ROUTER (only the thread that owns a socket touches it).

Requests of one session are answered in arrival order: a batch takes only each session's
oldest queued job, so a session's later job waits for the next batch. A reset or close that
arrives while a predict of its session is still queued (already applied to the session by the
transport thread) is queued behind it as a ready-made reply, so its reply cannot overtake.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import zmq

from client.protocol import (
    INTERNAL,
    NOT_READY,
    OVERLOADED,
    PredictRequest,
    ProtocolError,
    encode_body,
    error_reply,
    ok_reply,
    to_reference_reply,
)
from kinematics.relative import DEFAULT_CONVENTION

if TYPE_CHECKING:  # the worker only passes these through; the model stays out of this module
    from server.policy import ModelInputs, Outcome

log = logging.getLogger(__name__)


@dataclass
class Job:
    envelope: list[bytes]  # routing frames the reply goes back with
    session: str
    received: float  # perf_counter() when the message arrived
    cmd: str = "predict"
    request: PredictRequest | None = None  # None: a ready-made reply queued for ordering only
    observation: ModelInputs | None = None
    reply: dict[str, Any] | None = None  # the ready-made reply
    step: int = 0
    captured: list[str] = field(default_factory=list)
    implicit_reset: bool = False
    decode_ms: float = 0.0
    preprocess_ms: float = 0.0
    enqueued: float = 0.0
    wire: str = "msgpack"  # the request's wire mode, which the reply uses
    after: Callable[[], None] | None = None  # a ready-made reply's hook, run just before it is sent

    @property
    def rows(self) -> int:
        return self.observation.rows if self.observation is not None else 0

    @property
    def peer(self) -> bytes:
        """The connection the reply goes to (its routing identity): replies to it keep arrival order."""
        return self.envelope[0]


class Batcher:
    """Queue + inference worker thread; replies leave through `reply_address` (inproc PAIR)."""

    def __init__(self, infer: Callable[[list[ModelInputs]], list[Outcome]], ctx: zmq.Context,
                 reply_address: str, max_batch: int = 8, batch_wait_s: float = 0.002, max_queue: int = 256,
                 on_batch: Callable[[int], None] | None = None,
                 on_reply: Callable[[str, float, str | None], None] | None = None,
                 on_result: Callable[[Job, Outcome, dict[str, float]], None] | None = None,
                 action_convention: str = DEFAULT_CONVENTION) -> None:
        if max_batch < 1:
            raise ValueError("max_batch must be at least 1")
        self._infer = infer
        self._ctx = ctx
        self._reply_address = reply_address
        self.max_batch = max_batch
        self.batch_wait_s = batch_wait_s
        self.max_queue = max_queue
        self._on_batch = on_batch or (lambda rows: None)
        self._on_reply = on_reply or (lambda cmd, ms, code: None)
        self._on_result = on_result
        self.action_convention = action_convention  # applied to reference-format replies
        self._queue: list[Job] = []
        self._pending_by_session: dict[str, int] = {}
        self._pending_by_peer: dict[bytes, int] = {}
        self._cond = threading.Condition()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="inference-worker", daemon=True)

    # ---- transport thread ------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def has_room(self) -> bool:
        with self._cond:
            return len(self._queue) < self.max_queue and not self._stopping

    def pending(self, session: str | None = None, peer: bytes | None = None) -> bool:
        """Whether the session, or the connection, has a job queued or running."""
        with self._cond:
            return (session is not None and self._pending_by_session.get(session, 0) > 0) or \
                (peer is not None and self._pending_by_peer.get(peer, 0) > 0)

    def pending_for_peer(self, peer: bytes) -> int:
        """Jobs of one connection queued or running (its replies wait for them, in order)."""
        with self._cond:
            return self._pending_by_peer.get(peer, 0)

    def queued(self) -> int:
        with self._cond:
            return len(self._queue)

    def submit(self, job: Job) -> None:
        with self._cond:
            if self._stopping:
                raise ProtocolError(NOT_READY, "the server is shutting down")
            if job.request is not None and len(self._queue) >= self.max_queue:
                raise ProtocolError(OVERLOADED, f"{len(self._queue)} predicts are queued (limit "
                                    f"{self.max_queue}); retry later")
            job.enqueued = time.perf_counter()
            self._queue.append(job)
            self._pending_by_session[job.session] = self._pending_by_session.get(job.session, 0) + 1
            self._pending_by_peer[job.peer] = self._pending_by_peer.get(job.peer, 0) + 1
            self._cond.notify()

    def stop(self, timeout_s: float = 30.0) -> None:
        """Finish the running batch, answer every queued job `not_ready`, end the thread."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # ---- worker thread ---------------------------------------------------------------------
    def _run(self) -> None:
        sock = self._ctx.socket(zmq.PAIR)
        sock.setsockopt(zmq.LINGER, 1000)
        sock.connect(self._reply_address)
        try:
            while True:
                batch = self._next_batch()
                if batch is None:
                    break
                self._process(sock, batch)
            with self._cond:
                left, self._queue = self._queue, []
            for job in left:
                self._send(sock, job, error_reply(NOT_READY, "the server is shutting down; request not run",
                                                  request_id=_request_id(job)), NOT_READY)
        finally:
            sock.close()

    def _next_batch(self) -> list[Job] | None:
        with self._cond:
            while not self._queue and not self._stopping:
                self._cond.wait()
            if self._stopping:
                return None
            deadline = self._queue[0].enqueued + self.batch_wait_s
            while True:
                batch = self._select()
                remaining = deadline - time.perf_counter()
                if sum(j.rows for j in batch) >= self.max_batch or remaining <= 0 or self._stopping \
                        or batch[-1].request is None:
                    break
                self._cond.wait(remaining)
            chosen = {id(j) for j in batch}
            self._queue = [j for j in self._queue if id(j) not in chosen]
            return batch

    def _select(self) -> list[Job]:
        """Each session's oldest job, oldest first, within max_batch rows (always at least one).

        A job is taken only when every earlier job of its session and of its connection is taken
        with it, so each session's requests run in order and each connection's replies (sent in
        batch order) leave in arrival order. A ready-made reply at the head is taken alone, at once."""
        batch: list[Job] = []
        taken: set[str] = set()  # sessions with a job in this batch: one each
        blocked_sessions: set[str] = set()  # sessions / connections with an earlier job left behind
        blocked_peers: set[bytes] = set()
        rows = 0
        for job in self._queue:
            free = job.session not in taken and job.session not in blocked_sessions \
                and job.peer not in blocked_peers
            if free and job.request is None and not batch:
                return [job]
            if free and job.request is not None and (not batch or rows + job.rows <= self.max_batch):
                batch.append(job)
                taken.add(job.session)
                rows += job.rows
                continue
            blocked_sessions.add(job.session)
            blocked_peers.add(job.peer)
        return batch or [self._queue[0]]

    def _process(self, sock: zmq.Socket, batch: list[Job]) -> None:
        if batch[0].request is None:
            job = batch[0]
            if job.after is not None:
                try:
                    job.after()
                except Exception:  # a hook's failure is logged; the reply still goes
                    log.exception("the hook of a queued %s reply failed", job.cmd)
            self._send(sock, job, job.reply, None)
            return
        started = time.perf_counter()
        try:
            outcomes = self._infer([job.observation for job in batch])
        except Exception as exc:  # one failed forward must not take the server down; every job is answered
            log.exception("inference failed for a batch of %d", len(batch))
            for job in batch:
                self._send(sock, job, error_reply(INTERNAL, f"inference failed: {type(exc).__name__}: {exc}",
                                                  request_id=_request_id(job)), INTERNAL)
            return
        infer_ms = (time.perf_counter() - started) * 1000.0
        rows = sum(job.rows for job in batch)
        self._on_batch(rows)
        for job, outcome in zip(batch, outcomes, strict=True):
            timing = {
                "decode_ms": job.decode_ms,
                "queue_ms": (started - job.enqueued) * 1000.0,
                "preprocess_ms": job.preprocess_ms,
                "infer_ms": infer_ms,
                "total_ms": (time.perf_counter() - job.received) * 1000.0,
            }
            fields: dict[str, Any] = {
                "session": job.session,
                "actions": outcome.actions,
                "step": job.step,
                "baseline_captured": job.captured,
                "implicit_reset": job.implicit_reset,
                "timing": timing,
                "batch": rows,
            }
            if outcome.probe is not None:
                fields["probe"] = outcome.probe
            reply = ok_reply(job.request.id, **fields)
            if job.request.reference:
                reply = to_reference_reply(reply, job.request.state, self.action_convention)
            if self._on_result is not None:  # before the reply: a `close` that follows it comes later
                self._on_result(job, outcome, timing)
            self._send(sock, job, reply, None)

    def _send(self, sock: zmq.Socket, job: Job, reply: dict[str, Any], code: str | None) -> None:
        try:
            body = encode_body(reply, job.wire)
        except (TypeError, ValueError) as exc:  # a reply we cannot encode is our bug: say so
            log.exception("cannot encode a reply")
            code = INTERNAL
            body = encode_body(error_reply(INTERNAL, f"reply could not be encoded: {exc}",
                                           request_id=_request_id(job)), job.wire)
        sock.send_multipart([*job.envelope, *body], copy=False)
        self._on_reply(job.cmd, (time.perf_counter() - job.received) * 1000.0, code)
        with self._cond:
            for counts, key in ((self._pending_by_session, job.session), (self._pending_by_peer, job.peer)):
                left = counts.get(key, 1) - 1
                if left > 0:
                    counts[key] = left
                else:
                    counts.pop(key, None)


def _request_id(job: Job) -> Any:
    if job.request is not None:
        return job.request.id
    return job.reply.get("id") if job.reply else None

