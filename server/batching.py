"""The inference worker: one thread owns the model and batches predicts of different sessions.

The transport thread `submit()`s jobs; the worker takes the oldest job, waits up to
`batch_wait_s` (counted from that job's arrival) for jobs of other sessions, runs them as one
forward pass of at most `max_batch` rows, and sends each reply back over an inproc PAIR socket
that the transport thread forwards to the ROUTER (only the thread that owns a socket touches it).

Requests of one session run in arrival order: a batch takes only each session's oldest queued
job, so a session's later job waits for the next batch. Replies carry their connection's sequence
number; the transport releases each connection's replies in arrival order (server.transport).

Bounds: at most `max_queue` predicts and `max_bytes` of their inputs are queued, and one connection
may hold at most a quarter of the bytes (its count is bounded by the transport); `why_full` says
which bound a refused predict met.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections import deque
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
    request: PredictRequest
    observation: ModelInputs
    seq: int = 0  # the request's place among its connection's (the transport orders replies by it)
    nbytes: int = 0  # memory the job holds (its inputs)
    step: int = 0
    captured: list[str] = field(default_factory=list)
    implicit_reset: bool = False
    episode: str = ""  # the session's episode id (the reply carries it)
    decode_ms: float = 0.0
    preprocess_ms: float = 0.0
    enqueued: float = 0.0
    wire: str = "msgpack"  # the request's wire mode, which the reply uses
    arrival: int = 0  # the batcher's arrival number

    @property
    def rows(self) -> int:
        return self.observation.rows

    @property
    def peer(self) -> bytes:
        """The connection the reply goes to (its routing identity): replies to it keep arrival order."""
        return self.envelope[0]


class Batcher:
    """Queue + inference worker thread; replies leave through `reply_address` (inproc PAIR)."""

    def __init__(self, infer: Callable[[list[ModelInputs]], list[Outcome]], ctx: zmq.Context,
                 reply_address: str, max_batch: int = 8, batch_wait_s: float = 0.002, max_queue: int = 256,
                 max_bytes: int = 1 << 30,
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
        self.max_bytes = max_bytes
        self._bytes = 0
        self._bytes_by_peer: dict[bytes, int] = {}
        self._on_batch = on_batch or (lambda rows: None)
        self._on_reply = on_reply or (lambda cmd, ms, code: None)
        self._on_result = on_result
        self.action_convention = action_convention  # applied to reference-format replies
        # The queue: each session's jobs in arrival order, and a heap of the sessions' first jobs by
        # arrival, so taking a batch costs O(log n) a job, whatever is queued.
        self._by_session: dict[str, deque[Job]] = {}
        self._heads: list[tuple[int, str]] = []  # (arrival number of a session's first job, session)
        self._head_rows = 0  # rows of the sessions' first jobs: what the next batch could hold
        self._count = 0
        self._arrivals = itertools.count()
        self._pending_by_peer: dict[bytes, int] = {}
        self._cond = threading.Condition()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="inference-worker", daemon=True)

    # ---- transport thread ------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def why_full(self, nbytes: int, peer: bytes | None = None) -> str | None:
        """None when a predict of `nbytes` (from `peer`) fits the queue; else what is full."""
        with self._cond:
            return self._why_full(nbytes, peer)

    def _why_full(self, nbytes: int, peer: bytes | None) -> str | None:
        if self._stopping:
            return "the server is shutting down"
        if self._count >= self.max_queue:
            return (f"the inference queue is full: {self._count} predicts of {len(self._pending_by_peer)} "
                    f"connection(s) (limit {self.max_queue}); retry later")
        if self._bytes and self._bytes + nbytes > self.max_bytes:
            return (f"the inference queue holds {self._bytes >> 20} MiB of inputs (limit "
                    f"{self.max_bytes >> 20} MiB); retry later")
        held = self._bytes_by_peer.get(peer, 0) if peer is not None else 0
        if held and held + nbytes > self.max_bytes // 4:
            return (f"this connection's queued predicts hold {held >> 20} MiB of inputs (limit "
                    f"{(self.max_bytes // 4) >> 20} MiB a connection); read the replies before sending more")
        return None

    def pending_for_peer(self, peer: bytes) -> int:
        """Jobs of one connection queued or running."""
        with self._cond:
            return self._pending_by_peer.get(peer, 0)

    def queued(self) -> int:
        with self._cond:
            return self._count

    def submit(self, job: Job) -> None:
        with self._cond:
            full = self._why_full(job.nbytes, job.peer)
            if full is not None:
                raise ProtocolError(NOT_READY if self._stopping else OVERLOADED, full)
            job.enqueued = time.perf_counter()
            job.arrival = next(self._arrivals)
            jobs = self._by_session.get(job.session)
            if jobs is None:
                self._by_session[job.session] = deque([job])
                heapq.heappush(self._heads, (job.arrival, job.session))
                self._head_rows += job.rows
            else:
                jobs.append(job)
            self._count += 1
            self._pending_by_peer[job.peer] = self._pending_by_peer.get(job.peer, 0) + 1
            self._bytes += job.nbytes
            self._bytes_by_peer[job.peer] = self._bytes_by_peer.get(job.peer, 0) + job.nbytes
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
                left = sorted((job for jobs in self._by_session.values() for job in jobs),
                              key=lambda job: job.arrival)
                self._by_session, self._heads, self._head_rows, self._count = {}, [], 0, 0
            for job in left:
                self._send(sock, job, error_reply(NOT_READY, "the server is shutting down; request not run",
                                                  request_id=_request_id(job)), NOT_READY)
        finally:
            sock.close()

    def _next_batch(self) -> list[Job] | None:
        with self._cond:
            while not self._count and not self._stopping:
                self._cond.wait()
            if self._stopping:
                return None
            oldest = self._by_session[self._heads[0][1]][0]  # every session's first job is its oldest
            deadline = oldest.enqueued + self.batch_wait_s
            while self._head_rows < self.max_batch and not self._stopping:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            return self._take_batch()

    def _take_batch(self) -> list[Job]:
        """Sessions' first jobs, oldest first, within max_batch rows (always at least one): a
        session's later job waits for a later batch, so each session's requests run in order."""
        batch: list[Job] = []
        rows = 0
        skipped: list[tuple[int, str]] = []  # heads too wide for the rows left (a probe's two)
        following: list[tuple[int, str]] = []  # the next job of a session taken: for a later batch
        while self._heads and rows < self.max_batch and len(skipped) < self.max_batch:
            head = heapq.heappop(self._heads)
            jobs = self._by_session[head[1]]
            job = jobs[0]
            if batch and rows + job.rows > self.max_batch:
                skipped.append(head)
                continue
            jobs.popleft()
            self._head_rows -= job.rows
            self._count -= 1
            batch.append(job)
            rows += job.rows
            if jobs:
                following.append((jobs[0].arrival, head[1]))
                self._head_rows += jobs[0].rows
            else:
                del self._by_session[head[1]]
        for head in (*skipped, *following):
            heapq.heappush(self._heads, head)
        return batch

    def _process(self, sock: zmq.Socket, batch: list[Job]) -> None:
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
            reply = predict_reply(job.request, job.session, outcome, step=job.step, captured=job.captured,
                                  implicit_reset=job.implicit_reset, episode=job.episode, timing=timing,
                                  rows=rows,
                                  action_convention=self.action_convention)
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
        sock.send_multipart([job.seq.to_bytes(8, "little"), *job.envelope, *body], copy=False)
        self._on_reply("predict", (time.perf_counter() - job.received) * 1000.0, code)
        with self._cond:
            self._bytes -= job.nbytes
            for counts, by in ((self._pending_by_peer, 1), (self._bytes_by_peer, job.nbytes)):
                key = job.peer
                left = counts.get(key, by) - by
                if left > 0:
                    counts[key] = left
                else:
                    counts.pop(key, None)


def predict_reply(request: PredictRequest, session: str, outcome: Outcome, *, step: int, captured: list[str],
                  implicit_reset: bool, episode: str, timing: dict[str, float], rows: int,
                  action_convention: str = DEFAULT_CONVENTION, **extra: Any) -> dict[str, Any]:
    """The reply to one answered predict (protocol v1, or the reference format when it asked in it);
    `extra`: further top-level fields (a fleet names the replica)."""
    fields: dict[str, Any] = {
        "session": session,
        "actions": outcome.actions,
        "step": step,
        "baseline_captured": captured,
        "implicit_reset": implicit_reset,
        "episode": episode,
        "timing": timing,
        "batch": rows,
        **extra,
    }
    if outcome.probe is not None:
        fields["probe"] = outcome.probe
    reply = ok_reply(request.id, **fields)
    if request.reference:
        reply = to_reference_reply(reply, request.state, action_convention)
    return reply


def _request_id(job: Job) -> Any:
    return job.request.id

