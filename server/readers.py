"""Request readers: the threads that decode and preprocess requests off the socket thread.

Decoding a request (msgpack, PNG/JPEG, resizing) costs time the sender chooses, within the codec's
bounds; on the thread that owns the ROUTER socket it would hold up every `ping` and every other
connection's replies. So the socket thread only numbers messages and hands them here:

- **per connection in order**: each connection's messages wait in its own FIFO and are read one at
  a time, so its requests are applied, and its replies leave, in the order they arrived;
- **fair by cost**: readers take the ready connection that has used the least reader CPU (start-time
  fair queueing over each message's measured thread time), so a connection sending costly messages
  falls behind one sending cheap ones, and a bystander waits at most for the messages already being
  read, whatever the number of hostile connections;
- **a control lane**: a small message (at most `small_bytes`, such as `ping`, `info`, `reset` or
  `close`) is read by a thread of its own, so control commands never wait behind image decoding; a
  small message that turns out to be a predict is handed back to the other readers, in its place.

Bounds (what a connection may have waiting) are the connection book's (`server.wire`), applied
before a message is handed here.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

SMALL_BYTES = 4096
# General readers run this much nicer than the rest of the process: decoding a peer's images then
# yields the CPU to the inference worker and the socket thread, so costly requests slow their own
# sender, not everyone's inference (two shared cores would otherwise be split three ways).
READER_NICE = 10
MIN_COST_S = 1e-5  # a message's cost is at least this (so a flood of free messages is still ordered)


@dataclass
class Message:
    envelope: list[bytes]
    body: list[Any]  # the body frames (zero-copy zmq.Frames)
    received: float  # perf_counter() on arrival
    nbytes: int
    seq: int = 0  # its place among its connection's requests (replies leave in this order)
    owner: bytes = b""  # who creates its sessions: its CURVE key (CURVE on), else its connection
    reply: Callable[..., None] | None = None  # set by the transport: reply(dict, after=None), once
    # A relayed message (a fleet replica's data endpoint): the client connection behind the front
    # door, which orders and bounds it, and the session name the door routed it by.
    relayed_from: bytes = b""
    session: str | None = None
    placed: bool = True  # the door has just placed the session here (see server.wire.RelayHeader)
    last_step: int = -1
    last_episode: str = ""

    @property
    def placement(self) -> tuple[bool, int, str]:
        return self.placed, self.last_step, self.last_episode

    @property
    def peer(self) -> bytes:
        """The connection it is ordered, bounded and answered by: the client's own."""
        return self.relayed_from or self.envelope[0]


class RequestReaders:
    """`threads` general readers running `handle(message)` and one control reader running
    `control(message) -> bool` (False: hand the message to the general readers). Both must answer
    their message (through `message.reply`) or raise; `on_failure(message)` answers one whose
    handler raised."""

    def __init__(self, handle: Callable[[Message], None], control: Callable[[Message], bool],
                 threads: int = 2, small_bytes: int = SMALL_BYTES,
                 on_failure: Callable[[Message], None] | None = None, nice: int = READER_NICE) -> None:
        """`nice`: how much nicer the general readers run than the process (0 where reading is
        the process's only work, as in a fleet's front door)."""
        if threads < 1:
            raise ValueError("threads must be at least 1")
        self._handle = handle
        self._control = control
        self._nice = nice
        self._on_failure = on_failure
        self.small_bytes = small_bytes
        self._cond = threading.Condition()
        self._waiting: dict[bytes, deque[Message]] = {}  # per connection, in arrival order
        self._busy: set[bytes] = set()  # connections one of whose messages is being read
        self._control_ready: deque[bytes] = deque()  # connections whose next message is small
        self._ready: list[tuple[float, int, bytes]] = []  # (start tag, arrival, connection): heap
        self._finish: dict[bytes, float] = {}  # each connection's finish tag (reader seconds)
        self._deferred: set[int] = set()  # ids of small messages the control lane handed back
        self._vtime = 0.0  # start tag of the message most recently taken
        self._arrivals = itertools.count()
        self._stopping = False
        self._threads = [threading.Thread(target=self._run, args=(False,), name=f"request-reader-{i}",
                                          daemon=True) for i in range(threads)]
        self._threads.append(threading.Thread(target=self._run, args=(True,), name="control-reader",
                                              daemon=True))

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def stop(self, timeout_s: float = 10.0) -> list[Message]:
        """Stop after the messages being read; returns those still waiting (not read)."""
        with self._cond:
            self._stopping = True
            left = [m for queue in self._waiting.values() for m in queue]
            self._waiting.clear()
            self._control_ready.clear()
            self._ready.clear()
            self._cond.notify_all()
        for thread in self._threads:
            thread.join(timeout_s)
        return left

    def in_flight(self, peer: bytes) -> int:
        with self._cond:
            return len(self._waiting.get(peer, ())) + (peer in self._busy)

    # ---- socket thread -------------------------------------------------------------------------
    def submit(self, message: Message) -> bool:
        """Queue `message` behind its connection's others; False when stopping (not queued)."""
        peer = message.peer
        with self._cond:
            if self._stopping:
                return False
            queue = self._waiting.get(peer)
            if queue is None:
                queue = self._waiting[peer] = deque()
            queue.append(message)
            if len(queue) == 1 and peer not in self._busy:
                self._make_ready(peer)
            return True

    def _make_ready(self, peer: bytes) -> None:
        head = self._waiting[peer][0]
        if head.nbytes <= self.small_bytes and id(head) not in self._deferred:
            self._control_ready.append(peer)
        else:
            start = max(self._vtime, self._finish.get(peer, 0.0))
            heapq.heappush(self._ready, (start, next(self._arrivals), peer))
        self._cond.notify_all()

    # ---- reader threads ------------------------------------------------------------------------
    def _take(self, control: bool) -> tuple[bytes, Message] | None:
        with self._cond:
            while True:
                if self._stopping:
                    return None
                if control and self._control_ready:
                    peer = self._control_ready.popleft()
                    break
                if not control and self._ready:
                    start, _, peer = heapq.heappop(self._ready)
                    self._vtime = max(self._vtime, start)
                    break
                self._cond.wait()
            self._busy.add(peer)
            return peer, self._waiting[peer].popleft()

    def _run(self, control: bool) -> None:
        if not control and self._nice:
            _lower_priority(self._nice)
        while True:
            taken = self._take(control)
            if taken is None:
                return
            peer, message = taken
            started = time.thread_time()
            handed_back = False
            try:
                if control:
                    handed_back = not self._control(message)
                else:
                    self._deferred.discard(id(message))
                    self._handle(message)
            except Exception:  # the handlers answer their own errors; this is a bug, kept to one message
                log.exception("a request reader failed")
                if self._on_failure is not None:
                    self._on_failure(message)
            cost = max(time.thread_time() - started, MIN_COST_S)
            with self._cond:
                self._busy.discard(peer)
                if self._stopping:
                    return
                queue = self._waiting[peer]
                if handed_back:  # back at the head of its connection's queue, for a general reader
                    self._deferred.add(id(message))
                    queue.appendleft(message)
                self._finish[peer] = max(self._vtime, self._finish.get(peer, 0.0)) + cost
                if queue:
                    self._make_ready(peer)
                else:
                    del self._waiting[peer]
                    if self._finish[peer] <= self._vtime:  # no credit or debt left to remember
                        del self._finish[peer]
                self._forget_finished()

    def _forget_finished(self) -> None:
        """Drop the finish tags of idle connections the virtual clock has passed (bounded state)."""
        if len(self._finish) > 4 * (len(self._waiting) + 16):
            done = [p for p, tag in self._finish.items() if tag <= self._vtime and p not in self._waiting]
            for peer in done:
                del self._finish[peer]


def _lower_priority(nice: int) -> None:
    """Raise this thread's nice value by `nice` (Linux: per thread); kept as it is elsewhere."""
    if not hasattr(os, "setpriority") or not hasattr(threading, "get_native_id"):
        return
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError as exc:
        log.debug("cannot lower a reader's priority: %s", exc)
