"""Request readers: the threads that decode and preprocess requests off the socket thread.

Decoding a request (msgpack, PNG/JPEG, resizing) costs time the attacker chooses, within the codec's
bounds; on the thread that owns the ROUTER socket it would hold up every `ping` and every other
connection's replies. So the socket thread keeps only the small messages (control commands) of
connections with nothing in flight, and hands everything else to a few reader threads:

- **per connection in order**: each connection's messages wait in its own FIFO and are read one at
  a time, so its requests are applied, and its replies leave, in the order they arrived;
- **fair between connections**: readers take the connections with work round-robin, one message
  each, so a flood from one connection delays another's request by at most one of the flood's;
- **bounded**: a connection may have `max_per_connection` messages waiting, and the bytes waiting
  (all connections, and one connection: a quarter of it) are bounded; past a bound the message is
  refused at once (`overloaded`, saying which bound) and dropped, never buffered.

Replies made by a reader go into an outbox the socket thread drains (woken through an inproc
socket); it releases every connection's replies in arrival order, whoever made them.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zmq

log = logging.getLogger(__name__)


@dataclass
class Message:
    envelope: list[bytes]
    body: list[Any]  # the body frames (zero-copy zmq.Frames)
    received: float  # perf_counter() on arrival
    nbytes: int
    seq: int = 0  # its place among its connection's requests (replies leave in this order)


class RequestReaders:
    """`threads` readers running `handle(message, send)`; `send(peer, seq, frames, after)` puts a
    reply in the outbox. `admit()` (socket thread) queues a message or says why it is refused."""

    def __init__(self, handle: Callable[[Message, Callable[..., None]], None], ctx: zmq.Context,
                 wake_address: str, threads: int = 2, max_per_connection: int = 16,
                 max_bytes: int = 1 << 30,
                 on_failure: Callable[[Message, Callable[..., None]], None] | None = None) -> None:
        if threads < 1:
            raise ValueError("threads must be at least 1")
        self._handle = handle
        self._on_failure = on_failure  # answers a message whose handler failed (its reply is owed)
        self._ctx = ctx
        self._wake_address = wake_address
        self.max_per_connection = max_per_connection
        self.max_bytes = max_bytes
        self.max_connection_bytes = max(1, max_bytes // 4)
        self._cond = threading.Condition()
        self._waiting: dict[bytes, deque[Message]] = {}  # per connection, in arrival order
        self._ready: deque[bytes] = deque()  # connections with a message waiting and no reader on them
        self._in_flight: dict[bytes, int] = {}  # per connection: waiting + being read
        self._bytes: dict[bytes, int] = {}
        self._total_bytes = 0
        self._outbox: deque[tuple[bytes, int, list[Any], Any]] = deque()
        self._outbox_lock = threading.Lock()
        self._stopping = False
        self._threads = [threading.Thread(target=self._run, name=f"request-reader-{i}", daemon=True)
                         for i in range(threads)]

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def stop(self, timeout_s: float = 10.0) -> list[Message]:
        """Stop after the messages being read; returns those still waiting (not read)."""
        with self._cond:
            self._stopping = True
            left = [m for queue in self._waiting.values() for m in queue]
            self._waiting.clear()
            self._ready.clear()
            self._cond.notify_all()
        for thread in self._threads:
            thread.join(timeout_s)
        return left

    # ---- socket thread -------------------------------------------------------------------------
    def in_flight(self, peer: bytes) -> int:
        """Messages of this connection waiting or being read."""
        with self._cond:
            return self._in_flight.get(peer, 0)

    def admit(self, message: Message) -> str | None:
        """Queue `message`, or return why it is refused (the `overloaded` reply's message)."""
        peer = message.envelope[0]
        with self._cond:
            if self._stopping:
                return "the server is shutting down"
            count = self._in_flight.get(peer, 0)
            if count >= self.max_per_connection:
                return (f"this connection has {count} requests waiting to be read (limit "
                        f"{self.max_per_connection}); read the replies before sending more")
            held = self._bytes.get(peer, 0)
            if count and held + message.nbytes > self.max_connection_bytes:
                return (f"this connection has {held >> 20} MiB of requests waiting to be read (limit "
                        f"{self.max_connection_bytes >> 20} MiB a connection)")
            if self._total_bytes and self._total_bytes + message.nbytes > self.max_bytes:
                return (f"{self._total_bytes >> 20} MiB of requests are waiting to be read (limit "
                        f"{self.max_bytes >> 20} MiB)")
            self._in_flight[peer] = count + 1
            self._bytes[peer] = held + message.nbytes
            self._total_bytes += message.nbytes
            queue = self._waiting.setdefault(peer, deque())
            queue.append(message)
            if count == 0:  # no reader on it and nothing waiting: it joins the round
                self._ready.append(peer)
            self._cond.notify()
            return None

    def drain_outbox(self) -> list[tuple[bytes, int, list[Any], Any]]:
        with self._outbox_lock:
            out = list(self._outbox)
            self._outbox.clear()
        return out

    # ---- reader threads ------------------------------------------------------------------------
    def _run(self) -> None:
        wake = self._ctx.socket(zmq.PUSH)
        wake.setsockopt(zmq.LINGER, 0)
        wake.connect(self._wake_address)

        def send(peer: bytes, seq: int, frames: list[Any], after: Any) -> None:
            with self._outbox_lock:
                self._outbox.append((peer, seq, frames, after))
            with contextlib.suppress(zmq.Again):  # the socket thread has wake-ups queued already
                wake.send(b"", zmq.NOBLOCK)

        try:
            while True:
                with self._cond:
                    while not self._ready and not self._stopping:
                        self._cond.wait()
                    if self._stopping:
                        return
                    peer = self._ready.popleft()
                    message = self._waiting[peer].popleft()
                try:
                    self._handle(message, send)
                except Exception:  # the handler answers its own errors; this is a bug, kept to one message
                    log.exception("a request reader failed")
                    if self._on_failure is not None:
                        self._on_failure(message, send)
                with self._cond:
                    left = self._in_flight[peer] - 1
                    self._bytes[peer] -= message.nbytes
                    self._total_bytes -= message.nbytes
                    if left:
                        self._in_flight[peer] = left
                        self._ready.append(peer)  # its next message, after the other connections'
                    else:
                        del self._in_flight[peer], self._bytes[peer], self._waiting[peer]
                    self._cond.notify()
        finally:
            wake.close()
