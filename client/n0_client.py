"""`N0Client`: the thin, torch-free client of an `n0-serve` policy server.

One DEALER socket, one request in flight at a time, every wait bounded:

* Each attempt waits at most `timeout_s` for its reply (poll, never a blocking recv).
* On a timeout the socket is closed with linger 0 and a fresh one is connected (the ZeroMQ
  guide's Lazy Pirate pattern); the same request, with the same session id and request id, is
  sent again, up to `retries` more times. Then `Timeout` is raised. A request therefore returns
  or raises within about `(retries + 1) * timeout_s`; restoring a lost session (see below) adds
  a reset and one more predict, each with the same bound.
* The first request first pings the server and waits at most `connect_timeout_s` for the answer:
  an address where nothing listens is reported (`Unreachable`) within seconds, while a server that
  answered once and went away gets the whole reconnect budget above.
* Every request carries an `id` that the server echoes; a reply with a different id (a stale
  answer to an earlier request) is discarded and the wait continues.
* Sessions are named by a client-chosen string, so a new socket keeps its session. But after a
  reconnect the client cannot tell a slow server from a restarted one (nor whether a copy of the
  request that was lost on the way already re-captured the baselines), and a predict reply that
  says `implicit_reset` for an episode this client started means the server lost the session
  (restart, expiry). In both cases the client re-issues the episode's `reset` (same robot,
  prompt and tactile views) and asks again, so the chunk comes from a session in a known state.
  The result says so (`session_reset`, and `baseline_recaptured` once the episode had been
  running): the control loop learns that the tactile zero-contact baseline was captured again
  from the current frames, mid-episode. Set `timeout_s` above the server's worst latency so a
  healthy server never triggers this.

* An `n0-fleet` started with `--direct` names, in its doors' reset and predict replies, the
  endpoint of the replica that holds the session (`direct`). The client then sends the session's
  reset, predict and close straight there (`direct=True`, the default), checked once with a ping,
  and goes back to the doors for the request at hand when that endpoint fails: its connection
  drops (the replica died: noticed at once, not after `timeout_s`) or it does not answer in time.
  The door's reply then names the session's new replica. Replies carry the session's episode id,
  so the resent request needs no restore unless the session itself was lost.

Not thread-safe: use one client per control loop.
"""

from __future__ import annotations

import itertools
import logging
import time
import uuid
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zmq

from client import codec, protocol
from kinematics.layout import CONTAINER_DIM

logger = logging.getLogger(__name__)

ENVELOPES = ("delimited", "bare")


N0ClientError = protocol.ClientError  # base class of everything `N0Client` raises
# The server answered with `status: error`: its `code`, `message`, `field` and the `cmd` it answered.
ServerError = protocol.ServerError


class Timeout(N0ClientError):
    """No reply within the timeout, on every attempt."""

    def __init__(self, cmd: str, attempts: int, timeout_s: float, address: str) -> None:
        super().__init__(f"{cmd}: no reply from {address} after {attempts} attempt(s) of "
                         f"{timeout_s:.3g} s each")
        self.cmd = cmd
        self.attempts = attempts
        self.timeout_s = timeout_s
        self.address = address


class Unreachable(Timeout):
    """The first contact with a server got no answer within `connect_timeout_s`: most likely nothing
    listens at the address (or, under CURVE, the keys do not match)."""

    def __init__(self, cmd: str, address: str, timeout_s: float) -> None:
        super().__init__(cmd, 1, timeout_s, address)
        Exception.__init__(self, f"{cmd}: nothing answers at {address} within {timeout_s:.3g} s; is n0-serve "
                           f"running there (and, with CURVE, are the keys right)?")


class SessionLost(N0ClientError):
    """The server lost this client's session mid-episode (`on_session_lost="raise"`): its tactile
    baselines are gone. Re-capturing them now could take a frame in contact as the zero-contact
    reference; the control loop decides (e.g. open the gripper, then `reset()`). `reason` is the
    server's `implicit_reset_reason` where it gave one."""

    def __init__(self, session: str, address: str, reason: str) -> None:
        super().__init__(f"predict: the server at {address} lost session {session!r} mid-episode ({reason}); "
                         "call reset() when the tactile sensors are out of contact")
        self.session = session
        self.reason = reason


class _ConnectionLost(Exception):
    """The direct endpoint's connection dropped while a request waited on it."""


class MalformedReply(N0ClientError):
    """A reply that is not what the protocol promises (undecodable, missing or malformed field)."""

    def __init__(self, cmd: str, message: str, field: str = "") -> None:
        where = f" (field {field!r})" if field else ""
        super().__init__(f"{cmd}: malformed reply{where}: {message}")
        self.cmd = cmd
        self.field = field


@dataclass(frozen=True)
class PredictResult:
    """One predicted chunk and what happened while getting it."""

    actions: np.ndarray  # (H, 32) float32, chunk-relative, unnormalized
    step: int  # the server's episode step counter for this request
    baseline_captured: tuple[str, ...]  # tactile views whose baseline this request captured
    implicit_reset: bool  # the server reset the session itself (it did not know it)
    timing: dict[str, float]  # the server's timing fields + roundtrip_ms, client_overhead_ms, call_ms
    probe: dict[str, Any] | None = None
    reconnected: bool = False  # at least one attempt timed out and a new socket was opened
    # The client re-issued the episode's reset during this call: the server had lost the session
    # (restart, expiry) or a reconnect left its state unknown.
    session_reset: bool = False
    baseline_recaptured: bool = False  # ... after the episode had started: baselines captured again
    attempts: int = 1  # requests sent for this call (resends and restore included)
    extra: dict[str, Any] = field(default_factory=dict)  # reply fields not listed above
    address: str = ""  # the endpoint that answered: a server or door, or a fleet replica's (direct)


@dataclass
class _Reply:
    body: dict[str, Any]
    roundtrip_ms: float
    decode_ms: float
    attempts: int
    reconnected: bool
    address: str = ""


DIRECT_CMDS = ("reset", "predict", "close")  # what goes to the session's replica where a door names it
DIRECT_RETRY_S = 30.0  # an offered endpoint that failed is not tried again for this long


def _close_monitored(sock: zmq.Socket, monitor: zmq.Socket) -> None:
    """Close a monitored socket and its monitor: monitoring off first."""
    if not sock.closed:
        sock.disable_monitor()
        sock.close(linger=0)
    monitor.close(linger=0)


def _disconnected(monitor: zmq.Socket) -> bool:
    """Whether the monitor has reported a dropped connection (its queued events are read)."""
    from zmq.utils.monitor import parse_monitor_message

    dropped = False
    while True:
        try:
            event = parse_monitor_message(monitor.recv_multipart(zmq.NOBLOCK))
        except zmq.Again:
            return dropped
        dropped = dropped or event["event"] == zmq.EVENT_DISCONNECTED


def _check_image(kind: str, name: Any, frame: Any) -> Any:
    if not isinstance(name, str) or not name:
        raise ValueError(f"{kind}: view names must be non-empty strings, got {name!r}")
    if isinstance(frame, (bytes, bytearray)):
        if not codec.is_compressed_image(bytes(frame)):
            raise ValueError(f"{kind}.{name}: bytes must be PNG or JPEG data")
        return bytes(frame)
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"{kind}.{name}: expected an HxWx3 uint8 array or PNG/JPEG bytes, got "
                         f"{type(frame).__name__}")
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"{kind}.{name}: expected HxWx3 uint8, got {frame.shape} {frame.dtype}")
    return np.ascontiguousarray(frame)


def _check_views(kind: str, views: Mapping[str, Any] | None) -> dict[str, Any]:
    if views is None:
        return {}
    if not isinstance(views, Mapping):
        raise ValueError(f"{kind}: expected a mapping of view name -> image, got {type(views).__name__}")
    return {name: _check_image(kind, name, frame) for name, frame in views.items()}


class N0Client:
    """Client of one `n0-serve` server, holding one session.

    address: ZeroMQ endpoint, e.g. "tcp://127.0.0.1:5556", or a list of them (an `n0-fleet`'s front
        doors): requests go to one; after a timeout the next attempt goes to the next one.
    session: the session name (default: a random one per client).
    timeout_s: how long one attempt waits for its reply.
    retries: how many times a request is re-sent on a fresh socket after a timeout.
    robot: the robot / norm-stat schema name sent with reset and predict (None: server default).
    envelope: "delimited" sends an empty delimiter frame before the body (what REQ sends; also
        understood by plain REP servers), "bare" sends the body alone. The server accepts both.
    wire: "msgpack" (one msgpack frame per message, what any msgpack-numpy peer reads), "frames"
        (a msgpack header plus one zero-copy frame per array), or "auto": msgpack until `info()`
        has shown that the server accepts frames (its `wire_modes`), frames from then on.
    curve: optional (client_keys, server_public_key) for an encrypted, authenticated transport
        (see client.security).
    connect_timeout_s: how long the first contact (a ping before the first request) waits before
        `Unreachable` is raised; None skips that check.
    on_session_lost: what a predict does when the server lost the session mid-episode: "restore"
        (re-issue the episode's reset and ask again: the baseline is captured from the current frames,
        and the result says so) or "raise" (`SessionLost`, with the server's reason: the control loop
        releases contact first, then resets).
    direct: follow an `n0-fleet --direct` door's offer (the reply field `direct`): the session's
        requests go straight to its replica, back to the doors when that fails. False: doors only.
    """

    def __init__(self, address: str | Sequence[str], session: str | None = None, timeout_s: float = 5.0,
                 retries: int = 3, robot: str | None = None, *, envelope: str = "delimited",
                 curve: tuple[Any, bytes] | None = None, context: zmq.Context | None = None,
                 wire: str = "auto", connect_timeout_s: float | None = 3.0,
                 on_session_lost: str = "restore", direct: bool = True) -> None:
        addresses = [address] if isinstance(address, str) else list(address) \
            if isinstance(address, (list, tuple)) else [address]
        if not addresses or not all(isinstance(a, str) and "://" in a for a in addresses):
            raise ValueError(f"address: expected a ZeroMQ endpoint like 'tcp://host:port' or a list of them, "
                             f"got {address!r}")
        if not (isinstance(timeout_s, (int, float)) and timeout_s > 0):
            raise ValueError(f"timeout_s: expected a positive number of seconds, got {timeout_s!r}")
        if not (isinstance(retries, int) and retries >= 0):
            raise ValueError(f"retries: expected an int >= 0, got {retries!r}")
        if session is not None and (not isinstance(session, str) or not session):
            raise ValueError(f"session: expected a non-empty string or None, got {session!r}")
        if connect_timeout_s is not None and not (isinstance(connect_timeout_s, (int, float))
                                                  and connect_timeout_s > 0):
            raise ValueError(f"connect_timeout_s: expected a positive number of seconds or None, got "
                             f"{connect_timeout_s!r}")
        if envelope not in ENVELOPES:
            raise ValueError(f"envelope: expected one of {ENVELOPES}, got {envelope!r}")
        if on_session_lost not in ("restore", "raise"):
            raise ValueError(f"on_session_lost: expected 'restore' or 'raise', got {on_session_lost!r}")
        self.on_session_lost = on_session_lost
        if not isinstance(direct, bool):
            raise ValueError(f"direct: expected True or False, got {direct!r}")
        # The fleet's replicas serve no CURVE: a client that encrypts stays with the doors.
        self.direct = direct and curve is None
        if wire not in ("auto", *protocol.WIRE_MODES):
            raise ValueError(f"wire: expected 'auto' or one of {protocol.WIRE_MODES}, got {wire!r}")
        self.wire_preference = wire
        self.addresses = tuple(addresses)
        self._address_index = 0
        self.session = session or f"n0-{uuid.uuid4().hex[:16]}"
        self.timeout_s = float(timeout_s)
        self.retries = retries
        self.robot = robot
        self.envelope = envelope
        self._curve = curve
        # The process's shared context by default: a context of its own per client would be
        # terminated by the garbage collector if a client were dropped unclosed, and terminating a
        # context whose socket is collected in the same cycle blocks the collecting thread for good.
        self._context = context or zmq.Context.instance()
        self._socket: zmq.Socket | None = None
        self._ids = itertools.count(1)
        self._closed = False
        self.connect_timeout_s = None if connect_timeout_s is None else float(connect_timeout_s)
        self._answered = False  # the server has answered this client at least once
        self.server_info: dict[str, Any] | None = None
        self.spec: protocol.ModelSpec | None = None  # parsed from server_info
        # Episode bookkeeping, to recognise and repair a session the server lost.
        self._episode_reset: dict[str, Any] | None = None  # the arguments of the last reset
        self._session_known = False  # the server has (or had) this session through this client
        self._predicts_since_reset = 0
        self._episode: str | None = None  # the server's id of the episode this client's reset began
        self._session_uncertain = False  # a reconnect happened since the server last confirmed it
        # Counters for monitoring.
        self.reconnects = 0
        self.discarded_replies = 0
        self.session_resets = 0  # times the client re-issued the episode's reset by itself
        # The session's replica, where a fleet's door names one (see the module docstring).
        self._direct_offer: str | None = None  # the endpoint the last door reply named
        self.direct_address: str | None = None  # the endpoint requests go to directly now
        self._direct_socket: zmq.Socket | None = None
        self._direct_monitor: zmq.Socket | None = None
        self._direct_finalizer: weakref.finalize | None = None
        self._direct_failed: dict[str, float] = {}  # endpoint -> when it may be tried again
        self.direct_fallbacks = 0  # requests the direct endpoint failed and a door answered

    def companion(self, session: str | None = None) -> N0Client:
        """A new client of the same server with the same settings and its own session (default: a
        random one), e.g. for warm-up or probe requests that must not touch this client's session."""
        return N0Client(list(self.addresses), session, self.timeout_s, self.retries, self.robot,
                        envelope=self.envelope, curve=self._curve, wire=self.wire_preference,
                        connect_timeout_s=self.connect_timeout_s, on_session_lost=self.on_session_lost,
                        direct=self.direct)

    @property
    def address(self) -> str:
        """The endpoint requests go to now (one of `addresses`)."""
        return self.addresses[self._address_index]

    def _fail_over(self) -> None:
        """The next attempt goes to the next address (where there are several)."""
        if len(self.addresses) > 1:
            self._address_index = (self._address_index + 1) % len(self.addresses)
            logger.warning("failing over to %s", self.address)

    # -- socket management ----------------------------------------------------------------------

    def _open_socket(self) -> zmq.Socket:
        sock = self._context.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        if self._curve is not None:
            from client.security import apply_client_keys

            keys, server_public = self._curve
            apply_client_keys(sock, keys, server_public)
        sock.connect(self.address)
        return sock

    def _drop_socket(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None

    @property
    def wire(self) -> str:
        """The wire mode requests go out in now (see `wire` in the class docstring)."""
        if self.wire_preference != "auto":
            return self.wire_preference
        modes = (self.server_info or {}).get("wire_modes") or ()
        return "frames" if "frames" in modes else "msgpack"

    def _send_frames(self, sock: zmq.Socket, body: list[Any], deadline: float) -> bool:
        frames = [b"", *body] if self.envelope == "delimited" else body
        while True:
            try:
                # copy=False: array frames go from the caller's buffers to ZeroMQ (pyzmq still
                # copies frames below its copy threshold, where that is cheaper).
                sock.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
                return True
            except zmq.Again:  # outgoing queue full: wait for room, bounded by the attempt
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not sock.poll(remaining * 1e3, zmq.POLLOUT):
                    return False

    def _request(self, message: dict[str, Any]) -> _Reply:
        """Send one request and wait for its reply, with Lazy-Pirate reconnects. Raises on error."""
        cmd = message["cmd"]
        if self._closed:
            raise N0ClientError(f"{cmd}: the client is closed")
        if not self._answered and self.connect_timeout_s is not None:
            self._first_contact(cmd)
        request_id = next(self._ids)
        body = protocol.encode_body({**message, "id": request_id}, self.wire)
        reconnected = False  # sent before, unanswered: the server may or may not have acted on it
        sent = 0  # requests sent before the doors' attempts (to the session's replica)
        if cmd in DIRECT_CMDS and message.get("session"):
            direct, sent, reconnected = self._request_direct(cmd, body, request_id)
            if direct is not None:
                return direct
        for attempt in range(1, self.retries + 2):
            if self._socket is None:
                self._socket = self._open_socket()
            sock = self._socket
            sent_at = time.perf_counter()
            deadline = time.monotonic() + self.timeout_s
            reply = None
            if self._send_frames(sock, body, deadline):
                reply = self._await_reply(cmd, sock, request_id, deadline)
            if reply is not None:
                roundtrip_ms = (time.perf_counter() - sent_at) * 1e3
                decoded, decode_ms = reply
                self._answered = True
                if cmd in DIRECT_CMDS:
                    self._take_offer(decoded)
                return _Reply(decoded, roundtrip_ms - decode_ms, decode_ms, attempt + sent, reconnected,
                              self.address)
            # No reply in time: the socket may hold a half-delivered request or a late answer.
            # Throw it away and start clean; the session lives on because it is named by string.
            self._drop_socket()
            # Unanswered, the request may still have reached the server: its session state is
            # unknown until the next reset.
            self._session_uncertain = self._session_known
            if attempt <= self.retries:
                self._fail_over()
                reconnected = True
                self.reconnects += 1
                logger.warning("%s: no reply from %s within %.3g s, reconnecting (retry %d of %d)",
                               cmd, self.address, self.timeout_s, attempt, self.retries)
        raise Timeout(cmd, self.retries + 1, self.timeout_s, self.address)

    # -- the session's replica, where a fleet's door names it ------------------------------------

    def _take_offer(self, reply: dict[str, Any]) -> None:
        """A door's reply names (or no longer names) the session's replica endpoint."""
        if not self.direct or reply.get("status") != "ok":
            return
        offer = reply.get("direct")
        offer = offer if isinstance(offer, str) and offer.startswith("tcp://") and len(offer) <= 256 else None
        if offer != self._direct_offer:
            self._direct_offer = offer
            if offer is not None:
                logger.info("session %r: its replica takes requests directly at %s", self.session, offer)

    def _request_direct(self, cmd: str, body: list[Any], request_id: int) -> tuple[_Reply | None, int, bool]:
        """The request sent to the session's replica -> (its reply, or None: the caller asks a door;
        requests sent; whether one was left unanswered). None where there is no usable offer or the
        endpoint failed: its connection dropped, no reply within `timeout_s`, or `not_ready`."""
        sock = self._direct_route(cmd)
        if sock is None:
            return None, 0, False
        assert self._direct_monitor is not None and self.direct_address is not None
        address = self.direct_address
        if _disconnected(self._direct_monitor):  # dropped since the last request (e.g. the replica died)
            self._leave_direct("its connection dropped since the last request")
            return None, 0, False
        sent_at = time.perf_counter()
        deadline = time.monotonic() + self.timeout_s
        try:
            reply = self._await_reply(cmd, sock, request_id, deadline, self._direct_monitor) \
                if self._send_frames(sock, body, deadline) else None
        except _ConnectionLost:
            reply = None
            why = "its connection dropped while it held the request"
        else:
            why = f"no reply within {self.timeout_s:.3g} s"
        if reply is None:
            self._leave_direct(why)
            # Unanswered, the request may still have reached the replica: the session's state is
            # unknown until a reply names its episode.
            self._session_uncertain = self._session_known
            return None, 1, True
        decoded, decode_ms = reply
        if decoded.get("status") == "error" and decoded.get("code") == protocol.NOT_READY:
            # The replica is shutting down (scaled down, restarted): it did not act on the request.
            self._leave_direct(f"it answered not_ready: {decoded.get('message')}")
            return None, 1, False
        roundtrip_ms = (time.perf_counter() - sent_at) * 1e3
        return _Reply(decoded, roundtrip_ms - decode_ms, decode_ms, 1, False, address), 1, False

    def _direct_route(self, cmd: str) -> zmq.Socket | None:
        """The socket to the offered endpoint (connected and checked with a ping on first use), or None."""
        offer = self._direct_offer
        if offer is None:
            return None
        if offer == self.direct_address and self._direct_socket is not None:
            return self._direct_socket
        self._close_direct()
        if time.monotonic() < self._direct_failed.get(offer, 0.0):
            return None
        sock = self._context.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        monitor = sock.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        sock.connect(offer)
        self._direct_socket, self._direct_monitor, self.direct_address = sock, monitor, offer
        # Closed in this order even when the client is dropped unclosed (in whatever order a garbage
        # collection would finalize the two): monitoring stops before its socket closes, so libzmq's
        # I/O thread never sends an event to a monitor that is gone.
        self._direct_finalizer = weakref.finalize(self, _close_monitored, sock, monitor)
        wait_s = min(self.connect_timeout_s or self.timeout_s, self.timeout_s)
        request_id = next(self._ids)
        ping = protocol.encode_body({**protocol.ping_request(), "id": request_id}, "msgpack")
        deadline = time.monotonic() + wait_s
        try:
            answered = self._send_frames(sock, ping, deadline) and \
                self._await_reply(cmd, sock, request_id, deadline, monitor) is not None
        except _ConnectionLost:
            answered = False
        if not answered:
            self._leave_direct(f"it did not answer a ping within {wait_s:.3g} s")
            return None
        return sock

    def _leave_direct(self, why: str) -> None:
        """Back to the doors: this endpoint is not tried again for `DIRECT_RETRY_S` unless a door names
        it anew after that."""
        address = self.direct_address
        if address is not None:
            self._direct_failed[address] = time.monotonic() + DIRECT_RETRY_S
            self.direct_fallbacks += 1
            logger.warning("session %r: its replica at %s failed (%s); asking the front door", self.session,
                           address, why)
        self._direct_offer = None
        self._close_direct()

    def _close_direct(self) -> None:
        if self._direct_finalizer is not None:
            self._direct_finalizer()  # once: disable the monitor, close both sockets
        self._direct_finalizer = None
        self._direct_socket = self._direct_monitor = self.direct_address = None

    def _first_contact(self, cmd: str) -> None:
        """Ping once with the short connect timeout (each address in turn, where there are several);
        raise `Unreachable` when nothing answers."""
        # Never slower than the whole reconnect budget would have been.
        wait_s = min(self.connect_timeout_s, (self.retries + 1) * self.timeout_s)
        for _ in self.addresses:
            if self._socket is None:
                self._socket = self._open_socket()
            request_id = next(self._ids)
            body = protocol.encode_body({**protocol.ping_request(), "id": request_id}, "msgpack")
            deadline = time.monotonic() + wait_s
            if self._send_frames(self._socket, body, deadline) and \
                    self._await_reply(cmd, self._socket, request_id, deadline) is not None:
                self._answered = True
                return
            self._drop_socket()
            self._fail_over()
        raise Unreachable(cmd, ", ".join(self.addresses), wait_s)

    def _await_reply(self, cmd: str, sock: zmq.Socket, request_id: int, deadline: float,
                     monitor: zmq.Socket | None = None) -> tuple[dict[str, Any], float] | None:
        """The reply to `request_id`, or None at the deadline; `_ConnectionLost` where `monitor` (the
        socket's disconnect events) says the connection dropped first."""
        poller = None
        if monitor is not None:
            poller = zmq.Poller()
            poller.register(sock, zmq.POLLIN)
            poller.register(monitor, zmq.POLLIN)
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            if poller is None:
                if not sock.poll(remaining * 1e3, zmq.POLLIN):
                    return None
            else:
                events = dict(poller.poll(remaining * 1e3))
                if sock not in events:
                    if monitor in events and _disconnected(monitor):
                        raise _ConnectionLost()
                    continue
            frames = sock.recv_multipart(flags=zmq.NOBLOCK, copy=False)
            if len(frames) > 1 and len(frames[0]) == 0:  # the empty delimiter, when the server sent one
                frames = frames[1:]
            decode_start = time.perf_counter()
            try:
                reply = codec.unpack_body(frames)
            except codec.DecodeError as exc:
                raise MalformedReply(cmd, f"not a valid message: {exc.message}", exc.field) from None
            decode_ms = (time.perf_counter() - decode_start) * 1e3
            if not isinstance(reply, dict):
                raise MalformedReply(cmd, f"expected a map, got {type(reply).__name__}")
            # A reply without an id is accepted: one request is in flight per socket, and a server
            # that could not read the request (so cannot echo its id) still answers it.
            if "id" in reply and reply["id"] != request_id:
                self.discarded_replies += 1
                logger.info("%s: discarding a stale reply (id %r, waiting for %r)", cmd, reply["id"],
                            request_id)
                continue
            return reply, decode_ms

    def _call(self, message: dict[str, Any]) -> _Reply:
        cmd = message["cmd"]
        reply = self._request(message)
        body = reply.body
        status = body.get("status")
        if status == "error":
            raise ServerError(str(body.get("code", "unknown")), str(body.get("message", "")),
                              str(body.get("field") or ""), cmd=cmd)
        if status != "ok":
            raise MalformedReply(cmd, f"status: expected 'ok' or 'error', got {status!r}", "status")
        return reply

    # -- commands -------------------------------------------------------------------------------

    def info(self) -> dict[str, Any]:
        """The server's `info` reply (cached in `server_info`, its model half parsed into `spec`)."""
        body = dict(self._call(protocol.info_request()).body)
        try:
            spec = protocol.ModelSpec.from_info(body)
        except ValueError as exc:
            field = str(exc).split(":", 1)[0].removeprefix("info.")
            raise MalformedReply("info", str(exc), field) from None
        self.server_info, self.spec = body, spec
        return body

    def describe(self) -> protocol.ModelSpec:
        """The served model, typed (`info` is asked once, on first use)."""
        if self.spec is None:
            self.info()
        assert self.spec is not None
        return self.spec

    def ping(self) -> dict[str, Any]:
        """Round trip to the server; returns its reply (with the server time) plus `roundtrip_ms`."""
        reply = self._call(protocol.ping_request())
        return {**reply.body, "roundtrip_ms": reply.roundtrip_ms}

    def reset(self, prompt: str | None = None, robot: str | None = None,
              tactile_views: list[str] | None = None) -> dict[str, Any]:
        """Start an episode: the server clears this session's tactile baselines and step counter.

        The first predict afterwards captures every present tactile view as its zero-contact
        reference, so call this while the gripper is open and out of contact.
        """
        if prompt is not None and not isinstance(prompt, str):
            raise ValueError(f"prompt: expected a string, got {type(prompt).__name__}")
        if tactile_views is not None and (not isinstance(tactile_views, (list, tuple)) or not all(
                isinstance(v, str) and v for v in tactile_views)):
            raise ValueError(f"tactile_views: expected a list of view names, got {tactile_views!r}")
        args = {"prompt": prompt, "robot": robot if robot is not None else self.robot,
                "tactile_views": list(tactile_views) if tactile_views is not None else None}
        body = self._send_reset(args)
        self._episode_reset = args
        self._predicts_since_reset = 0
        return body

    def _send_reset(self, args: dict[str, Any]) -> dict[str, Any]:
        body = self._call(protocol.reset_request(self.session, **args)).body
        self._session_known = True
        self._session_uncertain = False
        self._episode = body.get("episode")
        return body

    def predict(self, images: Mapping[str, Any], tactile: Mapping[str, Any] | None, state: Any,
                prompt: str | None = None, noise: np.ndarray | None = None,
                probe: bool | str = False) -> PredictResult:
        """Ask for one chunk of actions.

        images: camera name -> HxWx3 uint8 (or PNG/JPEG bytes); tactile: view -> HxWx3 uint8;
        state: the 32-d container (or its first <= 32 entries) of the current end-effector poses;
        prompt: the task (default: the prompt given at reset); noise: (H, 32) float32 for a
        reproducible chunk; probe: also return the touch-removed divergence probe (True or
        "zero_contact": every view at its baseline; "null": no tactile at all).
        """
        started = time.perf_counter()
        payload = self._predict_payload(images, tactile, state, prompt, noise, probe)
        prepare_ms = (time.perf_counter() - started) * 1e3
        attempts, reconnected, session_reset = 0, False, False
        if self._session_uncertain and self._episode is None:
            # An earlier call had to reconnect: the session may be gone; start it again first.
            # (With episode ids, this call's reply tells instead: see below.)
            attempts += self._restore_session("a previous request had to reconnect")
            session_reset = True
        reply = self._call(payload)
        attempts += reply.attempts
        reconnected = reply.reconnected
        lost = reply.body.get("implicit_reset") is True and self._session_known
        # A server that names the episode (`episode`, fixed at each reset) says whether the session
        # is still the one this client reset: then a re-sent request needs no restore.
        episode = reply.body.get("episode")
        confirmed = self._episode is not None and episode == self._episode
        # ... and a different id means a copy lost on the way reset it meanwhile (a restarted server).
        changed = self._episode is not None and episode is not None and episode != self._episode
        if (reply.reconnected and self._session_known and not confirmed) or lost or changed:
            # Either the server answered from a fresh session (it restarted, or ours expired), or
            # the request had to be re-sent on a new socket: then the protocol cannot tell a slow
            # server from a restarted one, nor whether a lost copy already re-captured the
            # baselines. Re-issue the episode's reset (same robot, prompt, tactile views) and ask
            # again, so the chunk comes from a session in a known state.
            why = "the server did not know the session" if lost or changed \
                else "the request had to be re-sent"
            if (lost or changed) and self.on_session_lost == "raise":
                raise SessionLost(self.session, self.address,
                                  str(reply.body.get("implicit_reset_reason") or why))
            attempts += self._restore_session(why)
            session_reset = True
            reply = self._call(payload)
            attempts += reply.attempts
            reconnected = True if reconnected else reply.reconnected
            if reply.reconnected:
                self._session_uncertain = True  # restored once per call; the next call restores again
        if self._episode is not None and reply.body.get("episode") == self._episode:
            self._session_uncertain = False
        result = self._predict_result(reply, prepare_ms, started, attempts, reconnected, session_reset)
        self._session_known = True
        self._predicts_since_reset += 1
        return result

    def _restore_session(self, why: str) -> int:
        """Re-issue the episode's reset; returns the number of requests it took."""
        self.session_resets += 1
        logger.warning("predict: %s (server %s, session %r); re-issuing the episode's reset, the tactile "
                       "baseline is captured again from this observation", why, self.address, self.session)
        args = self._episode_reset or {"prompt": None, "robot": self.robot, "tactile_views": None}
        reply = self._call(protocol.reset_request(self.session, **args))
        self._session_known = True
        self._session_uncertain = False  # a reset that got through, even re-sent, is a known state
        self._episode = reply.body.get("episode")
        return reply.attempts

    def _predict_payload(self, images: Mapping[str, Any], tactile: Mapping[str, Any] | None, state: Any,
                         prompt: str | None, noise: np.ndarray | None, probe: bool | str) -> dict[str, Any]:
        image_views = _check_views("images", images)
        if not image_views:
            raise ValueError("images: expected at least one camera image")
        state_arr = np.asarray(state, dtype=np.float32)
        if state_arr.ndim != 1 or not 0 < state_arr.shape[0] <= CONTAINER_DIM:
            raise ValueError(f"state: expected a 1-d vector of at most {CONTAINER_DIM} floats, got shape "
                             f"{state_arr.shape}")
        if not np.all(np.isfinite(state_arr)):
            raise ValueError(f"state: expected finite numbers, got {state_arr}")
        if prompt is None and self._episode_reset is not None:
            prompt = self._episode_reset.get("prompt")
        if prompt is not None and not isinstance(prompt, str):
            raise ValueError(f"prompt: expected a string, got {type(prompt).__name__}")
        robot = self._episode_reset.get("robot") if self._episode_reset else self.robot
        if noise is not None:
            noise = np.asarray(noise)
            if noise.dtype != np.float32 or noise.ndim != 2 or noise.shape[1] != CONTAINER_DIM:
                raise ValueError(f"noise: expected (H, {CONTAINER_DIM}) float32, got {noise.shape} "
                                 f"{noise.dtype}")
            if not np.all(np.isfinite(noise)):
                raise ValueError("noise: expected finite numbers")
        if not (isinstance(probe, bool) or probe in protocol.PROBE_MODES):
            raise ValueError(f"probe: expected a bool or one of {list(protocol.PROBE_MODES)}, got {probe!r}")
        return protocol.predict_request(self.session, images=image_views, state=state_arr,
                                        tactile=_check_views("tactile", tactile), prompt=prompt,
                                        robot=robot, noise=noise, probe=probe)

    def _predict_result(self, reply: _Reply, prepare_ms: float, started: float, attempts: int,
                        reconnected: bool, session_reset: bool) -> PredictResult:
        check_start = time.perf_counter()
        body = reply.body
        actions = body.get("actions")
        if not isinstance(actions, np.ndarray) or actions.ndim != 2 or actions.shape[1] != CONTAINER_DIM:
            got = (f"{actions.shape} {actions.dtype}" if isinstance(actions, np.ndarray)
                   else type(actions).__name__)
            raise MalformedReply("predict", f"expected an (H, {CONTAINER_DIM}) array, got {got}", "actions")
        horizon = self.spec.action_horizon if self.spec is not None else None
        if horizon is not None and actions.shape[0] != horizon:
            raise MalformedReply("predict", f"expected {horizon} steps (info.action_horizon), got "
                                f"{actions.shape[0]}", "actions")
        step = body.get("step")
        if not isinstance(step, int) or isinstance(step, bool):
            raise MalformedReply("predict", f"expected an int, got {step!r}", "step")
        captured = body.get("baseline_captured", [])
        if not isinstance(captured, list) or not all(isinstance(v, str) for v in captured):
            raise MalformedReply("predict", f"expected a list of view names, got {captured!r}",
                                "baseline_captured")
        server_timing = body.get("timing", {})
        if not isinstance(server_timing, dict):
            raise MalformedReply("predict", f"expected a map, got {server_timing!r}", "timing")
        known = {"status", "id", "actions", "step", "baseline_captured", "implicit_reset", "episode",
                 "timing", "probe"}
        actions = np.array(actions, dtype=np.float32)  # own, writable copy
        overhead_ms = prepare_ms + reply.decode_ms + (time.perf_counter() - check_start) * 1e3
        timing = {**{k: float(v) for k, v in server_timing.items() if isinstance(v, (int, float))},
                  "roundtrip_ms": reply.roundtrip_ms, "client_overhead_ms": overhead_ms,
                  "call_ms": (time.perf_counter() - started) * 1e3}
        return PredictResult(
            actions=actions, step=step, baseline_captured=tuple(captured),
            implicit_reset=body.get("implicit_reset") is True, timing=timing, probe=body.get("probe"),
            reconnected=reconnected, session_reset=session_reset,
            baseline_recaptured=session_reset and self._predicts_since_reset > 0, attempts=attempts,
            extra={k: v for k, v in body.items() if k not in known}, address=reply.address)

    def close(self) -> None:
        """Drop the session on the server (one attempt) and close the socket. Idempotent."""
        if self._closed:
            return
        try:
            if self._session_known:
                saved_retries, self.retries = self.retries, 0
                try:
                    self._call(protocol.close_request(self.session))
                finally:
                    self.retries = saved_retries
        except N0ClientError as exc:
            # The session expires on the server by itself; closing must not hang or fail the caller.
            logger.warning("close: could not drop session %r on %s: %s", self.session, self.address, exc)
        finally:
            self._closed = True
            self._drop_socket()
            self._close_direct()

    def __enter__(self) -> N0Client:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
