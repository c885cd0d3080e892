"""Sessions in Redis, for the fleet replica that takes a session over (docs/scaling.md).

A replica writes a session's state (robot, prompt, views, tactile baselines, episode, step) here
whenever its reset or baselines change, before the reply, so that a replica handed a session it
does not hold (its replica died, or the ring changed) reads it back and the episode goes on.

The mirror cannot lie:
- **Fenced writes.** Every change of a session raises its `version` (a counter carried with the
  session; a replica that takes a session over continues from the stored one). A Lua script writes
  only a version above the stored one, so a late or stale write (a stalled connection, a replica
  that lost the session) never wins over a newer one.
- **One round trip per predict**, a script that refreshes the TTL, writes the step and returns
  the stored state only where it is newer than the replica's copy.
- **Validated reads.** What comes back is checked field by field against the served model (types,
  view names, baseline shapes and dtype, frame shapes, a bounded size); a value that fails is
  treated as lost — logged, deleted, never used.
- Any Redis failure is logged, makes `available` false and is not retried for `REDIS_RETRY_S`;
  the caller then goes on as if Redis held nothing, and the reply says the baseline was lost.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from client.codec import DecodeError, Limits, packb, unpackb
from server.wire import is_tcp_endpoint

log = logging.getLogger(__name__)

REDIS_RETRY_S = 5.0  # after a failure, Redis is not asked again for this long (no request waits on it)
MAX_STATE_BYTES = 64 << 20  # a stored session larger than this is not read
STEP_FLUSH_S = 0.05  # how often the steps of owned sessions are written (StepWriter)

# KEYS[1] the session; ARGV: version, state, step, ttl. Written only above the stored version.
_SAVE = """
local stored = redis.call('HGET', KEYS[1], 'version')
if stored and tonumber(stored) and tonumber(stored) >= tonumber(ARGV[1]) then return 0 end
redis.call('DEL', KEYS[1])
redis.call('HSET', KEYS[1], 'version', ARGV[1], 'state', ARGV[2], 'step', ARGV[3])
redis.call('EXPIRE', KEYS[1], ARGV[4])
return 1
"""

# KEYS[1] the session; ARGV: the replica's version, its step, ttl. Returns {} when absent,
# {version} when not newer (the step written, the TTL refreshed), {version, state, step} when newer.
_TOUCH = """
local stored = redis.call('HGET', KEYS[1], 'version')
if not stored then return {} end
local v = tonumber(stored)
if not v then return {'bad'} end
if v > tonumber(ARGV[1]) then
  return {stored, redis.call('HGET', KEYS[1], 'state'), redis.call('HGET', KEYS[1], 'step')}
end
if v == tonumber(ARGV[1]) then redis.call('HSET', KEYS[1], 'step', ARGV[2]) end
redis.call('EXPIRE', KEYS[1], ARGV[3])
return {stored}
"""


class StoredSessionInvalid(ValueError):
    """What Redis returned for a session is not a session this model could have written."""


class SessionMirror:
    """Sessions' state in Redis: one hash per session (`n0:session:NAME`: `state`, the packed
    session; `version`; `step`), expiring with the session TTL."""

    def __init__(self, url: str, ttl_s: float, views: Sequence[str] = (), baseline_shape: tuple | None = None,
                 timeout_s: float = 0.5) -> None:
        import redis

        self.url = url
        self.ttl_s = max(1, round(ttl_s))
        self.views = tuple(views)
        self.baseline_shape = tuple(baseline_shape) if baseline_shape is not None else None
        self.client = redis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)
        self._save = self.client.register_script(_SAVE)
        self._touch = self.client.register_script(_TOUCH)
        self.available = True
        self.failures = 0
        self.invalid = 0  # stored sessions refused on reading
        self.stale_writes = 0  # writes the fence refused
        self._retry_at = 0.0

    @staticmethod
    def key(name: str) -> str:
        return f"n0:session:{name}"

    def _run(self, what: str, call: Any) -> Any:
        """Run one Redis call; None (and `available` false) when Redis cannot be reached."""
        import redis

        if not self.available and time.monotonic() < self._retry_at:
            return None
        try:
            result = call()
        except (redis.RedisError, OSError) as exc:
            self.failures += 1
            if self.available:
                log.warning("Redis at %s failed (%s: %s): sessions re-homed while it is down start again "
                            "with implicit_reset", self.url, type(exc).__name__, exc)
            self.available = False
            self._retry_at = time.monotonic() + REDIS_RETRY_S
            return None
        if not self.available:
            log.warning("Redis at %s answers again (%s)", self.url, what)
            self.available = True
        return result

    # ---- writes ------------------------------------------------------------------------------
    def save(self, session: Any) -> bool:
        """Write the session at its version (raise `session.version` first); False when Redis is
        unavailable or holds a newer version already."""
        state = {
            "robot": session.robot, "prompt": session.prompt,
            "declared_views": list(session.declared_views) if session.declared_views is not None else None,
            "views": list(session.views) if session.views is not None else None,
            "baselines": dict(session.baselines),
            "frame_shapes": {v: list(s) for v, s in session.frame_shapes.items()},
            "was_reset": session.was_reset, "episode": session.episode,
        }
        blob = packb(state)
        written = self._run("save", lambda: self._save(
            keys=[self.key(session.name)], args=[session.version, blob, session.step, self.ttl_s]))
        if written == 0:
            self.stale_writes += 1
            log.warning("session %r: Redis holds a newer version than %d; this write was refused",
                        session.name, session.version)
        return bool(written)

    def delete(self, name: str) -> None:
        self._run("delete", lambda: self.client.delete(self.key(name)))

    # ---- reads -------------------------------------------------------------------------------
    def touch(self, session: Any) -> dict[str, Any] | bool | None:
        """The predict's one round trip for a session this replica holds: True when Redis agrees (the
        step this predict leaves, `session.step + 1`, written), the stored state (validated) when
        Redis holds a newer version, None when Redis does not hold it (or holds something invalid,
        now deleted) or cannot be reached. (A predict refused after it leaves the stored step one
        ahead: a takeover then skips one step number, never repeats one.)"""
        result = self._run("touch", lambda: self._touch(
            keys=[self.key(session.name)], args=[session.version, session.step + 1, self.ttl_s]))
        if result is None or result == []:
            return None
        if result[0] == b"bad":
            self._lost(session.name, "its version is not a number")
            return None
        if len(result) == 1:
            return True
        return self._checked(session.name, result[0], result[1], result[2])

    def load(self, name: str) -> dict[str, Any] | None:
        """The stored session, validated (None when absent, unreachable or invalid)."""
        result = self._run("load", lambda: self.client.hmget(self.key(name), "version", "state",
                                                                   "step"))
        if not result or result[0] is None:
            return None
        return self._checked(name, *result)

    def _checked(self, name: str, version: Any, blob: Any, step: Any) -> dict[str, Any] | None:
        try:
            return self.validate(version, blob, step)
        except StoredSessionInvalid as exc:
            self._lost(name, str(exc))
            return None

    def _lost(self, name: str, why: str) -> None:
        self.invalid += 1
        log.warning("session %r: the state Redis holds is not usable (%s); treated as lost and deleted",
                    name, why)
        self.delete(name)

    def validate(self, version: Any, blob: Any, step: Any) -> dict[str, Any]:
        """Stored fields -> the session's state, or `StoredSessionInvalid` saying what is wrong."""
        try:
            version, step = int(version), int(step if step is not None else 0)
        except (TypeError, ValueError):
            raise StoredSessionInvalid(f"version/step {version!r:.40}/{step!r:.40} are not integers"
                                       ) from None
        if version < 0 or step < 0:
            raise StoredSessionInvalid("negative version or step")
        if not isinstance(blob, bytes) or len(blob) > MAX_STATE_BYTES:
            raise StoredSessionInvalid("state: missing, or larger than a session can be")
        try:
            state = unpackb(blob, Limits(max_message_bytes=MAX_STATE_BYTES))
        except DecodeError as exc:
            raise StoredSessionInvalid(f"state does not decode: {exc}") from None
        if not isinstance(state, dict):
            raise StoredSessionInvalid("state is not a map")
        expected = {"robot", "prompt", "declared_views", "views", "baselines", "frame_shapes", "was_reset",
                    "episode"}
        if set(state) != expected:
            raise StoredSessionInvalid(f"state fields {sorted(state)} differ from {sorted(expected)}")
        for key in ("robot", "prompt"):
            if state[key] is not None and not isinstance(state[key], str):
                raise StoredSessionInvalid(f"{key} is not a string")
        for key in ("declared_views", "views"):
            value = state[key]
            if value is not None and not (isinstance(value, list) and all(v in self.views for v in value)):
                raise StoredSessionInvalid(f"{key} {value!r:.80} are not views of this model")
        if not isinstance(state["was_reset"], bool) or not isinstance(state["episode"], str):
            raise StoredSessionInvalid("was_reset/episode have the wrong types")
        baselines, shapes = state["baselines"], state["frame_shapes"]
        if not isinstance(baselines, dict) or not isinstance(shapes, dict) or set(baselines) != set(shapes):
            raise StoredSessionInvalid("baselines and frame shapes do not match")
        for view, baseline in baselines.items():
            if view not in self.views:
                raise StoredSessionInvalid(f"baseline of {view!r:.40}, not a view of this model")
            if not (isinstance(baseline, np.ndarray) and baseline.dtype == np.float32
                    and (self.baseline_shape is None or baseline.shape == self.baseline_shape)
                    and np.all(np.isfinite(baseline))):
                raise StoredSessionInvalid(f"baseline of {view!r} is not a finite float32 array of shape "
                                           f"{self.baseline_shape}")
            shape = shapes[view]
            if not (isinstance(shape, list) and len(shape) == 3 and shape[2] == 3
                    and all(isinstance(d, int) and d > 0 for d in shape)):
                raise StoredSessionInvalid(f"frame shape of {view!r} is not HxWx3")
        state["version"], state["step"] = version, step
        return state

    def describe(self) -> dict[str, Any]:
        return {"url": self.url, "available": self.available, "failures": self.failures,
                "invalid_sessions": self.invalid, "stale_writes": self.stale_writes}


def restore_session(session: Any, state: dict[str, Any]) -> None:
    """Put a validated session read from Redis into a replica's (fresh or stale) `Session`."""
    session.robot, session.prompt = state["robot"], state["prompt"]
    session.declared_views = tuple(state["declared_views"]) if state["declared_views"] is not None else None
    session.views = tuple(state["views"]) if state["views"] is not None else None
    session.baselines = {v: np.array(a, np.float32) for v, a in state["baselines"].items()}
    session.frame_shapes = {v: tuple(s) for v, s in state["frame_shapes"].items()}
    session.was_reset, session.episode = state["was_reset"], state["episode"]
    session.version, session.step = state["version"], state["step"]


class StepWriter:
    """The steps of sessions a replica owns, written to Redis off the predict's path: `mark` a session
    after its predict; a thread writes every marked session within `STEP_FLUSH_S`, in one
    pipeline (the `_TOUCH` script: step and TTL, fenced by version). What the write finds is acted
    on there: Redis lost the session -> written again whole; Redis holds a newer version (another
    replica changed it) -> `on_stale(name, version)`, so the next request reads it back."""

    def __init__(self, mirror: SessionMirror, on_stale: Any) -> None:
        import threading

        self.mirror = mirror
        self.on_stale = on_stale
        self._dirty: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._marked = threading.Event()  # something to write: an idle replica's writer sleeps
        self._stop = threading.Event()
        self.flushes = 0
        self._thread = threading.Thread(target=self._run, name="step-writer", daemon=True)
        self._thread.start()

    def mark(self, session: Any) -> None:
        with self._lock:
            self._dirty[session.name] = session
            self._marked.set()

    def stop(self) -> None:
        self._stop.set()
        self._marked.set()
        self._thread.join(5.0)
        self.flush()

    def _run(self) -> None:
        while True:
            self._marked.wait()  # no wake-ups while nothing was predicted
            if self._stop.wait(STEP_FLUSH_S):  # then the marks of the next STEP_FLUSH_S join in
                return
            try:
                self.flush()
            except Exception:  # a bug here must not end step writing for good
                log.exception("writing session steps failed")

    def flush(self) -> None:
        with self._lock:
            dirty, self._dirty = self._dirty, {}
            self._marked.clear()
        if not dirty:
            return
        sessions = list(dirty.values())

        def run() -> list[Any]:
            pipe = self.mirror.client.pipeline(transaction=False)
            for session in sessions:  # its version and step now, not when marked
                self.mirror._touch(keys=[self.mirror.key(session.name)],
                                   args=[session.version, session.step, self.mirror.ttl_s], client=pipe)
            return pipe.execute(raise_on_error=False)

        results = self.mirror._run("steps", run)
        self.flushes += 1
        if results is None:  # Redis down: logged by _run; the steps are written with the next change
            return
        for session, result in zip(sessions, results, strict=True):
            if isinstance(result, Exception):
                log.warning("session %r: writing its step failed (%s)", session.name, result)
            elif result == []:  # Redis lost it (restarted, or was down at a write): written whole again
                if session.was_reset:
                    self.mirror.save(session)
            elif len(result) == 3:
                self.on_stale(session.name, int(result[0]))


# ---------------------------------------------------------------------------------------------
# The replica registry: where the front doors find the replicas' data endpoints

REGISTRY_TTL_S = 10  # an entry not refreshed this long is gone (its replica stopped publishing)
REGISTRY_PREFIX = "n0:replica:"
MAX_REPLICAS = 1024  # entries read at most
MAX_ENTRY_BYTES = 1 << 20


class ReplicaRegistry:
    """Each replica's entry (its id, data endpoint, pid and `info`), refreshed by the replica every
    couple of seconds with a short TTL; doors list it. Entries are validated like sessions: one
    that is not what a replica writes is skipped (and logged), never used."""

    def __init__(self, url: str, timeout_s: float = 0.5) -> None:
        import redis

        self.url = url
        self.client = redis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)
        self.invalid = 0

    def publish(self, replica_id: str, endpoint: str, pid: int, info: dict[str, Any]) -> None:
        """Raises redis.RedisError/OSError when Redis cannot be reached (the caller logs and retries)."""
        entry = packb({"id": replica_id, "endpoint": endpoint, "pid": pid, "info": info})
        self.client.set(REGISTRY_PREFIX + replica_id, entry, ex=REGISTRY_TTL_S)

    def withdraw(self, replica_id: str) -> None:
        self.client.delete(REGISTRY_PREFIX + replica_id)

    def entries(self) -> dict[str, dict[str, Any]]:
        """Every live replica's entry, by id (raises when Redis cannot be reached)."""
        keys = []
        for key in self.client.scan_iter(match=REGISTRY_PREFIX + "*", count=256):
            keys.append(key)
            if len(keys) >= MAX_REPLICAS:
                break
        found: dict[str, dict[str, Any]] = {}
        for key, blob in zip(keys, self.client.mget(keys) if keys else [], strict=True):
            try:
                entry = self.validate(key, blob)
            except StoredSessionInvalid as exc:
                self.invalid += 1
                log.warning("replica registry entry %r is not usable (%s); skipped", key[:80], exc)
                continue
            if entry is not None:
                found[entry["id"]] = entry
        return found

    @staticmethod
    def validate(key: bytes, blob: Any) -> dict[str, Any] | None:
        if blob is None:  # expired between SCAN and MGET
            return None
        if not isinstance(blob, bytes) or len(blob) > MAX_ENTRY_BYTES:
            raise StoredSessionInvalid("missing, or larger than an entry can be")
        try:
            entry = unpackb(blob, Limits(max_message_bytes=MAX_ENTRY_BYTES))
        except DecodeError as exc:
            raise StoredSessionInvalid(f"does not decode: {exc}") from None
        if not isinstance(entry, dict) or set(entry) != {"id", "endpoint", "pid", "info"}:
            raise StoredSessionInvalid("not a map of id, endpoint, pid and info")
        rid, endpoint = entry["id"], entry["endpoint"]
        if not isinstance(rid, str) or not 0 < len(rid) <= 128 or key != (REGISTRY_PREFIX + rid).encode():
            raise StoredSessionInvalid("its id does not match its key")
        if not is_tcp_endpoint(endpoint):
            raise StoredSessionInvalid("endpoint is not tcp://HOST:PORT")
        if not isinstance(entry["pid"], int) or not isinstance(entry["info"], dict):
            raise StoredSessionInvalid("pid/info have the wrong types")
        return entry
