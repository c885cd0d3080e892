"""The inference worker: one thread owns the model and batches predicts of different sessions.

The service core `submit()`s jobs; the worker takes the oldest job, waits up to `batch_wait_s`
(counted from that job's arrival) for jobs of other sessions, runs them as one forward pass of at
most `max_batch` rows, has each reply made (`finish`, the core's) and hands it on (`deliver`, the
shell's). n0-serve and every fleet replica batch with this one class.

Requests of one session run in arrival order: a batch takes only each session's oldest queued
job, so a session's later job waits for the next batch. A worker that dies anyway (a bug past
every handler) is replaced by `watch()`, and the predicts it held are answered `internal`.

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

from client.protocol import INTERNAL, NOT_READY, OVERLOADED, PredictRequest, ProtocolError, error_reply

if TYPE_CHECKING:  # the worker only passes these through; the model stays out of this module
    from server.policy import ModelInputs, Outcome

log = logging.getLogger(__name__)


@dataclass(eq=False)  # compared by identity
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
    implicit_reason: str | None = None  # why, when implicit_reset (the reply says it)
    episode: str = ""  # the session's episode id (the reply carries it)
    decode_ms: float = 0.0
    preprocess_ms: float = 0.0
    enqueued: float = 0.0
    wire: str = "msgpack"  # the request's wire mode, which the reply uses
    arrival: int = 0  # the batcher's arrival number
    reply_to: Any = None  # where the shell sends the reply (n0-serve: the message; a replica: a future)

    @property
    def rows(self) -> int:
        return self.observation.rows

    @property
    def peer(self) -> bytes:
        """The connection the reply goes to (its routing identity): replies to it keep arrival order."""
        return self.envelope[0]


class Batcher:
    """The inference queue and its worker thread, the one batching policy of every server: n0-serve
    and each fleet replica run one. `finish(job, outcome, timing, rows)` makes a job's reply (the
    service core's ladder around it); `deliver(job, reply)` hands the reply on (any thread may
    receive it: the transport's outbox, or a replica's event loop)."""

    def __init__(self, infer: Callable[[list[ModelInputs]], list[Outcome]],
                 finish: Callable[[Job, Outcome, dict[str, float], int], dict[str, Any]],
                 deliver: Callable[[Job, dict[str, Any]], None], max_batch: int = 8,
                 batch_wait_s: float = 0.002, max_queue: int = 256, max_bytes: int = 1 << 30,
                 on_batch: Callable[[int], None] | None = None) -> None:
        if max_batch < 1:
            raise ValueError("max_batch must be at least 1")
        self._infer = infer
        self._finish = finish
        self._deliver = deliver
        self.max_batch = max_batch
        self.batch_wait_s = batch_wait_s
        self.max_queue = max_queue
        self.max_bytes = max_bytes
        self._bytes = 0
        self._bytes_by_peer: dict[bytes, int] = {}
        self._on_batch = on_batch or (lambda rows: None)
        # The queue: each session's jobs in arrival order, and a heap of the sessions' first jobs by
        # arrival, so taking a batch costs O(log n) a job, whatever is queued.
        self._by_session: dict[str, deque[Job]] = {}
        self._heads: list[tuple[int, str]] = []  # (arrival number of a session's first job, session)
        self._head_rows = 0  # rows of the sessions' first jobs: what the next batch could hold
        self._count = 0
        self._arrivals = itertools.count()
        self._pending_by_peer: dict[bytes, int] = {}
        self._running: list[Job] = []  # the batch the worker holds (answered by the watchdog if it dies)
        self._cond = threading.Condition()
        self._stopping = False
        self.restarts = 0
        self._thread = self._new_thread()

    def _new_thread(self) -> threading.Thread:
        return threading.Thread(target=self._run, name="inference-worker", daemon=True)

    # ---- callers ---------------------------------------------------------------------------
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
        with self._cond:
            left = sorted((job for jobs in self._by_session.values() for job in jobs),
                          key=lambda job: job.arrival)
            self._by_session, self._heads, self._head_rows, self._count = {}, [], 0, 0
        for job in left:
            self._answer(job, error_reply(NOT_READY, "the server is shutting down; request not run",
                                          request_id=job.request.id))

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def watch(self) -> bool:
        """The watchdog (call periodically): a worker that died anyway is replaced, and the batch it
        held is answered `internal`. True when it restarted one."""
        with self._cond:
            if self._stopping or self._thread.is_alive() or not self._thread.ident:
                return False
            lost, self._running = self._running, []
            self.restarts += 1
            self._thread = self._new_thread()
            self._thread.start()
        log.error("the inference worker died; restarted it (restart %d), answering the %d predict(s) it held",
                  self.restarts, len(lost))
        for job in lost:
            self._answer(job, error_reply(INTERNAL, "the inference worker failed while running this "
                                          "predict (a server bug; see its log); it was restarted",
                                          request_id=job.request.id))
        return True

    # ---- worker thread ---------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            batch = self._next_batch()
            if batch is None:
                return
            self._process(batch)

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
            batch = self._take_batch()
            self._running = list(batch)
            return batch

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

    def _process(self, batch: list[Job]) -> None:
        started = time.perf_counter()
        try:
            outcomes = self._infer([job.observation for job in batch])
        except Exception as exc:  # one failed forward must not take the server down; every job is answered
            log.exception("inference failed for a batch of %d", len(batch))
            for job in batch:
                self._answer(job, error_reply(INTERNAL, f"inference failed: {type(exc).__name__}: {exc}",
                                              request_id=job.request.id))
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
            self._answer(job, self._finish(job, outcome, timing, rows))

    def _answer(self, job: Job, reply: dict[str, Any]) -> None:
        with self._cond:
            if job in self._running:
                self._running.remove(job)
            self._bytes -= job.nbytes
            for counts, by in ((self._pending_by_peer, 1), (self._bytes_by_peer, job.nbytes)):
                left = counts.get(job.peer, by) - by
                if left > 0:
                    counts[job.peer] = left
                else:
                    counts.pop(job.peer, None)
        self._deliver(job, reply)
