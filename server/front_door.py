"""A ZeroMQ front door of an `n0-fleet`: the socket loop of `n0-serve`, forwarding to the replicas.

The door is `server.transport.Transport` — the same ROUTER setup, bounded receive, connection book
(numbering, admission, replies in arrival order), connection guard and readers as n0-serve — with a
handler that decodes and validates each request on a reader thread, answers `ping` and `info`
itself (`info` from a fleet view refreshed in the background, never a fan-out per request) and
forwards every other request, its frames unchanged, to the replica that owns its session, over
ZeroMQ (the relay framing of `server.wire`). Requests never pass through a Ray call.

Where sessions live (`Placement`): a session is placed on first sight by a consistent-hash ring
over the replicas the door can reach, and stays there until that replica is gone (its link drops:
the process died or was removed); only then does it move, to the ring's next choice, and the move
is counted and logged. A replica added later takes new sessions only.

The links (`ReplicaLinks`): one DEALER socket per replica, owned by one thread. A request sent to a
replica that is lost before it answers is sent again to the session's new owner (which reads the
session back from Redis), so every request gets exactly one reply; one a replica holds for longer
than `REPLY_TIMEOUT_S` is answered `not_ready`.

Where replicas are found: the replica registry in Redis (`--redis`; the door then needs no Ray at
all, as a pod without a raylet would run it) or, without Redis, Ray Serve (`--ray-address`).

Started by `n0-fleet` (one process per door), or on its own:
    N0_FLEET_TOKEN=... python -m server.front_door (--redis URL | --ray-address HOST:PORT) --bind ADDR
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import hashlib
import itertools
import logging
import os
import sys
import threading
import time
import uuid
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import zmq
from zmq.utils.monitor import parse_monitor_message

from client.cli import HelpFormatter, add_options, fail, options_from
from client.codec import Limits, unpack_body, unpackb
from client.protocol import (
    NOT_READY,
    PROTOCOL_VERSION,
    WIRE_MODES,
    ModelSpec,
    ProtocolError,
    decode_message,
    ok_reply,
    parse_request,
    request_id_of,
)
from server.config import WIRE_FIELDS, ServerConfig
from server.readers import Message
from server.service import identity_session, is_control, reply_for
from server.transport import Transport
from server.wire import RelayHeader, is_tcp_endpoint

log = logging.getLogger(__name__)

APP_NAME = "n0-fleet"
DEPLOYMENT = "PolicyReplica"
TOKEN_ENV = "N0_FLEET_TOKEN"  # the fleet's token: replicas serve only requests that carry it
PLACEMENT = ("sticky: a consistent-hash ring over the reachable replicas places a new session; it moves "
             "only when its replica is gone")
VIRTUAL_NODES = 100  # ring points per replica
MAX_PLACED = 1 << 16  # sessions the door remembers; a forgotten one is placed by the ring again
REPLICA_ATTEMPTS = 4  # a request whose replica was lost is sent to this many replicas at most
REPLY_TIMEOUT_S = 120.0  # a replica holding a request longer than this is not answering it
VIEW_REFRESH_S = 2.0  # discovery and the fleet view `info` answers from
LINK_HEARTBEAT_MS = 2000  # ZMTP pings on each link: a replica silent for 3 of them is gone
DIRECT_CMDS = ("reset", "predict")  # replies that name the session's replica's endpoint for robots


# ---------------------------------------------------------------------------------------------
# Where sessions live


class HashRing:
    """Consistent hashing of session names onto replica ids (`VIRTUAL_NODES` points each)."""

    def __init__(self, replicas: Sequence[str] = ()) -> None:
        points = sorted((_hash(f"{rid}#{i}"), rid) for rid in replicas for i in range(VIRTUAL_NODES))
        self._keys = [p for p, _ in points]
        self._ids = [rid for _, rid in points]

    def owner(self, name: str) -> str | None:
        if not self._keys:
            return None
        return self._ids[bisect.bisect(self._keys, _hash(name)) % len(self._keys)]


def _hash(text: str) -> int:
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "big")


@dataclass
class Placed:
    """Where a session lives, and what the door has seen of it there."""

    replica: str
    confirmed: bool = False  # the replica has answered it through this door since it was placed
    step: int = -1  # the step of its last predict reply (-1: none since its last reset)
    episode: str = ""


class Placement:
    """Which replica owns each session: sticky, moved only when its replica is gone. Used on the
    links' thread only."""

    def __init__(self, max_placed: int = MAX_PLACED) -> None:
        self._placed: OrderedDict[str, Placed] = OrderedDict()  # least recently used first
        self._max = max_placed
        self.live: set[str] = set()
        self._ring = HashRing()
        self.moves = 0

    def set_live(self, live: set[str]) -> None:
        if live != self.live:
            self.live = set(live)
            self._ring = HashRing(sorted(self.live))

    def place(self, name: str) -> Placed | None:
        """The session's placement (None when no replica is reachable)."""
        placed = self._placed.get(name)
        if placed is not None and placed.replica in self.live:
            self._placed.move_to_end(name)
            return placed
        new = self._ring.owner(name)
        if new is None:
            return None
        if placed is None:
            placed = self._placed[name] = Placed(new)
        else:
            self.moves += 1
            log.warning("session %r moves from replica %s (gone) to %s (%d moves so far)", name,
                        placed.replica, new, self.moves)
            placed.replica, placed.confirmed = new, False
        self._placed.move_to_end(name)
        while len(self._placed) > self._max:
            self._placed.popitem(last=False)
        return placed

    def answered(self, name: str, replica: str, cmd: str, reply: dict[str, Any]) -> None:
        """A reply of `replica` to a request of session `name` came back."""
        placed = self._placed.get(name)
        if placed is None or placed.replica != replica or reply.get("status") != "ok":
            return
        placed.confirmed = True
        if cmd == "reset":
            placed.step, placed.episode = -1, str(reply.get("episode", ""))
        elif cmd == "predict" and isinstance(reply.get("step"), int):
            placed.step, placed.episode = reply["step"], str(reply.get("episode", ""))
        elif cmd == "close":
            self._placed.pop(name, None)


# ---------------------------------------------------------------------------------------------
# The links to the replicas


@dataclass
class Pending:
    """A request on its way to a replica, until its reply is forwarded."""

    message: Message
    name: str  # its session
    cmd: str
    request_id: Any
    named: bool = True  # the request named its session (not a connection's implicit one)
    ref: int = 0
    replica: str | None = None
    attempts: int = 0
    sent: float = 0.0
    direct: str | None = None  # the answering replica's endpoint for robots, where it has one


@dataclass
class _Link:
    replica: str
    endpoint: str
    sock: zmq.Socket
    monitor: zmq.Socket
    up: bool = False
    info: dict[str, Any] = field(default_factory=dict)
    pid: int | None = None
    direct: str | None = None  # its endpoint for robots (`n0-fleet --direct`)


class ReplicaLinks:
    """One DEALER per replica and the requests in flight, owned by one thread (`run`). Readers hand
    requests over with `submit`; discovery hands the replicas it finds to `update`."""

    def __init__(self, token: str, limits: Limits, on_reply: Callable[[Pending, dict[str, Any]], None],
                 ctx: zmq.Context | None = None) -> None:
        self.ctx = ctx or zmq.Context.instance()
        self.token = token
        self.limits = limits
        self.on_reply = on_reply
        self.placement = Placement()
        self.retried = 0
        self.timed_out = 0
        self._links: dict[str, _Link] = {}
        self._pending: dict[int, Pending] = {}
        self._refs = itertools.count(1)
        self._inbox: deque[tuple[str, Any]] = deque()  # ("send", Pending) | ("update", entries)
        self._lock = threading.Lock()
        self._wake_address = f"inproc://n0-door-links-{id(self)}"
        self._wake = self.ctx.socket(zmq.PULL)
        self._wake.bind(self._wake_address)
        self._wakers = threading.local()
        self._stop = threading.Event()
        self.first_up = threading.Event()
        self._thread = threading.Thread(target=self.run, name="replica-links", daemon=True)

    # ---- any thread ----------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def submit(self, pending: Pending) -> None:
        self._post(("send", pending))

    def update(self, entries: dict[str, dict[str, Any]]) -> None:
        """The replicas discovery sees now (id -> entry with `endpoint`, `pid`, `info`)."""
        self._post(("update", entries))

    def stop(self, timeout_s: float = 10.0) -> list[Pending]:
        """Wait up to `timeout_s` for the requests in flight; stop; return those not answered."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and (self._pending or self._inbox):
            time.sleep(0.05)
        self._stop.set()
        self._thread.join(5.0)
        left = list(self._pending.values())
        self._pending.clear()
        return left

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            links = list(self._links.values())
        return {
            "replica_states": {"RUNNING": sum(1 for link in links if link.up),
                               "UNREACHABLE": sum(1 for link in links if not link.up)},
            "replicas_seen": sorted(({"id": link.replica, "pid": link.pid, "reachable": link.up,
                                      "device": (link.info.get("replica") or {}).get("device"),
                                      "sessions": link.info.get("sessions"), "direct": link.direct}
                                     for link in links),
                                    key=lambda r: r["id"]),
            "retried_requests": self.retried, "session_moves": self.placement.moves,
            "requests_timed_out": self.timed_out, "in_flight": len(self._pending),
        }

    def reachable(self) -> int:
        with self._lock:
            return sum(1 for link in self._links.values() if link.up)

    def any_info(self) -> dict[str, Any] | None:
        with self._lock:
            for link in self._links.values():
                if link.up and link.info:
                    return link.info
            for link in self._links.values():
                if link.info:
                    return link.info
        return None

    def _post(self, item: tuple[str, Any]) -> None:
        self._inbox.append(item)
        sock = getattr(self._wakers, "sock", None)
        if sock is None:
            sock = self._wakers.sock = self.ctx.socket(zmq.PUSH)
            sock.setsockopt(zmq.LINGER, 0)
            sock.connect(self._wake_address)
        with contextlib.suppress(zmq.Again):  # wake-ups are queued already
            sock.send(b"", zmq.NOBLOCK)

    # ---- the links' thread ---------------------------------------------------------------------
    def run(self) -> None:
        poller = zmq.Poller()
        poller.register(self._wake, zmq.POLLIN)
        next_sweep = time.monotonic() + 1.0
        try:
            while not self._stop.is_set():
                events = dict(poller.poll(250))  # woken by every request, reply and link event
                if self._wake in events:
                    while True:
                        try:
                            self._wake.recv(zmq.NOBLOCK)
                        except zmq.Again:
                            break
                try:
                    for link in list(self._links.values()):
                        if link.monitor in events:
                            self._link_events(link, poller)
                        if link.sock in events:
                            self._replies(link)
                    while self._inbox:
                        kind, item = self._inbox.popleft()
                        if kind == "send":
                            self._send(item)
                        else:
                            self._update(item, poller)
                    if time.monotonic() >= next_sweep:
                        self._sweep()
                        next_sweep = time.monotonic() + 1.0
                except Exception:  # the door's bug: logged; the loop (and every other request) goes on
                    log.exception("the replica links failed at one step")
        finally:
            for link in list(self._links.values()):
                self._close(link, poller)
            self._wake.close(linger=0)

    def _update(self, entries: dict[str, dict[str, Any]], poller: zmq.Poller) -> None:
        for rid, entry in entries.items():
            link = self._links.get(rid)
            if link is not None and link.endpoint != entry["endpoint"]:
                self._close(link, poller)
                link = None
            if link is None:
                link = self._open(rid, entry["endpoint"], poller)
            link.info, link.pid = entry.get("info") or link.info, entry.get("pid")
            direct = (link.info.get("replica") or {}).get("direct")
            link.direct = direct if is_tcp_endpoint(direct) else None
        for rid, link in list(self._links.items()):  # gone from discovery and unreachable: closed
            if rid not in entries and not link.up:
                self._close(link, poller)

    def _open(self, rid: str, endpoint: str, poller: zmq.Poller) -> _Link:
        sock = self.ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SNDHWM, 0)  # the door's book bounds what is in flight
        sock.setsockopt(zmq.RCVHWM, 0)
        sock.setsockopt(zmq.HEARTBEAT_IVL, LINK_HEARTBEAT_MS)
        sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, 3 * LINK_HEARTBEAT_MS)
        sock.setsockopt(zmq.RECONNECT_IVL, 100)
        sock.setsockopt(zmq.RECONNECT_IVL_MAX, 2000)
        monitor = sock.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_DISCONNECTED)
        sock.connect(endpoint)
        link = _Link(rid, endpoint, sock, monitor)
        with self._lock:
            self._links[rid] = link
        poller.register(sock, zmq.POLLIN)
        poller.register(monitor, zmq.POLLIN)
        log.info("replica %s at %s: connecting", rid, endpoint)
        return link

    def _close(self, link: _Link, poller: zmq.Poller) -> None:
        with self._lock:
            self._links.pop(link.replica, None)
        for sock in (link.sock, link.monitor):
            poller.unregister(sock)
        link.sock.disable_monitor()
        link.monitor.close(linger=0)
        link.sock.close(linger=0)
        if link.up:
            link.up = False
            self._lost(link.replica)

    def _link_events(self, link: _Link, poller: zmq.Poller) -> None:
        while True:
            try:
                event = parse_monitor_message(link.monitor.recv_multipart(zmq.NOBLOCK))["event"]
            except zmq.Again:
                return
            if event == zmq.EVENT_HANDSHAKE_SUCCEEDED and not link.up:
                link.up = True
                self._live_changed()
                self.first_up.set()
                log.info("replica %s at %s: reachable", link.replica, link.endpoint)
            elif event == zmq.EVENT_DISCONNECTED and link.up:
                link.up = False
                log.warning("replica %s at %s: connection lost", link.replica, link.endpoint)
                self._lost(link.replica)

    def _live_changed(self) -> None:
        self.placement.set_live({rid for rid, link in self._links.items() if link.up})

    def _lost(self, rid: str) -> None:
        """A replica is gone: its sessions move as their next requests come; what it held is sent
        again, in the order it was sent, to the sessions' new owners."""
        self._live_changed()
        again = sorted((p for p in self._pending.values() if p.replica == rid), key=lambda p: p.ref)
        for pending in again:
            del self._pending[pending.ref]
            self.retried += 1
            log.warning("%s of session %r: its replica %s is gone; sending it again (attempt %d)",
                        pending.cmd, pending.name, rid, pending.attempts + 1)
            self._send(pending)

    def _send(self, pending: Pending) -> None:
        if pending.attempts >= REPLICA_ATTEMPTS:
            refusal = ProtocolError(NOT_READY, f"no replica answered after {pending.attempts} attempts "
                                    "(each was lost); try again")
            self._answer(pending, refusal.reply(pending.request_id))
            return
        placed = self.placement.place(pending.name)
        if placed is None:
            refusal = ProtocolError(NOT_READY, "no replica is reachable from this front door; try again")
            self._answer(pending, refusal.reply(pending.request_id))
            return
        pending.ref, pending.replica = next(self._refs), placed.replica
        pending.attempts += 1
        pending.sent = time.monotonic()
        message = pending.message
        header = RelayHeader(ref=pending.ref, peer=message.peer, owner=message.owner, session=pending.name,
                             token=self.token, placed=not placed.confirmed, last_step=placed.step,
                             last_episode=placed.episode)
        self._pending[pending.ref] = pending
        self._links[placed.replica].sock.send_multipart([b"", header.pack(), *message.body], copy=False)

    def _replies(self, link: _Link) -> None:
        while True:
            try:
                frames = link.sock.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            if len(frames) < 3:
                log.error("replica %s sent a reply without its relay frames; dropped", link.replica)
                continue
            try:
                pending = self._pending.pop(_ref_of(frames[1]), None)
            except ValueError:
                log.error("replica %s sent a reply with a bad relay reference; dropped", link.replica)
                continue
            if pending is None:  # answered already (timed out, or sent again after a lost link)
                continue
            try:
                reply = unpack_body(frames[2:], self.limits)
            except ValueError as exc:
                reply = reply_for(exc, pending.request_id, "a replica's reply")
            if isinstance(reply, dict):
                self.placement.answered(pending.name, link.replica, pending.cmd, reply)
            pending.direct = link.direct
            self._answer(pending, reply)

    def _answer(self, pending: Pending, reply: Any) -> None:
        try:
            self.on_reply(pending, reply)
        except Exception:  # a reply that cannot be made is the door's bug: logged, the loop goes on
            log.exception("forwarding a replica's reply failed")

    def _sweep(self) -> None:
        cutoff = time.monotonic() - REPLY_TIMEOUT_S
        for ref, pending in list(self._pending.items()):
            if pending.sent < cutoff:
                del self._pending[ref]
                self.timed_out += 1
                log.warning("%s of session %r: replica %s did not answer in %.0f s", pending.cmd,
                            pending.name, pending.replica, REPLY_TIMEOUT_S)
                refusal = ProtocolError(NOT_READY, f"the session's replica did not answer in "
                                        f"{REPLY_TIMEOUT_S:.0f} s; try again")
                self._answer(pending, refusal.reply(pending.request_id))


def _ref_of(frame: zmq.Frame) -> int:
    ref = unpackb(frame.bytes, Limits(max_message_bytes=16))
    if not isinstance(ref, int):
        raise ValueError("a relay reference is an integer")
    return ref


# ---------------------------------------------------------------------------------------------
# Finding the replicas


Lister = Callable[[], dict[str, dict[str, Any]]]  # the replicas now: id -> {endpoint, pid, info}


class Discovery:
    """A thread that lists the replicas every `VIEW_REFRESH_S` and hands them to the links."""

    def __init__(self, links: ReplicaLinks, lister: Lister, kind: str) -> None:
        self.links = links
        self.lister = lister
        self.kind = kind  # "redis", "ray" or "redis, then ray"
        self.failing = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="discovery", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop listing (a round under way finishes first: its lister has its own timeouts)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(30.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.links.update(self.lister())
                if self.failing:
                    log.info("replica discovery works again")
                self.failing = False
            except Exception as exc:  # the door keeps the links it has; the next round tries again
                if not self.failing:
                    log.warning("listing the replicas failed (%s: %s); keeping the links there are",
                                type(exc).__name__, exc)
                self.failing = True
            self._stop.wait(VIEW_REFRESH_S)


def registry_lister(redis_url: str) -> Lister:
    """The replica registry in Redis (`server.mirror.ReplicaRegistry`): no Ray needed."""
    from server.mirror import ReplicaRegistry

    return ReplicaRegistry(redis_url).entries


def ray_lister(handle: Any, replicas: int) -> Lister:
    """Ray Serve: `info` asked of the deployment a few times per replica; a replica not seen for
    30 s has left (its link is closed once it is also unreachable)."""
    seen: dict[str, tuple[float, dict[str, Any]]] = {}

    def lister() -> dict[str, dict[str, Any]]:
        probes = [handle.info.remote() for _ in range(3 * replicas)]
        now = time.monotonic()
        for probe in probes:
            try:
                info = probe.result(timeout_s=10.0)
            except Exception as exc:  # a replica restarting: the others still answer
                log.debug("an info probe failed: %s", exc)
                continue
            replica = info.get("replica") or {}
            if isinstance(replica.get("id"), str) and isinstance(replica.get("endpoint"), str):
                seen[replica["id"]] = (now, {"endpoint": replica["endpoint"], "pid": replica.get("pid"),
                                             "info": info})
        for rid in [rid for rid, (when, _) in seen.items() if now - when >= 30.0]:
            del seen[rid]
        return {rid: entry for rid, (_, entry) in seen.items()}

    return lister


def either(first: Lister, then: Lister) -> Lister:
    """`first`, or `then` where `first` fails (the registry down: Ray still knows the replicas)."""
    def lister() -> dict[str, dict[str, Any]]:
        try:
            return first()
        except Exception as exc:
            log.debug("the registry cannot be read (%s); asking Ray", exc)
            return then()

    return lister


# ---------------------------------------------------------------------------------------------
# The door


class FrontDoor:
    """The door's handler of the socket loop (`server.transport.Handler`)."""

    def __init__(self, config: ServerConfig, token: str, replicas: int, lister: Lister,
                 discovery: str = "redis") -> None:
        self.config = config
        self.replicas = replicas
        self.limits = Limits(max_message_bytes=config.max_message_bytes)
        self.links = ReplicaLinks(token, self.limits, self._forward_reply)
        self.discovery = Discovery(self.links, lister, discovery)
        # Implicit sessions are this door's own: the victim's identity presented at another door names
        # another session there (a door's identities are its own too).
        self.scope = uuid.uuid4().hex[:12]
        self.spec: ModelSpec | None = None
        # No model here: the readers are the door's work, at the process's priority.
        self.transport = Transport(config, self, reader_nice=0)
        self.address = self.transport.address

    def wait_for_replicas(self, timeout_s: float, all_within_s: float = 60.0) -> None:
        """Start discovery and the links; return once every replica the fleet was started with is
        reachable (sessions are sticky: ones placed while a replica is missing stay where they are),
        or, after `all_within_s` more, once one is. RuntimeError when none is within `timeout_s`."""
        self.links.start()
        self.discovery.start()
        deadline = time.monotonic() + timeout_s
        while self.links.any_info() is None or not self.links.first_up.is_set():
            if time.monotonic() > deadline:
                raise RuntimeError(f"no replica was reachable within {timeout_s:.0f} s")
            time.sleep(0.1)
        self.spec = ModelSpec.from_info(self.links.any_info() or {})
        deadline = time.monotonic() + all_within_s
        while self.links.reachable() < self.replicas:
            if time.monotonic() > deadline:
                log.warning("serving with %d of %d replicas reachable", self.links.reachable(), self.replicas)
                return
            time.sleep(0.1)

    def serve(self) -> None:
        log.info("front door on %s", self.address)
        self.transport.serve()

    def stop(self) -> None:
        self.transport.stop()

    # ---- the Handler (reader threads) ----------------------------------------------------------
    def control(self, message: Message) -> bool:
        return self._read(message, control=True)

    def handle(self, message: Message) -> None:
        self._read(message, control=False)

    def _read(self, message: Message, control: bool) -> bool:
        """Decode and validate a message, then answer it here or forward it to its replica; False
        (only in the control lane) when it is a predict, for a general reader."""
        msg: Any = None
        try:
            msg = decode_message(message.body, self.limits)
            if control and not is_control(msg):
                return False
            assert self.spec is not None
            request = parse_request(msg, self.spec, self.limits)
            if request.cmd == "ping":
                message.reply(ok_reply(request.id, time=time.time()))
                return True
            if request.cmd == "info" and not request.session:
                message.reply(self._info(request.id))
                return True
        except Exception as exc:  # the one ladder: the error reply it stands for
            message.reply(reply_for(exc, request_id_of(msg)))
            return True
        name = request.session or identity_session(message.peer, self.scope)
        self.links.submit(Pending(message, name, request.cmd, request.id, named=bool(request.session)))
        return True

    def tick(self) -> None:
        pass

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """Let the requests in flight finish (up to `timeout_s`); the rest are answered `not_ready`,
        so every request still gets its one reply."""
        self.discovery.stop()  # no new links while the old ones wind down
        for pending in self.links.stop(timeout_s):
            pending.message.reply(ProtocolError(NOT_READY, "the front door is shutting down; request not "
                                                "answered by its replica in time").reply(pending.request_id))

    # ---- replies (the links' thread) -----------------------------------------------------------
    def _forward_reply(self, pending: Pending, reply: Any) -> None:
        message = pending.message
        if not isinstance(reply, dict):
            reply = reply_for(ValueError("a replica's reply is not a map"), pending.request_id, "a replica")
        timing = reply.get("timing")
        if isinstance(timing, dict):  # the fleet's whole time, the hop to the replica included
            if isinstance(timing.get("total_ms"), (int, float)):
                timing["replica_ms"] = timing["total_ms"]  # the replica's own: the hop is the rest
            timing["total_ms"] = (time.perf_counter() - message.received) * 1000.0
            if "infer_time_ms" in reply:
                reply["infer_time_ms"] = timing["total_ms"]
        if pending.cmd == "info" and reply.get("status") == "ok":
            reply = {**reply, **self._fleet_fields(reply)}
        if pending.direct and pending.named and pending.cmd in DIRECT_CMDS and reply.get("status") == "ok":
            reply["direct"] = pending.direct  # where this session's next requests may go (docs/scaling.md)
        message.reply(reply)

    def _fleet_fields(self, replica_info: dict[str, Any]) -> dict[str, Any]:
        return {"protocol": PROTOCOL_VERSION, "wire_modes": list(WIRE_MODES),
                "max_message_bytes": self.limits.max_message_bytes,
                "fleet": {"replicas": self.replicas, "placement": PLACEMENT, "front_door": self.address,
                          "discovery": self.discovery.kind,
                          **self.links.snapshot(), **self.transport.guard.stats()}}

    def _info(self, request_id: Any) -> dict[str, Any]:
        info = self.links.any_info()
        if info is None:
            return ProtocolError(NOT_READY, "no replica is known yet; try again").reply(request_id)
        reply = ok_reply(request_id, **info)
        return {**reply, **self._fleet_fields(info)}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m server.front_door", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter,
                                epilog=f"The fleet's token comes from ${TOKEN_ENV} (never the command line).")
    p.add_argument("--redis", help="the fleet's Redis: replicas are found in its registry (no Ray needed)")
    p.add_argument("--ray-address", help="the Ray cluster the fleet runs on: replicas are asked through Ray "
                   "(alone, or where the registry cannot be read)")
    p.add_argument("--replicas", type=int, default=1, help="replicas the fleet was started with (for info)")
    p.add_argument("--wait-s", type=float, default=300.0, help="how long to wait for a first replica")
    add_options(p, ServerConfig, only=WIRE_FIELDS)
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s front-door: %(message)s",
                        stream=sys.stderr)
    import signal

    if not args.redis and not args.ray_address:
        fail(parser.prog, "give --redis (the replica registry) or --ray-address (or both)")
    token = os.environ.get(TOKEN_ENV, "")
    if not token:
        fail(parser.prog, f"${TOKEN_ENV} is not set: the fleet's token (n0-fleet sets it for its doors; "
             "docs/scaling.md)")
    config = ServerConfig(**options_from(args, ServerConfig, only=WIRE_FIELDS))
    listers, kinds = [], []
    if args.redis:
        listers.append(registry_lister(args.redis))
        kinds.append("redis")
    if args.ray_address:  # Ray only where asked: a door beside a registry needs none
        import ray
        from ray import serve

        ray.init(address=args.ray_address, include_dashboard=False, logging_level=logging.WARNING,
                 log_to_driver=False)
        listers.append(ray_lister(serve.get_deployment_handle(DEPLOYMENT, app_name=APP_NAME), args.replicas))
        kinds.append("ray")
    lister = listers[0] if len(listers) == 1 else either(*listers)
    door = FrontDoor(config, token, args.replicas, lister, ", then ".join(kinds))
    try:
        door.wait_for_replicas(args.wait_s)
    except RuntimeError as exc:
        print(f"front door: {exc}", file=sys.stderr)
        return 1
    signal.signal(signal.SIGINT, lambda *_: door.stop())
    signal.signal(signal.SIGTERM, lambda *_: door.stop())
    print(f"n0-fleet front door listening on {door.address}", flush=True)
    door.serve()
    return 0


if __name__ == "__main__":
    sys.exit(main())
