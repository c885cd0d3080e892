"""`n0-fleet`: one model on several Ray Serve replicas behind ZeroMQ front doors (docs/scaling.md).

    n0-fleet --checkpoint DIR --replicas 2 --front-doors 2 --bind tcp://0.0.0.0:5556 \\
             --redis redis://127.0.0.1:6379/0 [--ray-address HOST:PORT]

Ray Serve runs the replicas (`PolicyReplica`: one model, its sessions, its batching), checks their
health and restarts them. Every request of a session goes to the replica that holds it: the front
doors (`server.front_door`) pass the session name to Ray's consistent-hash router
(`ray.serve.experimental.consistent_hash_router.ConsistentHashRouter`), so any number of doors
agree on where a session lives. A session's state (robot, prompt, views, tactile baselines, step)
is also written to Redis, with the session TTL, whenever it changes, so a replica that is handed a
session it does not hold (its replica died, or the ring changed) reads it back and the episode goes
on; without Redis, or with Redis down, that session starts again with `implicit_reset`.

Ray and Redis are the `fleet` extra (`pip install -e '.[fleet]'`), imported only once a fleet starts;
besides `n0-fleet`, only the front doors import this module.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from client.cli import HelpFormatter, add_options, fail, option, options_from, require_server_extra
from client.codec import Limits, packb, unpackb
from client.protocol import (
    INTERNAL,
    PredictRequest,
    ProtocolError,
    Request,
    ResetRequest,
    error_reply,
    ok_reply,
)
from server.cli import ServerConfig, default_source, positive_float, positive_int

log = logging.getLogger(__name__)

APP_NAME = "n0-fleet"
DEPLOYMENT = "PolicyReplica"
ROUTER_CLASS = "ray.serve.experimental.consistent_hash_router.ConsistentHashRouter"
PLACEMENT = "consistent hash of the session name (Ray Serve ConsistentHashRouter, experimental)"
REDIS_RETRY_S = 5.0  # after a failure, Redis is not asked again for this long (no request waits on it)


@dataclass
class FleetConfig:
    """The fleet's own settings; `n0-fleet` derives its options from these and `ServerConfig`'s."""

    replicas: int = option(2, "Ray Serve replicas of the model (one GPU each where the cluster has GPUs)",
                           type=positive_int)
    front_doors: int = option(1, "ZeroMQ front doors; door i binds --bind's port + i (port 0: a free one "
                              "each). Each is its own process; clients take the list of addresses",
                              type=positive_int)
    ray_address: str | None = option(None, "an existing Ray cluster (HOST:PORT or 'auto'); default: start "
                                     "a local one")
    redis: str | None = option(None, "Redis URL where sessions' baselines outlive their replica, e.g. "
                               "redis://127.0.0.1:6379/0 (default: none; a re-homed session then starts "
                               "again with implicit_reset)")
    gpus_per_replica: float | None = option(None, "GPUs each replica takes (default: 1 when the cluster "
                                            "has GPUs, else 0 and the replica runs on CPU)",
                                            type=float)
    cpus_per_replica: float = option(1.0, "CPUs Ray reserves for each replica", type=positive_float)
    max_ongoing_requests: int = option(64, "requests Ray lets one replica hold at once (sessions waiting "
                                       "for a batch included)", type=positive_int)


# ---------------------------------------------------------------------------------------------
# Sessions in Redis


class SessionMirror:
    """Sessions' state in Redis, for the replica that takes a session over.

    One hash per session (`n0:session:NAME`: `state`, the packed session; `gen`, its generation;
    `step`), expiring with the session TTL. `gen` changes whenever the baselines or the reset do,
    so a replica can tell its own copy of a session from a newer one written by another replica.
    Any Redis failure is logged, makes `available` false and is not retried for `REDIS_RETRY_S`;
    the caller then goes on as if Redis held nothing."""

    def __init__(self, url: str, ttl_s: float, timeout_s: float = 0.5) -> None:
        import redis.asyncio as aioredis

        self.url = url
        self.ttl_s = max(1, round(ttl_s))
        self.client = aioredis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)
        self.available = True
        self.failures = 0
        self._retry_at = 0.0

    @staticmethod
    def key(name: str) -> str:
        return f"n0:session:{name}"

    async def _run(self, what: str, coro_fn: Any) -> Any:
        """Run one Redis call; None (and `available` false) when Redis cannot be reached."""
        import redis

        if not self.available and time.monotonic() < self._retry_at:
            return None
        try:
            result = await coro_fn()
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

    async def save(self, session: Any) -> None:
        state = {
            "robot": session.robot, "prompt": session.prompt,
            "declared_views": list(session.declared_views) if session.declared_views is not None else None,
            "views": list(session.views) if session.views is not None else None,
            "baselines": dict(session.baselines),
            "frame_shapes": {v: list(s) for v, s in session.frame_shapes.items()},
            "was_reset": session.was_reset, "episode": session.episode,
        }
        blob = packb(state)

        async def write() -> None:
            async with self.client.pipeline(transaction=True) as pipe:
                pipe.hset(self.key(session.name), mapping={"state": blob, "gen": session.generation,
                                                          "step": session.step})
                pipe.expire(self.key(session.name), self.ttl_s)
                await pipe.execute()

        await self._run("save", write)

    async def version(self, name: str) -> tuple[int, int] | None:
        """(generation, step) of the stored session, refreshing its TTL; None when absent."""
        async def read() -> Any:
            async with self.client.pipeline(transaction=False) as pipe:
                pipe.hmget(self.key(name), "gen", "step")
                pipe.expire(self.key(name), self.ttl_s)
                return await pipe.execute()

        result = await self._run("version", read)
        if not result or result[0][0] is None:
            return None
        return int(result[0][0]), int(result[0][1] or 0)

    async def load(self, name: str) -> dict[str, Any] | None:
        """The stored session: its fields, `generation` and `step` (None when absent)."""
        result = await self._run("load", lambda: self.client.hgetall(self.key(name)))
        if not result or b"state" not in result:
            return None
        state = unpackb(result[b"state"], Limits(max_message_bytes=1 << 30))
        state["generation"] = int(result.get(b"gen", 0))
        state["step"] = int(result.get(b"step", 0))
        return state

    async def set_step(self, name: str, step: int) -> None:
        await self._run("step", lambda: self.client.hset(self.key(name), "step", step))

    async def delete(self, name: str) -> None:
        await self._run("delete", lambda: self.client.delete(self.key(name)))

    def describe(self) -> dict[str, Any]:
        return {"url": self.url, "available": self.available, "failures": self.failures}


def new_generation(session: Any) -> None:
    """Mark a change of the session's reset or baselines. Random, not counted: two replicas that
    each made a session of one name (Redis lost it in between) must not agree by chance."""
    session.generation = random.getrandbits(62)


def restore_session(session: Any, state: dict[str, Any]) -> None:
    """Put a session read from Redis into a replica's (fresh or stale) `Session`."""
    session.robot, session.prompt = state["robot"], state["prompt"]
    session.declared_views = tuple(state["declared_views"]) if state["declared_views"] is not None else None
    session.views = tuple(state["views"]) if state["views"] is not None else None
    session.baselines = {v: np.asarray(a, np.float32) for v, a in state["baselines"].items()}
    session.frame_shapes = {v: tuple(s) for v, s in state["frame_shapes"].items()}
    session.was_reset, session.episode = bool(state["was_reset"]), str(state["episode"])
    session.generation, session.step = state["generation"], state["step"]


# ---------------------------------------------------------------------------------------------
# Requests of one session, one at a time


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


# ---------------------------------------------------------------------------------------------
# Batching inside a replica


class Batches:
    """Predicts of different sessions in one forward pass, the batch taken when the model is free.

    As `server.batching` does for `n0-serve`: the oldest waiting observation waits at most
    `wait_s` from its arrival for companions, and a batch takes every waiting observation up to
    `max_rows` rows (a probe takes two). Under load the oldest has already waited through the
    running batch, so the next one leaves full at once. (Ray's `serve.batch` forms its batches as
    requests arrive, not when the model is free: behind a running batch it queued batches of one,
    measured in docs/benchmarks.md, "Fleet".)"""

    def __init__(self, infer: Any, max_rows: int, wait_s: float) -> None:
        self._infer = infer  # async: list of observations -> list of results
        self.max_rows, self.wait_s = max_rows, wait_s
        self._waiting: deque[tuple[Any, asyncio.Future, float]] = deque()
        self._arrived = asyncio.Event()
        self._worker: asyncio.Task | None = None

    async def run(self, observation: Any) -> Any:
        future = asyncio.get_running_loop().create_future()
        self._waiting.append((observation, future, time.monotonic()))
        self._arrived.set()
        if self._worker is None or self._worker.done():
            self._worker = asyncio.ensure_future(self._work())
        return await future

    def _rows(self) -> int:
        return sum(observation.rows for observation, _, _ in self._waiting)

    async def _work(self) -> None:
        while self._waiting:
            deadline = self._waiting[0][2] + self.wait_s
            while self._rows() < self.max_rows and (left := deadline - time.monotonic()) > 0:
                self._arrived.clear()
                try:
                    await asyncio.wait_for(self._arrived.wait(), left)
                except asyncio.TimeoutError:
                    break
            batch, rows = [], 0
            while self._waiting and (not batch or rows + self._waiting[0][0].rows <= self.max_rows):
                item = self._waiting.popleft()
                batch.append(item)
                rows += item[0].rows
            batch = [item for item in batch if not item[1].cancelled()]
            if not batch:
                continue
            try:
                results = await self._infer([observation for observation, _, _ in batch])
            except Exception as exc:  # every waiting request gets the failure, none hangs
                for _, future, _ in batch:
                    if not future.done():
                        future.set_exception(exc)
                continue
            for (_, future, _), result in zip(batch, results, strict=True):
                if not future.done():
                    future.set_result(result)


# ---------------------------------------------------------------------------------------------
# One replica


class PolicyReplica:
    """One model, its sessions and its batching: `n0-serve`'s work, asked by the front doors.

    Ray runs `handle` on the replica's event loop; the costly half of preprocessing runs on
    `readers` threads and inference on one more, so the loop stays free to take requests of other
    sessions while a batch runs. Predicts of different sessions share a forward pass (`Batches`);
    requests of one session are handled one at a time, in the order the front door sends them."""

    def __init__(self, source: str, load: dict[str, Any], server: dict[str, Any],
                 redis_url: str | None) -> None:
        from ray import serve

        from server.policy import Policy
        from server.sessions import SessionStore

        self.config = ServerConfig(**server)
        self.policy = Policy.load(source, **load)
        self.sessions = SessionStore(self.config.max_sessions, self.config.session_ttl_s)
        self.mirror = SessionMirror(redis_url, self.config.session_ttl_s) if redis_url else None
        context = serve.get_replica_context()
        self.replica_id = context.replica_id.unique_id
        self.pid = os.getpid()
        # A different noise stream per replica (seeded like n0-serve's; the id keeps restarts apart).
        salt = int.from_bytes(self.replica_id.encode()[:8], "little")
        self._rng = np.random.default_rng([self.config.seed, salt])
        self._readers = ThreadPoolExecutor(self.config.readers, thread_name_prefix="reader")
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="inference")
        self._locks = SessionLocks()
        self._background: set[asyncio.Future] = set()
        self._next_expiry = 0.0
        self.rehomed = 0  # sessions read back from Redis
        self.implicit_resets = 0
        self._batches = Batches(self._infer, self.config.max_batch, self.config.batch_wait_ms / 1000.0)
        log.info("replica %s (pid %d) serving %s on %s", self.replica_id, self.pid, self.policy.name,
                 self.policy.device)

    # ---- what the front doors call -------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        return {
            **self.policy.describe(),
            "sessions": len(self.sessions),
            "max_sessions": self.config.max_sessions,
            "max_batch": self.config.max_batch,
            "batch_wait_ms": self.config.batch_wait_ms,
            "probe": self.config.probe,
            "replica": {"id": self.replica_id, "pid": self.pid, "device": self.policy.device,
                        "rehomed_sessions": self.rehomed, "implicit_resets": self.implicit_resets},
            "session_store": self.mirror.describe() if self.mirror is not None
            else {"url": None, "available": False},
        }

    async def handle(self, name: str, request: Request, decode_ms: float) -> dict[str, Any]:
        """The reply to one reset, predict or close of session `name`."""
        self._expire()
        try:
            async with self._locks.hold(name):
                return await self._dispatch(name, request, decode_ms)
        except ProtocolError as exc:
            return exc.reply(request.id)
        except Exception as exc:  # one request's bug must not take the replica down
            log.exception("request failed")
            return error_reply(INTERNAL, f"{type(exc).__name__}: {exc}", request_id=request.id)

    # ---- one request ---------------------------------------------------------------------------
    async def _dispatch(self, name: str, request: Request, decode_ms: float) -> dict[str, Any]:
        if request.cmd == "reset":
            assert isinstance(request, ResetRequest)
            session = self.sessions.open(name)
            session.reset(request.robot, request.prompt, request.tactile_views)
            new_generation(session)
            if self.mirror is not None:
                await self.mirror.save(session)
            return ok_reply(request.id, session=name, episode=session.episode)
        if request.cmd == "close":
            closed = self.sessions.close(name)
            if self.mirror is not None:
                await self.mirror.delete(name)
            return ok_reply(request.id, session=name, closed=closed)
        assert isinstance(request, PredictRequest)
        return await self._predict(name, request, decode_ms)

    async def _session(self, name: str) -> tuple[Any, bool]:
        """The session to run a predict on, read back from Redis where this replica's copy is
        missing or older; (session, created here)."""
        local = self.sessions.get(name)
        if self.mirror is not None:
            if local is None:
                state = await self.mirror.load(name)
            else:
                version = await self.mirror.version(name)
                if version is None:  # Redis lost it (restarted, or was down at capture): write it again
                    if local.was_reset:
                        await self.mirror.save(local)
                    state = None
                elif version[0] != local.generation:  # another replica reset or captured since
                    state = await self.mirror.load(name)
                else:
                    state = None
                    local.step = max(local.step, version[1])
            if state is not None:
                session = self.sessions.open(name)
                restore_session(session, state)
                self.rehomed += 1
                log.info("session %r taken over from Redis (generation %d, step %d)", name,
                         session.generation, session.step)
                return session, local is None
        created = local is None
        return self.sessions.open(name), created

    async def _predict(self, name: str, request: PredictRequest, decode_ms: float) -> dict[str, Any]:
        from server.batching import predict_reply

        received = time.perf_counter()
        loop = asyncio.get_running_loop()
        frames_task = loop.run_in_executor(self._readers, self.policy.frames, request)
        session, created = await self._session(name)
        frames = await frames_task
        started = time.perf_counter()
        observation, implicit = self.policy.prepare_predict(request, self.sessions, name, created, self._rng,
                                                            self.config.probe, frames)
        self.implicit_resets += implicit
        captured = list(observation.tactile.captured) if observation.tactile else []
        step = session.step
        session.step += 1
        if captured or implicit:
            new_generation(session)
            if self.mirror is not None:  # before the reply: a replica lost after it loses no baseline
                await self.mirror.save(session)
        elif self.mirror is not None:
            task = asyncio.ensure_future(self.mirror.set_step(name, session.step))  # nobody waits on it
            self._background.add(task)
            task.add_done_callback(self._background.discard)
        preprocess_ms = (time.perf_counter() - started) * 1000.0
        outcome, batch_started, infer_ms, rows = await self._batches.run(observation)
        timing = {"decode_ms": decode_ms, "queue_ms": (batch_started - started) * 1000.0,
                  "preprocess_ms": preprocess_ms, "infer_ms": infer_ms,
                  "total_ms": (time.perf_counter() - received) * 1000.0 + decode_ms}
        return predict_reply(request, name, outcome, step=step, captured=captured, implicit_reset=implicit,
                             episode=session.episode,
                             timing=timing, rows=rows, action_convention=self.policy.deploy.action_convention,
                             replica=self.replica_id)

    async def _infer(self, observations: list[Any]) -> list[tuple[Any, float, float, int]]:
        started = time.perf_counter()
        try:
            outcomes = await asyncio.get_running_loop().run_in_executor(
                self._worker, self.policy.infer, observations)
        except Exception as exc:
            log.exception("inference failed for a batch of %d", len(observations))
            raise ProtocolError(INTERNAL, f"inference failed: {type(exc).__name__}: {exc}") from None
        infer_ms = (time.perf_counter() - started) * 1000.0
        rows = sum(o.rows for o in observations)
        return [(outcome, started, infer_ms, rows) for outcome in outcomes]

    def _expire(self) -> None:
        now = time.monotonic()
        if now < self._next_expiry:
            return
        self._next_expiry = now + 1.0
        for name in self.sessions.expire():
            log.info("session %r expired after %.0f s idle", name, self.config.session_ttl_s)


# ---------------------------------------------------------------------------------------------
# The application and the launcher


def build_app(source: str, load: dict[str, Any], server: ServerConfig, fleet: FleetConfig,
              gpus: float) -> Any:
    """The Ray Serve application: `fleet.replicas` replicas of `source` behind the consistent-hash router."""
    from ray import serve
    from ray.serve.config import RequestRouterConfig

    deployment = serve.deployment(
        PolicyReplica, name=DEPLOYMENT, num_replicas=fleet.replicas,
        ray_actor_options={"num_cpus": fleet.cpus_per_replica, "num_gpus": gpus},
        max_ongoing_requests=fleet.max_ongoing_requests,
        health_check_period_s=2.0, health_check_timeout_s=30.0, graceful_shutdown_timeout_s=5.0,
        request_router_config=RequestRouterConfig(
            request_router_class=ROUTER_CLASS,
            # One fallback: when the session's replica has died (or is full), the next one on the
            # ring takes the request, and reads the session back from Redis.
            request_router_kwargs={"num_virtual_nodes": 100, "num_fallback_replicas": 1}),
        logging_config={"enable_access_log": False, "log_level": "INFO"},
    )
    return deployment.bind(source, load, asdict(server), fleet.redis)


def build_parser() -> argparse.ArgumentParser:
    """`n0-fleet`'s options: n0-serve's model options and ServerConfig fields, then FleetConfig's."""
    from server.cli import add_model_options

    p = argparse.ArgumentParser(prog="n0-fleet", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter,
                                epilog="docs/scaling.md: topology, failure handling, KubeRay.")
    add_model_options(p)
    add_options(p, ServerConfig)
    add_options(p, FleetConfig)
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="logging threshold")
    return p


def door_address(bind: str, index: int) -> str:
    """Door `index`'s endpoint: `bind` with its port moved up by `index` (port 0 stays 0)."""
    head, _, port = bind.rpartition(":")
    if not port.isdigit() or int(port) == 0:
        return bind
    return f"{head}:{int(port) + index}"


class _Door:
    """A front-door process, restarted when it dies."""

    def __init__(self, argv: list[str], bind: str) -> None:
        self.argv, self.bind = argv, bind
        self.proc: subprocess.Popen | None = None
        self.address: str | None = None

    def start(self, timeout_s: float = 120.0) -> str:
        self.proc = subprocess.Popen([*self.argv, "--bind", self.address or self.bind],
                                     stdout=subprocess.PIPE, text=True)
        deadline = time.monotonic() + timeout_s
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"front door exited with status {self.proc.wait()} before listening")
            if line.startswith("n0-fleet front door listening on "):
                self.address = line.split(" on ", 1)[1].split()[0]
                threading.Thread(target=self._drain, daemon=True).start()
                return self.address
        raise RuntimeError("front door did not start within its timeout")

    def _drain(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for _ in self.proc.stdout:
            pass


def _plan(args: argparse.Namespace) -> tuple[str, dict[str, Any], ServerConfig, FleetConfig, float]:
    """What to deploy, from parsed options, on the Ray cluster this process is connected to."""
    import ray

    server = ServerConfig(**options_from(args, ServerConfig))
    fleet = FleetConfig(**options_from(args, FleetConfig))
    source = args.checkpoint or args.preset or default_source()
    load = {"device": args.device, "dtype": args.dtype, "seed": args.seed, "tokenizer": args.tokenizer,
            "action_convention": args.action_convention, "action_space": args.action_space}
    gpus = fleet.gpus_per_replica
    if gpus is None:
        gpus = 1.0 if ray.cluster_resources().get("GPU", 0) >= 1 else 0.0
    if gpus == 0 and args.device == "auto":
        load["device"] = "cpu"
    return source, load, server, fleet, gpus


def app_builder(args: dict[str, Any]) -> Any:
    """The replicas alone, as a Ray Serve application builder: n0-fleet's options as `args` (names
    with underscores), for `serve run` and KubeRay's `serveConfigV2` (docs/scaling.md); the front
    doors then run on their own (`python -m server.front_door`)."""
    argv: list[str] = []
    for key, value in args.items():
        argv += [f"--{key.replace('_', '-')}", str(value)]
    source, load, server, fleet, gpus = _plan(build_parser().parse_args(argv))
    return build_app(source, load, server, fleet, gpus)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    require_server_extra(parser.prog)
    try:
        import ray
        from ray import serve
    except ImportError:
        fail(parser.prog, "Ray Serve is not installed: pip install -e '.[fleet]'")
    if args.redis:
        _check_redis(parser.prog, args.redis)
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    ray.init(address=args.ray_address, include_dashboard=False, log_to_driver=True,
             logging_level=logging.WARNING)
    source, load, server, fleet, gpus = _plan(args)
    gcs = ray.get_runtime_context().gcs_address
    log.info("Ray cluster at %s: %s", gcs, ray.cluster_resources())
    serve.start(http_options={"location": "NoServer"})
    started = time.monotonic()
    serve.run(build_app(source, load, server, fleet, gpus), name=APP_NAME, route_prefix=None)
    log.info("%d replica(s) of %s ready in %.1f s", fleet.replicas, source, time.monotonic() - started)
    door_argv = [sys.executable, "-m", "server.front_door", "--ray-address", gcs,
                 "--replicas", str(fleet.replicas), "--log-level", args.log_level,
                 *[f"--{f.replace('_', '-')}={v}" for f, v in asdict(server).items()
                   if f in ("max_message_mb", "max_pending_per_connection", "max_queue_mb", "readers")]]
    if fleet.redis:
        door_argv += ["--redis", fleet.redis]
    doors = [_Door(door_argv, door_address(server.bind, i)) for i in range(fleet.front_doors)]
    for door in doors:
        address = door.start()
        print(f"n0-fleet front door pid {door.proc.pid} listening on {address}", flush=True)
    print(f"n0-fleet ready: {fleet.replicas} replica(s), ray {gcs}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    while not stop.wait(0.5):
        for door in doors:
            if door.proc is not None and door.proc.poll() is not None:
                log.warning("front door %s exited with status %s; restarting it", door.address,
                            door.proc.returncode)
                try:
                    door.start()
                    print(f"n0-fleet front door pid {door.proc.pid} restarted on {door.address}", flush=True)
                except RuntimeError as exc:
                    log.error("front door %s could not be restarted: %s", door.address, exc)
    log.info("stopping: front doors, then the replicas")
    for door in doors:
        if door.proc is not None and door.proc.poll() is None:
            door.proc.terminate()
    for door in doors:
        if door.proc is not None:
            try:
                door.proc.wait(10)
            except subprocess.TimeoutExpired:
                door.proc.kill()
    serve.shutdown()
    ray.shutdown()
    return 0


def _check_redis(prog: str, url: str) -> None:
    """Refuse a malformed URL at start; an unreachable Redis is only a warning (the fleet serves on)."""
    import redis

    try:
        client = redis.Redis.from_url(url, socket_timeout=1.0, socket_connect_timeout=1.0)
    except ValueError as exc:
        fail(prog, f"--redis {url}: {exc}")
    try:
        client.ping()
    except (redis.RedisError, OSError) as exc:
        log.warning("Redis at %s does not answer (%s); serving on, with implicit resets on re-homing",
                    url, exc)



# ---------------------------------------------------------------------------------------------
# Local processes (tests, benchmarks)

START_TIMEOUT_S = 300.0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RedisProcess:
    """A throwaway `redis-server` on a free loopback port, no persistence."""

    def __init__(self, binary: str = "redis-server", timeout_s: float = 20.0) -> None:
        import redis

        self.port = _free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc = subprocess.Popen([binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                      "--appendonly", "no"], stdout=subprocess.DEVNULL)
        client = redis.Redis(port=self.port)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                client.ping()
                return
            except redis.ConnectionError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    self.stop()
                    raise RuntimeError(f"redis-server did not start on port {self.port}") from None
                time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


class FleetProcess:
    """`n0-fleet ARGS` as a child process: its front doors' (pid, address), stdout lines, stderr log."""

    def __init__(self, *args: str, log_path: str | None = None) -> None:
        import tempfile

        self.log_path = log_path or tempfile.mkstemp(prefix="n0-fleet-", suffix=".log")[1]
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "server.fleet", *args], stdout=subprocess.PIPE,
                                     stderr=self._log, text=True, start_new_session=True,
                                     env={**os.environ, "RAY_DEDUP_LOGS": "0"})
        self.doors: list[tuple[int, str]] = []
        self.lines: list[str] = []
        deadline = time.monotonic() + START_TIMEOUT_S
        assert self.proc.stdout is not None
        while True:
            line = self.proc.stdout.readline()
            if not line:
                status = self.proc.wait()
                raise RuntimeError(f"n0-fleet exited ({status}):\n{self.log()[-4000:]}")
            self.lines.append(line)
            if line.startswith("n0-fleet front door pid"):
                words = line.split()
                self.doors.append((int(words[4]), words[-1]))
            if line.startswith("n0-fleet ready"):
                break
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("n0-fleet did not start in time")
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def addresses(self) -> list[str]:
        return [address for _, address in self.doors]

    def log(self) -> str:
        with open(self.log_path) as f:
            return f.read()

    def stop(self, timeout_s: float = 90.0) -> None:
        """SIGTERM (doors, then replicas and the local Ray cluster stop), SIGKILL to the group if stuck."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
        self._log.close()


if __name__ == "__main__":
    # Run from the importable module, so that Ray's workers find PolicyReplica in server.fleet.
    from server.fleet import main as fleet_main

    sys.exit(fleet_main())
