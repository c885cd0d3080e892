"""Sessions and their tactile baselines (the deployment appendix of the N0-VTLA report).

A session is one robot's episode: its tactile baselines (one per view, stored preprocessed, as
the model sees them), robot / norm-stat schema, prompt, step counter and last-seen time.

Baseline rules:
- `reset` clears the baselines. The first predict after it captures every tactile view it
  carries, so the difference at that instant is exactly zero; later frames are differenced
  against that same stored baseline until the next reset.
- The session's views are those named at reset (`tactile_views`), or, when none were named,
  those present in the first predict after it. A session without named views also takes in a
  view first seen later, capturing it then; a session with named views refuses other views.
- A session view missing from a request is its own baseline: zero difference, no contact.
- A predict on a session never reset performs the reset implicitly and says so.
- A frame whose shape differs from its stored baseline is refused; nothing changes then.

All of this runs on the transport thread in arrival order, so a reset that arrives while a
predict of the same session is queued cannot change what that predict was computed from.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from client.protocol import OVERLOADED, ProtocolError, bad_request


@dataclass
class TactileDifferences:
    """The tactile part of one predict, ready for the model."""

    views: tuple[str, ...]  # the session's views (model slots outside them are masked out)
    diffs: dict[str, np.ndarray]  # view sent -> (3, S, S) float32, cur - base
    zero: frozenset[str]  # session views known to equal their baseline (sent unchanged, or not sent)
    captured: list[str]  # views whose baseline this request captured


@dataclass
class Session:
    name: str
    robot: str | None = None
    prompt: str | None = None
    declared_views: tuple[str, ...] | None = None  # named at reset
    views: tuple[str, ...] | None = None  # fixed by the reset (named) or the first predict after it
    baselines: dict[str, np.ndarray] = field(default_factory=dict)  # view -> preprocessed frame
    frame_shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)  # view -> raw HxWx3
    step: int = 0  # predicts answered since the last reset
    episode: str = ""  # a new id at every reset (explicit or implicit): replies carry it
    was_reset: bool = False
    last_seen: float = 0.0
    # Raised by a fleet replica whenever the reset or the baselines change: Redis takes a write only
    # above the version it holds (server.mirror); n0-serve leaves it.
    version: int = 0
    owner: bytes = b""  # who created it (a connection or a CURVE key): the store bounds each owner's share

    def reset(self, robot: str | None, prompt: str | None, views: Sequence[str] | None) -> None:
        self.robot, self.prompt = robot, prompt
        self.declared_views = tuple(views) if views is not None else None
        self.views = self.declared_views
        self.baselines, self.frame_shapes = {}, {}
        self.step = 0
        self.episode = uuid.uuid4().hex[:16]
        self.was_reset = True

    def changes(self) -> tuple[str, tuple[str, ...], bool]:
        """What a session store must hear about when it changes: the episode, which baselines are
        held, whether it was reset (the step moves on every predict and is written apart)."""
        return self.episode, tuple(self.baselines), self.was_reset

    def tactile_differences(self, frames: dict[str, np.ndarray], model_views: Sequence[str],
                            preprocess: Callable[[np.ndarray], np.ndarray],
                            processed: Mapping[str, np.ndarray] | None = None) -> TactileDifferences:
        """Difference `frames` (view -> raw HxWx3 uint8) against the baselines, capturing new ones.
        `processed`: the frames already preprocessed (else `preprocess` makes them here).

        Everything is checked before anything is stored, so a refused request leaves the session
        exactly as it was."""
        first = self.views is None
        if self.declared_views is not None:
            for view in frames:
                if view not in self.declared_views:
                    raise bad_request(f"tactile view {view!r} is not one of this session's views "
                                      f"{list(self.declared_views)} (named at reset)", f"tactile.{view}")
        for view, frame in frames.items():
            expected = self.frame_shapes.get(view)
            if expected is not None and frame.shape != expected:
                raise bad_request(f"tactile view {view!r}: frame shape {tuple(frame.shape)} differs from its "
                                  f"baseline {expected}; reset the session to change sensors",
                                  f"tactile.{view}")
        if processed is None:
            processed = {view: preprocess(frame) for view, frame in frames.items()}

        known = set(self.views or ())
        views = tuple(v for v in model_views if v in known or v in frames)
        new_baselines = {v: processed[v] for v in views if v in processed and v not in self.baselines}
        diffs = {v: processed[v] - self.baselines.get(v, new_baselines.get(v)) for v in processed}
        # Missing session views are their own baseline; an exactly unchanged frame is the same thing.
        zero = frozenset(v for v in views if v not in diffs or not diffs[v].any())

        self.baselines.update(new_baselines)
        for view in new_baselines:
            self.frame_shapes[view] = tuple(frames[view].shape)
        if first or self.declared_views is None:
            self.views = views
        return TactileDifferences(views=views, diffs=diffs, zero=zero, captured=list(new_baselines))


class SessionStore:
    """Sessions by name, bounded in number (all of them, and those one owner created), forgotten
    after `ttl_s` idle seconds. An owner is whoever creates a session: a connection, or the CURVE
    key it authenticated with; no owner can hold more than `max_per_owner`, so none can fill the table."""

    def __init__(self, max_sessions: int, ttl_s: float, clock: Callable[[], float] = time.monotonic,
                 max_per_owner: int | None = None):
        if max_sessions < 1:
            raise ValueError("max_sessions must be at least 1")
        self.max_sessions = max_sessions
        self.max_per_owner = max_per_owner if max_per_owner is not None else max_sessions
        self.ttl_s = ttl_s
        self._clock = clock
        self._sessions: dict[str, Session] = {}
        self._owned: dict[bytes, int] = {}  # owner -> sessions it created and still holds

    def __len__(self) -> int:
        return len(self._sessions)

    def __contains__(self, name: str) -> bool:
        return name in self._sessions

    def get(self, name: str) -> Session | None:
        return self._sessions.get(name)

    def open(self, name: str, owner: bytes = b"") -> Session:
        """The session called `name`, created (owned by `owner`) when new; `overloaded` when the
        store, or the owner's share of it, is full."""
        now = self._clock()
        session = self._sessions.get(name)
        if session is None:
            if len(self._sessions) >= self.max_sessions or self._owned.get(owner, 0) >= self.max_per_owner:
                self.expire()
            if len(self._sessions) >= self.max_sessions:
                raise ProtocolError(OVERLOADED, f"the server holds its maximum of {self.max_sessions} "
                                    "sessions; close one or wait for idle ones to expire", "session")
            held = self._owned.get(owner, 0)
            if held >= self.max_per_owner:
                raise ProtocolError(OVERLOADED, f"this connection holds {held} sessions (limit "
                                    f"{self.max_per_owner} a connection); close one (cmd close) before "
                                    "opening another", "session")
            session = self._sessions[name] = Session(name, owner=owner)
            self._owned[owner] = held + 1
        session.last_seen = now
        return session

    def close(self, name: str) -> bool:
        session = self._sessions.pop(name, None)
        if session is None:
            return False
        self._disown(session)
        return True

    def _disown(self, session: Session) -> None:
        left = self._owned.get(session.owner, 1) - 1
        if left > 0:
            self._owned[session.owner] = left
        else:
            self._owned.pop(session.owner, None)

    def expire(self) -> list[str]:
        """Drop sessions idle for longer than the TTL; returns their names."""
        cutoff = self._clock() - self.ttl_s
        gone = [name for name, s in self._sessions.items() if s.last_seen < cutoff]
        for name in gone:
            self._disown(self._sessions.pop(name))
        return gone
