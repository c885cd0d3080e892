"""One fleet replica: the service core of `n0-serve` (`server.service`) as a Ray Serve deployment.

Ray runs `handle` on the replica's event loop. The request arrives decoded and validated by a front
door; the replica preprocesses its images on reader threads, applies it to its session through the
same `Service.apply` as n0-serve (the same sessions, the same dispatch, the same ladder) and awaits
its predict's reply from the same batcher (`server.batching`) n0-serve runs. Around the core it
keeps the session mirror (`server.mirror`): a session read back from Redis when this replica's
copy is missing or older, and written there, before the reply, whenever its reset or baselines
change. Requests of one session are handled one at a time, in the order the door sends them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import sys
import time
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from client.protocol import PredictRequest, Request, ResetRequest
from server.config import ServerConfig
from server.mirror import SessionMirror, restore_session
from server.service import Service, reply_for

log = logging.getLogger(__name__)

# Why a session a replica is asked for starts again (the predict reply's `implicit_reset_reason`):
# a session new to the fleet, or one whose replica was lost, look the same from here.
LOST_NO_STORE = ("this replica does not hold the session, and the fleet keeps no session store (--redis): "
                 "a new session, or its replica was lost and its tactile baselines with it")
LOST_NOT_STORED = ("this replica does not hold the session and the session store has no usable copy: a new "
                   "session, or its baselines were lost")
LOST_STORE_DOWN = ("this replica does not hold the session and the session store (Redis) cannot be reached: "
                   "a new session, or its replica was lost and its tactile baselines with it")


class SessionLocks:
    """One asyncio lock per session name, held while a request of that session runs; a name's
    lock is dropped when nobody holds or waits for it (so idle sessions cost nothing)."""

    def __init__(self) -> None:
        self._locks: dict[str, tuple[asyncio.Lock, int]] = {}  # name -> (lock, holders and waiters)

    @contextlib.asynccontextmanager
    async def hold(self, name: str) -> AsyncIterator[None]:
        lock, users = self._locks.get(name, (None, 0))
        lock = lock or asyncio.Lock()
        self._locks[name] = (lock, users + 1)
        try:
            async with lock:
                yield
        finally:
            lock, users = self._locks[name]
            if users == 1:
                del self._locks[name]
            else:
                self._locks[name] = (lock, users - 1)

    def __len__(self) -> int:
        return len(self._locks)


def configure_logging() -> None:
    """Replica log lines (takeovers, expiries, failures) go to the replica's stderr, which Ray keeps."""
    root = logging.getLogger("server")
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
        root.setLevel(logging.INFO)
        root.propagate = False


class PolicyReplica:
    """One model, its sessions and its batching: `n0-serve`'s core, asked by the front doors."""

    def __init__(self, source: str, load: dict[str, Any], server: dict[str, Any],
                 redis_url: str | None) -> None:
        from ray import serve

        from server.policy import Policy

        configure_logging()
        self.config = ServerConfig(**server)
        policy = Policy.load(source, **load)
        context = serve.get_replica_context()
        self.replica_id = context.replica_id.unique_id
        self.pid = os.getpid()
        self.service = Service(policy, self.config, self._deliver, reply_extra={"replica": self.replica_id})
        # A different noise stream per replica (seeded like n0-serve's; the id keeps restarts apart).
        salt = int.from_bytes(self.replica_id.encode()[:8], "little")
        self.service._rng = np.random.default_rng([self.config.seed, salt])
        self.service.start()
        size = policy.config.tactile.encoder.image_size
        self.mirror = SessionMirror(redis_url, self.config.session_ttl_s, views=policy.spec.tactile_views,
                                    baseline_shape=(3, size, size)) if redis_url else None
        self._readers = ThreadPoolExecutor(self.config.readers, thread_name_prefix="reader")
        self._locks = SessionLocks()
        self._background: set[asyncio.Future] = set()
        self._next_tick = 0.0
        self._next_summary = time.monotonic() + self.config.log_interval_s
        self.rehomed = 0  # sessions read back from Redis
        log.info("replica %s (pid %d) serving %s on %s", self.replica_id, self.pid, policy.name,
                 policy.device)

    # ---- what the front doors call -------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        return {
            **self.service.info(),
            "replica": {"id": self.replica_id, "pid": self.pid, "device": self.service.policy.device,
                        "rehomed_sessions": self.rehomed},
            "session_store": self.mirror.describe() if self.mirror is not None
            else {"url": None, "available": False},
        }

    async def handle(self, name: str, request: Request, decode_ms: float, peer: bytes = b"",
                     owner: bytes = b"") -> dict[str, Any]:
        """The reply to one reset, predict or close of session `name` (from connection `peer`)."""
        self._tick()
        received = time.perf_counter()
        try:
            async with self._locks.hold(name):
                if isinstance(request, PredictRequest):
                    return await self._predict(name, request, decode_ms, received, peer, owner)
                if isinstance(request, ResetRequest) and self.mirror is not None:
                    await self._take_over(name, owner)  # a reset continues the stored version
                answer = self.service.apply(request, peer=peer, owner=owner, received=received,
                                            decode_ms=decode_ms, name=name)
                assert answer is not None
                if self.mirror is not None and answer.reply.get("status") == "ok":
                    if isinstance(request, ResetRequest):
                        session = self.service.sessions.get(name)
                        session.version += 1
                        await self.mirror.save(session)
                    elif request.cmd == "close":
                        await self.mirror.delete(name)
                return answer.reply
        except Exception as exc:  # the core's ladder, for what the mirror and the awaits add
            return reply_for(exc, request.id)

    # ---- one predict ---------------------------------------------------------------------------
    async def _predict(self, name: str, request: PredictRequest, decode_ms: float, received: float,
                       peer: bytes, owner: bytes) -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        frames_task = loop.run_in_executor(self._readers, self.service.policy.frames, request)
        lost = await self._take_over(name, owner)
        frames = await frames_task
        before = self._version(name)
        reply: asyncio.Future = loop.create_future()
        self.service.apply(request, peer=peer, owner=owner, received=received, decode_ms=decode_ms,
                           frames=frames, reply_to=(loop, reply), envelope=[peer or b"door"], name=name,
                           implicit_reason=lost)
        session = self.service.sessions.get(name)
        if self.mirror is not None and session is not None and self._version(name) != before:
            # Reset implicitly, or a baseline captured: stored before the reply, so a replica lost
            # after it loses no baseline.
            session.version += 1
            await self.mirror.save(session)
        out = await reply
        timing = out.get("timing")
        if isinstance(timing, dict):  # the door's decoding included
            timing["total_ms"] = timing.get("total_ms", 0.0) + decode_ms
        return out

    def _version(self, name: str) -> tuple[str, int] | None:
        session = self.service.sessions.get(name)
        return (session.episode, len(session.baselines)) if session is not None else None

    async def _take_over(self, name: str, owner: bytes) -> str | None:
        """Bring this replica's copy of the session up to date with Redis (one round trip): read it
        back where this replica does not hold it or Redis holds a newer version. Returns why the
        session is lost where it is (an implicit reset follows), else None."""
        if self.mirror is None:
            return None if name in self.service.sessions else LOST_NO_STORE
        local = self.service.sessions.get(name)
        if local is None:
            state = await self.mirror.load(name)
            if state is None:
                return LOST_NOT_STORED if self.mirror.available else LOST_STORE_DOWN
        else:
            state = await self.mirror.touch(local)
            if state is None:  # Redis lost it (restarted, or was down at a write): write it again
                if local.was_reset and self.mirror.available:
                    await self.mirror.save(local)
                return None
            if state is True:
                return None
        with self.service.lock:
            session = self.service.sessions.open(name, owner)
            restore_session(session, state)
        self.rehomed += 1
        log.info("session %r taken over from Redis (version %d, step %d)", name, session.version,
                 session.step)
        return None

    def _deliver(self, job: Any, reply: dict[str, Any]) -> None:
        """The batcher's reply (worker thread) -> the awaiting request (the event loop)."""
        loop, future = job.reply_to
        loop.call_soon_threadsafe(_settle, future, reply)

    def _tick(self) -> None:
        now = time.monotonic()
        if now < self._next_tick:
            return
        self._next_tick = now + 1.0
        self.service.batcher.watch()
        self.service.expire()
        if now >= self._next_summary:
            log.info("summary: %s", self.service.summary())
            self._next_summary = now + self.config.log_interval_s


def _settle(future: asyncio.Future, reply: dict[str, Any]) -> None:
    if not future.done():
        future.set_result(reply)
