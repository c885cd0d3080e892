"""The wire layer shared by `n0-serve` and a fleet's front doors: the ROUTER socket, bounded
receive, one book of connections (numbering, admission, replies released in arrival order) and a
guard over the TCP connections themselves.

Nothing here decodes a request: the thread that owns the socket only counts frames and bytes,
so no peer can make it slow (decoding happens on the readers, `server.readers`).

Envelopes: `[identity, b"", body...]` (REQ, or a DEALER sending an empty delimiter) and
`[identity, body...]` (plain DEALER); the reply goes back in the envelope the request came in.
"""

from __future__ import annotations

import contextlib
import logging
import os
import resource
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zmq
from zmq.utils.monitor import parse_monitor_message

from client.codec import Limits, packb, unpackb
from client.protocol import OVERLOADED, TOO_LARGE, encode_body, error_reply, wire_of
from server.config import ServerConfig

log = logging.getLogger(__name__)

RCVHWM = 64  # messages libzmq queues per connection before it stops reading it (TCP back-pressure)
FD_RESERVE = 64  # descriptors kept for everything but connections (files, inproc pipes, Ray, Redis)
QUIET_S = 5.0  # a connection that has sent a message within this long is never closed to make room


def make_router(ctx: zmq.Context, config: ServerConfig,
                before_bind: Callable[[zmq.Socket], None] | None = None) -> zmq.Socket:
    """The ROUTER socket with the bounds of docs/security.md, bound to `config.bind`."""
    router = ctx.socket(zmq.ROUTER)
    router.setsockopt(zmq.LINGER, 1000)
    # Larger frames are dropped by libzmq (and the peer disconnected) before the application sees them.
    router.setsockopt(zmq.MAXMSGSIZE, 2 * config.max_message_bytes + (1 << 16))
    router.setsockopt(zmq.RCVHWM, RCVHWM)
    # Dead peers and half-open connections: ZMTP pings, and a handshake that must finish in time.
    heartbeat_ms = max(1, int(config.heartbeat_s * 1000))
    router.setsockopt(zmq.HEARTBEAT_IVL, heartbeat_ms)
    router.setsockopt(zmq.HEARTBEAT_TIMEOUT, 3 * heartbeat_ms)
    router.setsockopt(zmq.HANDSHAKE_IVL, 10_000)
    if before_bind is not None:
        before_bind(router)
    router.bind(config.bind)
    return router


# ---------------------------------------------------------------------------------------------
# The relay: a fleet's front door -> a replica's data endpoint
#
# A door forwards a client's body frames unchanged behind one header frame, on a DEALER socket:
# the replica's ROUTER receives `[door, b"", header, body...]` and replies `[door, b"", ref, reply...]`.
# The header names the client connection (which the replica orders and bounds by, as n0-serve
# would), who owns the sessions it creates, the session name the door routed it by, whether the
# door has just placed the session there, the last step (and episode) the door saw, and the token
# (a replica serves only its doors).

RELAY_HEADER_BYTES = 2048
RELAY_FIELDS = {"ref": int, "peer": bytes, "owner": bytes, "session": str, "placed": bool, "last_step": int,
                "last_episode": str, "token": str}


@dataclass(frozen=True)
class RelayHeader:
    ref: int  # the door's number for the request; the reply carries it back
    peer: bytes  # the client connection at the door
    owner: bytes
    session: str
    token: str
    # True until this replica has answered the session through this door: the replica then checks
    # the session store, which it skips while ownership is unchanged.
    placed: bool = True
    last_step: int = -1  # the step of the session's last predict reply the door forwarded (-1: none)
    last_episode: str = ""  # ... and its episode

    def pack(self) -> bytes:
        return packb({"ref": self.ref, "peer": self.peer, "owner": self.owner, "session": self.session,
                      "placed": self.placed, "last_step": self.last_step, "last_episode": self.last_episode,
                      "token": self.token})


def parse_relay_header(frame: Any) -> RelayHeader:
    """A relay header frame -> RelayHeader; ValueError saying what is wrong."""
    data = _bytes(frame)
    if len(data) > RELAY_HEADER_BYTES:
        raise ValueError(f"relay header is {len(data)} bytes (limit {RELAY_HEADER_BYTES})")
    try:
        fields = unpackb(data, Limits(max_message_bytes=RELAY_HEADER_BYTES, max_map_len=8, max_depth=2))
    except ValueError as exc:
        raise ValueError(f"relay header does not decode: {exc}") from None
    if not isinstance(fields, dict) or set(fields) != set(RELAY_FIELDS):
        raise ValueError(f"relay header must hold exactly {sorted(RELAY_FIELDS)}")
    for name, kind in RELAY_FIELDS.items():
        if not isinstance(fields[name], kind) or (kind is not bool and isinstance(fields[name], bool)):
            raise ValueError(f"relay header field {name!r} must be {kind.__name__}")
    return RelayHeader(**fields)


def relay_reply_ref(ref: int) -> bytes:
    return packb(ref)


def is_tcp_endpoint(value: Any) -> bool:
    """`tcp://HOST:PORT`, as a replica publishes its endpoints (what a door connects to or hands on)."""
    return (isinstance(value, str) and value.startswith("tcp://") and len(value) <= 256
            and value.rsplit(":", 1)[-1].isdigit())


def split_envelope(frames: list[Any]) -> tuple[list[bytes], list[Any]]:
    """ROUTER frames (bytes or zmq.Frames) -> (envelope to reply with, as bytes; body frames)."""
    if len(frames) >= 3 and len(frames[1]) == 0:  # a body frame is never empty: the delimiter
        return [_bytes(frames[0]), b""], frames[2:]
    return [_bytes(frames[0])], frames[1:]


def _bytes(frame: Any) -> bytes:
    return frame.bytes if isinstance(frame, zmq.Frame) else frame


def receive_bounded(sock: zmq.Socket, limits: Limits) -> tuple[list[zmq.Frame], list[Any] | None]:
    """One message whose first frame is ready, read frame by frame: frames past the most a request
    can hold (routing identity, delimiter, header and `max_frames` array frames) are read and
    dropped one at a time, empty ones included, so a message of a million frames never becomes a
    million objects. (frames, None), or (the frames kept, the `too_large` reply to send)."""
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
    if dropped:
        envelope, body = split_envelope(frames)
        reply = error_reply(TOO_LARGE, f"message has more than {limits.max_frames} array frames "
                            f"({len(frames) + dropped - len(envelope) - 1} after the header)")
        return frames, [*envelope, *encode_body(reply, wire_of(body))]
    body_bytes = sum(len(f) for f in frames[1:])
    if body_bytes > limits.max_message_bytes:
        envelope, body = split_envelope(frames)
        reply = error_reply(TOO_LARGE, f"message is {body_bytes} bytes (limit {limits.max_message_bytes})")
        return frames, [*envelope, *encode_body(reply, wire_of(body))]
    return frames, None


# ---------------------------------------------------------------------------------------------
# The connection book


@dataclass
class _Connection:
    next_in: int = 0
    next_out: int = 0
    nbytes: int = 0  # bytes its admitted requests hold until their replies leave
    charges: dict[int, int] = field(default_factory=dict)  # seq -> bytes charged to it
    held: dict[int, tuple[list[Any], Callable[[], None] | None]] = field(default_factory=dict)


class ConnectionBook:
    """Every connection's requests, numbered as they arrive; their replies released in that order,
    whoever makes them; and what a connection may have in flight.

    A request is admitted (`admit`, on the thread that owns the socket) within two bounds: replies
    not yet sent (`max_outstanding` a connection) and bytes held until its reply leaves (all
    connections `max_bytes`, one connection a quarter of it). A refused request gets its
    `overloaded` reply at once and takes no number. Decoding can grow what a request holds
    (`charge`, from any thread). `deliver` (socket thread) sends a reply once every earlier one
    of its connection has gone; `send(frames)` puts it on the wire."""

    def __init__(self, send: Callable[[list[Any]], None], max_outstanding: int, max_bytes: int) -> None:
        self._send = send
        self.max_outstanding = max_outstanding
        self.max_bytes = max_bytes
        self.max_connection_bytes = max(1, max_bytes // 4)
        self._connections: dict[bytes, _Connection] = {}
        self._bytes = 0
        self._lock = threading.Lock()  # charges come from reader threads
        self.refused = 0

    def __len__(self) -> int:
        return len(self._connections)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def outstanding(self, peer: bytes) -> int:
        conn = self._connections.get(peer)
        return conn.next_in - conn.next_out if conn is not None else 0

    def admit(self, peer: bytes, nbytes: int) -> int | str:
        """The request's number among its connection's, or why it is refused (the message of its
        `overloaded` reply)."""
        with self._lock:
            conn = self._connections.get(peer)
            outstanding = conn.next_in - conn.next_out if conn is not None else 0
            if outstanding >= self.max_outstanding:
                return (f"this connection has {outstanding} replies not yet sent (limit "
                        f"{self.max_outstanding}); read them before sending more")
            refusal = self._why_full(conn, nbytes)
            if refusal is not None:
                return refusal
            if conn is None:
                conn = self._connections[peer] = _Connection()
            seq = conn.next_in
            conn.next_in += 1
            self._charge(conn, seq, nbytes)
            return seq

    def charge(self, peer: bytes, seq: int, nbytes: int) -> str | None:
        """Add `nbytes` to what request `seq` holds (its decoded arrays), or say why that is refused."""
        with self._lock:
            conn = self._connections.get(peer)
            if conn is None or seq not in conn.charges:
                return None  # already answered
            refusal = self._why_full(conn, nbytes, held_by_request=conn.charges[seq])
            if refusal is None:
                self._charge(conn, seq, nbytes)
            return refusal

    def _why_full(self, conn: _Connection | None, nbytes: int, held_by_request: int = 0) -> str | None:
        held = conn.nbytes if conn is not None else 0
        # A connection's one request may be as large as any request may be; a second must fit its share.
        if held - held_by_request and held + nbytes > self.max_connection_bytes:
            return (f"this connection's requests hold {held >> 20} MiB (limit "
                    f"{self.max_connection_bytes >> 20} MiB a connection); read the replies before sending "
                    "more")
        if self._bytes - held_by_request and self._bytes + nbytes > self.max_bytes:
            return (f"requests in flight hold {self._bytes >> 20} MiB (limit {self.max_bytes >> 20} MiB); "
                    "retry later")
        return None

    def _charge(self, conn: _Connection, seq: int, nbytes: int) -> None:
        conn.charges[seq] = conn.charges.get(seq, 0) + nbytes
        conn.nbytes += nbytes
        self._bytes += nbytes

    def refuse(self, envelope: list[bytes], body: list[Any], message: str, request_id: Any = None) -> None:
        """Answer a request that was not admitted: it leaves at once, ahead of replies still owed to
        that connection (docs/protocol.md)."""
        self.refused += 1
        self._send([*envelope, *encode_body(error_reply(OVERLOADED, message, request_id=request_id),
                                            wire_of(body))])

    def deliver(self, peer: bytes, seq: int, frames: list[Any],
                after: Callable[[], None] | None = None) -> None:
        """Send the reply to a connection's `seq`-th request once every earlier one has been sent;
        `after` runs as it leaves. Held replies are bounded by `max_outstanding`."""
        conn = self._connections.get(peer)
        if conn is None or seq < conn.next_out or seq >= conn.next_in or seq in conn.held:
            # Cannot happen: every admitted request is answered once. A second answer is a bug, and is
            # dropped rather than sent out of order.
            log.error("a second reply to one request was dropped (seq %d)", seq)
            return
        if seq != conn.next_out:
            conn.held[seq] = (frames, after)
            return
        while True:
            if after is not None:
                try:
                    after()
                except Exception:  # a hook's failure is logged; the reply still goes
                    log.exception("a reply's hook failed")
            self._send(frames)
            with self._lock:
                released = conn.charges.pop(conn.next_out, 0)
                conn.nbytes -= released
                self._bytes -= released
                conn.next_out += 1
                if conn.next_out not in conn.held:
                    if conn.next_out == conn.next_in:  # nothing outstanding: forget the connection
                        del self._connections[peer]
                    return
            frames, after = conn.held.pop(conn.next_out)


# ---------------------------------------------------------------------------------------------
# The TCP connections themselves


def raise_fd_limit() -> int:
    """Raise this process's descriptor limit to its hard limit where the OS allows; the soft limit."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or hard > soft:
        target = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 16)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError) as exc:
            log.warning("cannot raise the file-descriptor limit from %d to %d: %s", soft, target, exc)
    return soft


def connection_limit(requested: int) -> int:
    """`requested`, kept below the descriptor limit (raised first) with room for everything else."""
    soft = raise_fd_limit()
    allowed = max(1, soft - FD_RESERVE)
    if requested > allowed:
        log.warning("--max-connections %d is above what the file-descriptor limit (%d) allows; using %d",
                    requested, soft, allowed)
        return allowed
    return requested


@dataclass
class _Peer:
    address: tuple | None  # the TCP peer's address at accept time (None: not a TCP socket)
    accepted: float
    last_message: float
    identity: bytes | None = None


class ConnectionGuard:
    """Counts the ROUTER's accepted connections (a socket monitor) and closes those it must: beyond
    `max_connections`, the quietest one (`_make_room`: idle connections cannot lock robots out),
    and one that has sent no complete message for `idle_timeout_s` while nothing is owed to it
    (idle, or a slowloris trickling one huge message). Closing is a TCP shutdown of the
    connection's descriptor (libzmq then closes it itself; a ZeroMQ client reconnects by itself).
    Runs on the thread that owns the socket."""

    def __init__(self, router: zmq.Socket, max_connections: int, idle_timeout_s: float,
                 outstanding: Callable[[bytes], int], clock: Callable[[], float] = time.monotonic) -> None:
        self.max_connections = max_connections
        self.idle_timeout_s = idle_timeout_s
        self._outstanding = outstanding
        self._clock = clock
        endpoint = router.getsockopt_string(zmq.LAST_ENDPOINT)
        # Only connections accepted on this TCP port are ever closed (a descriptor number is reused).
        self._port = int(endpoint.rsplit(":", 1)[1]) if endpoint.startswith("tcp://") else None
        self._router = router
        self.monitor = router.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED)
        self._peers: dict[int, _Peer] = {}
        self.refused = 0  # connections closed over the limit
        self.timed_out = 0  # connections closed idle
        self._next_sweep = 0.0

    def __len__(self) -> int:
        return len(self._peers)

    def events(self) -> None:
        """Take the monitor's events (call when its socket is readable), then make room."""
        while True:
            try:
                event = parse_monitor_message(self.monitor.recv_multipart(zmq.NOBLOCK))
            except zmq.Again:
                break
            fd = int(event["value"])
            if event["event"] == zmq.EVENT_ACCEPTED:
                now = self._clock()
                self._peers[fd] = _Peer(_peer_address(fd), now, now)
            elif event["event"] == zmq.EVENT_DISCONNECTED:
                self._peers.pop(fd, None)
        while len(self._peers) > self.max_connections:
            self._make_room()

    def _make_room(self) -> None:
        """Over the limit: close the oldest connection that has never sent a complete message (idle
        or trickling peers), else the one silent longest (past `QUIET_S`) and owed nothing, else the
        newest. A robot in its control loop is never chosen while such connections exist."""
        now = self._clock()
        never = [(peer.accepted, fd) for fd, peer in self._peers.items() if peer.identity is None]
        quiet = [(peer.last_message, fd) for fd, peer in self._peers.items()
                 if peer.identity is not None and now - peer.last_message > QUIET_S
                 and not self._outstanding(peer.identity)]
        if never:
            fd = min(never)[1]
        elif quiet:
            fd = min(quiet)[1]
        else:
            fd = max(self._peers, key=lambda k: self._peers[k].accepted)
        self.refused += 1
        if self.refused == 1 or self.refused % 100 == 0:
            log.warning("connection limit %d reached: closing the quietest connection (%d so far)",
                        self.max_connections, self.refused)
        self._close(fd)

    def seen(self, frame: zmq.Frame, identity: bytes) -> None:
        """A complete message arrived on `frame`'s connection."""
        try:
            fd = frame.get(zmq.SRCFD)
        except zmq.ZMQError:
            return
        peer = self._peers.get(fd)
        if peer is not None:
            peer.last_message = self._clock()
            peer.identity = identity

    def sweep(self) -> None:
        """Close connections idle past the timeout (at most once a second)."""
        now = self._clock()
        if now < self._next_sweep:
            return
        self._next_sweep = now + 1.0
        self.events()  # current before deciding: a descriptor may have been closed and reused
        cutoff = now - self.idle_timeout_s
        for fd, peer in list(self._peers.items()):
            if peer.last_message >= cutoff:
                continue
            if peer.identity is not None and self._outstanding(peer.identity):
                continue  # its replies are still being made
            self.timed_out += 1
            log.info("closing a connection idle for %.0f s (%s)", now - peer.last_message,
                     _describe_address(peer.address))
            self._close(fd)

    def _close(self, fd: int) -> None:
        """Shut the connection down (libzmq then closes it and the peer's client reconnects); it is
        forgotten here at once. Only a descriptor that is still a connection accepted on this port,
        to the same peer, is touched."""
        peer = self._peers.pop(fd, None)
        if self._port is None:
            return
        try:
            with _duplicate(fd) as sock:
                local = _safe_sockname(sock)
                if local is None or local[1] != self._port:
                    return
                if peer is not None and peer.address is not None and _safe_peername(sock) != peer.address:
                    return
                sock.shutdown(socket.SHUT_RDWR)
        except OSError as exc:  # already closed by libzmq
            log.debug("could not close connection fd %d: %s", fd, exc)

    def stats(self) -> dict[str, int]:
        return {"connections": len(self._peers), "max_connections": self.max_connections,
                "connections_refused": self.refused, "connections_timed_out": self.timed_out}

    def close(self) -> None:
        # Monitoring stops before its socket closes: libzmq's I/O thread would otherwise block for
        # good sending the router's next event (a connection dropped as it closes) to a closed monitor,
        # and with it every socket of the process's context.
        self._router.disable_monitor()
        self.monitor.close(linger=0)


def _peer_address(fd: int) -> tuple | None:
    try:
        with _duplicate(fd) as sock:
            return _safe_peername(sock)
    except OSError:
        return None


def _duplicate(fd: int) -> socket.socket:
    """A socket object over a duplicate of `fd` (its family read from the descriptor)."""
    dup = os.dup(fd)
    try:
        return socket.socket(fileno=dup)
    except OSError:
        os.close(dup)
        raise


def _safe_sockname(sock: socket.socket) -> tuple | None:
    with contextlib.suppress(OSError):
        name = sock.getsockname()
        return tuple(name) if isinstance(name, tuple) else None
    return None


def _safe_peername(sock: socket.socket) -> tuple | None:
    with contextlib.suppress(OSError):
        name = sock.getpeername()
        return tuple(name) if isinstance(name, tuple) else (name,)
    return None


def _describe_address(address: tuple | None) -> str:
    return ":".join(str(a) for a in address[:2]) if address else "not TCP"
