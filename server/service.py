"""The service core: every request of every server shell, with no socket in sight.

`Service` holds the sessions (tactile baselines, robot, prompt, step) and the inference queue, and
does the one job both shells share: decode and validate a request, dispatch it (`info`, `ping`,
`reset`, `close`, `predict`), expire idle sessions, time it, and build its reply. `n0-serve`
(`server.transport`) calls it from its reader threads, and so does every fleet replica (the same
server on its data endpoint, `server.replica`), whose `SessionKeeper` keeps each session in Redis
around its requests. The model adapter (`server.policy`) only touches the model.

The invariant: **every request gets exactly one reply**. `guarded` is the one exception ladder —
a `ProtocolError` becomes its code and field, anything else `internal`, logged once with its
traceback — and every path that makes a reply runs inside it: the decoding and dispatch of a
request, and the building of a predict's reply after inference (the reference-format adapter
and the checkpoint's convention run there), so a failure there is still that request's reply and
never the worker's end.

Threads: `handle`/`apply` run on any reader thread; session state changes under one lock, in each
connection's arrival order (the readers read one message of a connection at a time); the
costly half of preprocessing (images) runs before the lock is taken.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from client.codec import Limits
from client.protocol import (
    BAD_REQUEST,
    IMPLICIT_SESSION_PREFIX,
    INTERNAL,
    OVERLOADED,
    PROTOCOL_VERSION,
    WIRE_MODES,
    PredictRequest,
    ProtocolError,
    Request,
    ResetRequest,
    bad_request,
    decode_message,
    error_reply,
    ok_reply,
    parse_request,
    request_id_of,
    to_reference_reply,
)
from server.batching import Batcher, Job
from server.config import ServerConfig
from server.sessions import SessionStore

if TYPE_CHECKING:  # the model stays out of this module's imports (a front door imports it)
    from server.policy import Frames, ModelInputs, Outcome, Policy

log = logging.getLogger(__name__)


NEVER_RESET = "the session was never reset: this predict began its episode"


def is_control(msg: Any) -> bool:
    """A decoded message the control lane answers: a map whose `cmd` is a control command and
    that is not in the reference format (whose messages are predicts)."""
    if not isinstance(msg, dict):
        return True  # refused at once: nothing to decode
    cmd = msg.get("cmd")
    if not isinstance(cmd, str):
        return "cmd" in msg  # a bad `cmd` is refused at once; no `cmd` is a reference predict
    return cmd != "predict" and not any(isinstance(k, str) and k.startswith("observation/") for k in msg)


def identity_session(identity: bytes, scope: str = "") -> str:
    """The session a request without `session` belongs to: its connection's routing identity, within
    `scope` (a fleet door's own id: the same identity presented at another door is another session)."""
    return IMPLICIT_SESSION_PREFIX + (f"{scope}:" if scope else "") + identity.hex()


def _require_session(request: Request, implicit: bool) -> None:
    """Where implicit sessions are not served (a replica's endpoint for robots), a request of a
    session must name it: a connection's implicit session lives at the front door it came through."""
    if not (implicit or request.session or request.cmd in ("info", "ping")):
        raise bad_request(f"session: {request.cmd} on this endpoint must name its session (a connection's "
                          "implicit session lives at the front door it came through)", "session")


def guarded(work: Callable[[], Any], request_id: Any = None, what: str = "request") -> Any:
    """The exception ladder: `work()`'s result, or the error reply its exception stands for."""
    try:
        return work()
    except Exception as exc:  # a bug must cost one reply, not the server
        return reply_for(exc, request_id, what)


def reply_for(exc: Exception, request_id: Any = None, what: str = "request") -> dict[str, Any]:
    """The error reply an exception stands for: a `ProtocolError` its code and field; anything else
    `internal`, logged once with its traceback (call from inside the `except`)."""
    if isinstance(exc, ProtocolError):
        return exc.reply(request_id)
    log.exception("%s failed", what)
    return error_reply(INTERNAL, f"{type(exc).__name__}: {exc}", request_id=request_id)


class ServerStats:
    """Counters for `info` and the periodic summary; updated from every thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.started = time.monotonic()
        self._reset_window()
        self.total_requests = 0
        self.batch_sizes: Counter[int] = Counter()

    def _reset_window(self) -> None:
        self.window_start = time.monotonic()
        self.window_requests = 0
        self.window_errors: Counter[str] = Counter()
        self.window_latency: deque[float] = deque(maxlen=100_000)

    def record_reply(self, cmd: str, latency_ms: float, code: str | None) -> None:
        with self._lock:
            self.total_requests += 1
            self.window_requests += 1
            if code is not None:
                self.window_errors[code] += 1
            elif cmd == "predict":
                self.window_latency.append(latency_ms)

    def record_batch(self, rows: int) -> None:
        with self._lock:
            self.batch_sizes[rows] += 1

    def batch_sizes_info(self) -> dict[str, int]:
        with self._lock:
            return {str(k): v for k, v in sorted(self.batch_sizes.items())}

    def summary(self, sessions: int, queued: int) -> str:
        with self._lock:
            elapsed = max(time.monotonic() - self.window_start, 1e-9)
            lat = np.asarray(self.window_latency, dtype=np.float64)
            if lat.size:
                p50, p99 = np.percentile(lat, [50, 99])
                latency = f"predict latency p50 {p50:.1f} ms p99 {p99:.1f} ms over {lat.size}"
            else:
                latency = "no predicts"
            text = (f"{self.window_requests / elapsed:.1f} requests/s, {latency}, "
                    f"errors {dict(self.window_errors)}, "
                    f"sessions {sessions}, queued {queued}, "
                    f"batch sizes {dict(sorted(self.batch_sizes.items()))}")
            self._reset_window()
            return text


class SessionKeeper(Protocol):
    """Keeps sessions beyond this process (a fleet replica's Redis mirror, `server.replica`). Both
    run on the reader thread, with the session's lock held (never the service's)."""

    def before(self, name: str, owner: bytes, request: Request, placed: bool, last_step: int,
               last_episode: str) -> str | None:
        """Bring session `name` up to date before `request` applies; why it is lost where it is
        (a predict then resets it implicitly and says so), else None. `placed`: a fleet door has
        just placed the session here (ownership may have changed); `last_step`, `last_episode`: the
        step and episode of its last predict reply the door saw (-1, "": none)."""

    def after(self, name: str, request: Request, answer: Answer | None, changed: bool) -> None:
        """`request` applied (`answer`: None for a queued predict); `changed`: the session's
        episode or baselines changed."""


class _ReplyGate:
    """Holds a predict's reply until its session is stored (`open`), then lets it go."""

    def __init__(self, target: Any) -> None:
        self._target = target
        self._lock = threading.Lock()
        self._held: tuple | None = None
        self._open = False

    def reply(self, body: dict[str, Any], after: Callable[[], None] | None = None) -> None:
        with self._lock:
            if not self._open:
                self._held = (body, after)
                return
        self._target.reply(body, after)

    def open(self) -> None:
        with self._lock:
            self._open, held = True, self._held
            self._held = None
        if held is not None:
            self._target.reply(*held)


class SessionLocks:
    """One lock per session name, held while a request of that session is applied and stored; a
    name's lock is dropped when nobody holds or waits for it (so idle sessions cost nothing)."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._locks: dict[str, tuple[threading.Lock, int]] = {}  # name -> (lock, holders and waiters)

    @contextlib.contextmanager
    def hold(self, name: str) -> Iterator[None]:
        with self._guard:
            lock, users = self._locks.get(name, (None, 0))
            lock = lock or threading.Lock()
            self._locks[name] = (lock, users + 1)
        try:
            with lock:
                yield
        finally:
            with self._guard:
                lock, users = self._locks[name]
                if users == 1:
                    del self._locks[name]
                else:
                    self._locks[name] = (lock, users - 1)

    def __len__(self) -> int:
        with self._guard:
            return len(self._locks)


@dataclass
class Answer:
    """A request's reply, and what runs as it leaves (a closed session's hook)."""

    reply: dict[str, Any]
    cmd: str = "?"
    after: Callable[[], None] | None = None

    @property
    def code(self) -> str | None:
        return self.reply.get("code") if self.reply.get("status") == "error" else None


class Service:
    """Sessions, dispatch, validation, expiry, timing, `info` and the inference queue.

    `deliver(job, reply)` is the shell's: where a predict's reply goes once it is made (from the
    inference worker). `on_result(job, outcome, timing)` runs on the worker before each predict
    reply (the Rerun logger); `on_close(session)` as a `close` reply leaves or when a session
    expires; `extra_info()` adds fields to `info` and the summary."""

    def __init__(self, policy: Policy, config: ServerConfig, deliver: Callable[[Job, dict[str, Any]], None],
                 *, on_result: Callable[..., None] | None = None,
                 on_close: Callable[[str], None] | None = None,
                 extra_info: Callable[[], dict[str, Any]] | None = None,
                 reply_extra: dict[str, Any] | None = None, keeper: SessionKeeper | None = None) -> None:
        """`keeper`: keeps sessions beyond this process (a fleet replica's Redis mirror), asked
        around every reset, predict and close of a session (`SessionKeeper`)."""
        self.policy = policy
        self.keeper = keeper
        self._session_locks = SessionLocks()
        self._reply_extra = reply_extra or {}  # fields every predict reply carries (a replica's id)
        self.spec = policy.spec
        self.config = config
        self.limits = Limits(max_message_bytes=config.max_message_bytes)
        self.sessions = SessionStore(config.max_sessions, config.session_ttl_s,
                                     max_per_owner=config.max_sessions_per_connection)
        self.stats = ServerStats()
        self.lock = threading.Lock()  # session state
        self._rng = np.random.default_rng(config.seed)
        self._on_result = on_result
        self._on_close = on_close or (lambda name: None)
        self._extra_info = extra_info or dict
        self._keep_frames = on_result is not None  # the Rerun hook logs the cameras as received
        self.batcher = Batcher(policy.infer, self.finish, deliver, max_batch=config.max_batch,
                               batch_wait_s=config.batch_wait_ms / 1000.0, max_queue=config.max_queue,
                               max_bytes=config.max_queue_bytes, on_batch=self.stats.record_batch)

    def start(self) -> None:
        self.batcher.start()

    def stop(self) -> None:
        """Finish the running batch; queued predicts are answered `not_ready`."""
        self.batcher.stop()

    # ---- one message, end to end (reader threads) ----------------------------------------------
    def handle(self, body: list[Any], *, peer: bytes, owner: bytes, received: float,
               reply_to: Any = None, wire: str = "msgpack", name: str | None = None,
               placement: tuple[bool, int, str] = (True, -1, ""), implicit: bool = True) -> Answer | None:
        """Decode, validate and answer one message; None when a predict was queued (its reply comes
        through `deliver`, with `reply_to`). `name`: the session, where the shell names it (a fleet
        door routed the message by it), else the request's or the connection's. `placement`: what a
        fleet door says of the session (just placed here; the last step it saw), for the keeper.
        `implicit`: False where a request must name its session (a replica's endpoint for robots)."""
        msg: Any = None
        cmd = "?"

        def work() -> Answer | None:
            nonlocal msg, cmd
            msg = self._decode(body)
            request = parse_request(msg, self.spec, self.limits)
            cmd = request.cmd
            _require_session(request, implicit or name is not None)
            decoded = time.perf_counter()
            # The images resized and normalized for the network: preprocessing, timed as such.
            frames = self.policy.frames(request) if isinstance(request, PredictRequest) else None
            return self._dispatch(request, peer=peer, owner=owner, received=received,
                                  decode_ms=(decoded - received) * 1000.0, frames=frames, reply_to=reply_to,
                                  wire=wire, name=name, frames_ms=(time.perf_counter() - decoded) * 1000.0,
                                  placement=placement)

        answer = guarded(work, None, "request")
        if isinstance(answer, dict):  # the ladder's error reply
            answer = Answer(answer if "id" in answer else {**answer, **_id(msg)}, cmd)
        if answer is not None:
            self._record(answer, received)
        return answer

    def control(self, body: list[Any], *, peer: bytes, owner: bytes, received: float,
                name: str | None = None, placement: tuple[bool, int, str] = (True, -1, ""),
                implicit: bool = True) -> Answer | None:
        """A small message answered without preprocessing (`info`, `ping`, `reset`, `close`, or any
        refusal), or None when it is a predict (a general reader reads it)."""
        msg: Any = None

        def work() -> Answer | None:
            nonlocal msg
            msg = self._decode(body)
            if not is_control(msg):
                return None  # a predict (v1 or the reference format), or a bad one: images to decode
            request = parse_request(msg, self.spec, self.limits)
            if isinstance(request, PredictRequest):
                return None
            _require_session(request, implicit or name is not None)
            return self._dispatch(request, peer=peer, owner=owner, received=received,
                                  decode_ms=(time.perf_counter() - received) * 1000.0, name=name,
                                  placement=placement)

        answer = guarded(work, None, "request")
        if isinstance(answer, dict):  # the ladder's error reply
            cmd = msg.get("cmd") if isinstance(msg, dict) else None
            answer = Answer(answer if "id" in answer else {**answer, **_id(msg)},
                            cmd if isinstance(cmd, str) else "?")
        if answer is not None:
            self._record(answer, received)
        return answer

    def _decode(self, body: list[Any]) -> Any:
        if not body:
            raise bad_request("expected a message after the envelope, got no frames")
        return decode_message(body, self.limits)

    def _record(self, answer: Answer, received: float) -> None:
        code = answer.code
        self.stats.record_reply(answer.cmd, (time.perf_counter() - received) * 1000.0, code)
        if code is not None and code != BAD_REQUEST:
            log.info("%s -> %s: %s", answer.cmd, code, answer.reply.get("message"))

    # ---- dispatch ------------------------------------------------------------------------------
    def _dispatch(self, request: Request, *, peer: bytes, owner: bytes, name: str | None,
                  reply_to: Any = None, placement: tuple[bool, int, str] = (True, -1, ""),
                  **kwargs: Any) -> Answer | None:
        """`apply`, with the keeper asked around it where there is one: before (bring the session up
        to date; why it is lost, where it is), and after (store what changed) — a predict's reply
        leaves only once its session is stored, so a replica lost after the reply loses nothing."""
        name = name or request.session or identity_session(peer)
        if self.keeper is None or request.cmd in ("info", "ping"):
            return self.apply(request, peer=peer, owner=owner, name=name, reply_to=reply_to, **kwargs)
        gate = _ReplyGate(reply_to) if isinstance(request, PredictRequest) else None
        try:
            with self._session_locks.hold(name):
                lost = self.keeper.before(name, owner, request, *placement)
                before = self.sessions.get(name)
                version = before.changes() if before is not None else None
                answer = self.apply(request, peer=peer, owner=owner, name=name, implicit_reason=lost,
                                    reply_to=gate or reply_to, **kwargs)
                session = self.sessions.get(name)
                changed = session is not None and (session is not before or session.changes() != version)
                self.keeper.after(name, request, answer, changed)
        finally:
            if gate is not None:
                gate.open()
        return answer

    def apply(self, request: Request, *, peer: bytes, owner: bytes, received: float, decode_ms: float,
              frames: Frames | None = None, reply_to: Any = None, envelope: list[bytes] | None = None,
              wire: str = "msgpack", name: str | None = None,
              implicit_reason: str | None = None, frames_ms: float = 0.0) -> Answer | None:
        """Dispatch a validated request (its session named by `name`, else by the request or the
        connection). Raises ProtocolError; None when a predict was queued. `implicit_reason`: why a
        predict's session would start again, where the shell knows better than "never reset"."""
        name = name or request.session or identity_session(peer)
        if request.cmd == "info":
            return Answer(ok_reply(request.id, **self.info()), "info")
        if request.cmd == "ping":
            return Answer(ok_reply(request.id, time=time.time()), "ping")
        with self.lock:
            if request.cmd == "reset":
                assert isinstance(request, ResetRequest)
                session = self.sessions.open(name, owner)
                session.reset(request.robot, request.prompt, request.tactile_views)
                return Answer(ok_reply(request.id, session=name, episode=session.episode), "reset")
            if request.cmd == "close":
                closed = self.sessions.close(name)
                after = (lambda: self._on_close(name)) if closed else None  # after the predicts before it
                return Answer(ok_reply(request.id, session=name, closed=closed), "close", after)
            assert isinstance(request, PredictRequest) and frames is not None
            job = self._job(request, name, owner, received, decode_ms, frames, envelope or [peer], wire,
                            implicit_reason or NEVER_RESET)
            job.preprocess_ms += frames_ms
            job.reply_to = reply_to
            self.batcher.submit(job)
        return None

    def _job(self, request: PredictRequest, name: str, owner: bytes, received: float, decode_ms: float,
             frames: Frames, envelope: list[bytes], wire: str, implicit_reason: str) -> Job:
        """A predict applied to its session: the implicit reset of a session never reset, the tactile
        baselines, the step. Everything that can refuse it runs before the session changes, so a
        refused request leaves it as it was (a session it created is dropped again)."""
        started = time.perf_counter()
        peer = envelope[0]
        waiting = self.batcher.pending_for_peer(peer)
        if waiting >= self.config.max_pending_per_connection:
            raise ProtocolError(OVERLOADED, f"this connection has {waiting} predicts waiting for their "
                                f"replies (limit {self.config.max_pending_per_connection}); read them before "
                                "sending more")
        nbytes = frames.nbytes + (sum(a.nbytes for a in request.images.values()) if self._keep_frames else 0)
        full = self.batcher.why_full(nbytes, peer)
        if full is not None:
            raise ProtocolError(OVERLOADED, full)
        created = name not in self.sessions
        session = self.sessions.open(name, owner)
        implicit = not session.was_reset
        if implicit:
            session.reset(None, None, None)
        if request.probe is None and self.config.probe is not None:
            request.probe = self.config.probe
        try:
            observation = self._inputs(request, session, frames)
        except ProtocolError:
            if created:
                self.sessions.close(name)
            elif implicit:
                session.was_reset = False
            raise
        if not self._keep_frames:  # the raw frames are done with: the queue holds the model's inputs
            request.images, request.tactile = {}, {}
        job = Job(envelope=envelope, session=name, received=received, request=request,
                  observation=observation,
                  nbytes=nbytes, step=session.step,
                  captured=list(observation.tactile.captured) if observation.tactile else [],
                  implicit_reset=implicit, episode=session.episode, decode_ms=decode_ms, wire=wire,
                  implicit_reason=implicit_reason if implicit else None,
                  preprocess_ms=(time.perf_counter() - started) * 1000.0)
        session.step += 1
        return job

    def _inputs(self, request: PredictRequest, session: Any, frames: Frames) -> ModelInputs:
        """The model's inputs for a predict against its session (robot, prompt, tactile baselines)."""
        robot = request.robot if request.robot is not None else session.robot
        prompt = request.prompt if request.prompt is not None else (session.prompt or "")
        robot, tokens, token_mask = self.policy.tokens(prompt, request.state, robot)
        tactile = None
        if self.policy.tactile_enabled:
            tactile = session.tactile_differences(request.tactile, self.spec.tactile_views,
                                                  self.policy.pre.tactile, processed=frames.tactile)
        noise = request.noise if request.noise is not None else (
            self._rng.standard_normal((self.spec.action_horizon, self.spec.action_dim)).astype(np.float32))
        return self.policy.inputs(frames, tokens, token_mask, tactile, noise, robot, prompt, request.probe)

    # ---- after inference (the worker) ----------------------------------------------------------
    def finish(self, job: Job, outcome: Outcome, timing: dict[str, float], rows: int) -> dict[str, Any]:
        """A predict's reply, made inside the ladder: a failure here is this request's reply."""
        def work() -> dict[str, Any]:
            if self._on_result is not None:  # before the reply: a `close` that follows it comes later
                self._on_result(job, outcome, timing)
            return predict_reply(job, outcome, timing, rows, self.spec.action_convention, **self._reply_extra)

        reply = guarded(work, job.request.id, "a predict's reply")
        code = reply.get("code") if reply.get("status") == "error" else None
        self.stats.record_reply("predict", (time.perf_counter() - job.received) * 1000.0, code)
        return reply

    # ---- housekeeping --------------------------------------------------------------------------
    def expire(self) -> list[str]:
        with self.lock:
            gone = self.sessions.expire()
        for name in gone:
            log.info("session %r expired after %.0f s idle", name, self.config.session_ttl_s)
            self._on_close(name)
        return gone

    def info(self) -> dict[str, Any]:
        return {
            "protocol": PROTOCOL_VERSION,
            **self.policy.describe(),
            "max_batch": self.config.max_batch,
            "batch_wait_ms": self.config.batch_wait_ms,
            "max_message_bytes": self.config.max_message_bytes,
            "sessions": len(self.sessions),
            "max_sessions": self.config.max_sessions,
            "max_sessions_per_connection": self.config.max_sessions_per_connection,
            "batch_sizes": self.stats.batch_sizes_info(),
            "probe": self.config.probe,
            "wire_modes": list(WIRE_MODES),
            "worker_restarts": self.batcher.restarts,
            **self._extra_info(),
        }

    def summary(self) -> str:
        extra = "".join(f", {k} {v}" for k, v in self._extra_info().items())
        return self.stats.summary(len(self.sessions), self.batcher.queued()) + extra


def predict_reply(job: Job, outcome: Outcome, timing: dict[str, float], rows: int,
                  action_convention: str, **extra: Any) -> dict[str, Any]:
    """The reply to one answered predict (protocol v1, or the reference format when it asked in it);
    `extra`: further top-level fields (a fleet names the replica)."""
    request = job.request
    fields: dict[str, Any] = {
        "session": job.session,
        "actions": outcome.actions,
        "step": job.step,
        "baseline_captured": job.captured,
        "implicit_reset": job.implicit_reset,
        "episode": job.episode,
        "timing": timing,
        "batch": rows,
        **extra,
    }
    if job.implicit_reason is not None:
        fields["implicit_reset_reason"] = job.implicit_reason
    if outcome.probe is not None:
        fields["probe"] = outcome.probe
    reply = ok_reply(request.id, **fields)
    if request.reference:
        try:
            reply = to_reference_reply(reply, request.state, action_convention)
        except ValueError as exc:  # the request's state is checked at parse time; this is the chunk's
            raise ProtocolError(INTERNAL, f"the chunk could not be made absolute: {exc}") from None
    return reply


def _id(msg: Any) -> dict[str, Any]:
    request_id = request_id_of(msg)
    return {"id": request_id} if request_id is not None else {}
