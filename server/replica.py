"""One fleet replica: `n0-serve` itself on a data endpoint of its own, as a Ray Serve deployment.

The replica runs the same server as `n0-serve` (`server.transport.Server`: the socket loop, the
readers, the service core, the batcher) on a ZeroMQ endpoint that only the fleet's front doors use
(the relay framing of `server.wire`: each request carries the client connection, its owner and the
session name the door routed it by, and the fleet's token). Requests never pass through a Ray
call: Ray Serve places the replicas, checks their health (`check_health`) and restarts them, and
the doors ask it for `info` where there is no registry.

Around the core the replica keeps the session mirror (`MirrorKeeper`, `server.mirror`): a session
read back from Redis when this replica's copy is missing or older, and written there, before the
reply, whenever its reset or baselines change. With Redis, the replica also publishes its data
endpoint in the replica registry, where doors find it without Ray. With `direct` (`n0-fleet
--direct`), a second socket loop serves robots themselves over the same core: protocol v1 with
n0-serve's bounds, named sessions only.

Without Ray (a pod, a second machine), one replica per process, found by the doors in Redis:
    N0_FLEET_TOKEN=... python -m server.replica --checkpoint DIR --redis URL --host ADDR [--direct]
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import socket
import sys
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from client.protocol import PredictRequest, Request, ResetRequest
from server.config import ServerConfig
from server.mirror import ReplicaRegistry, SessionMirror, StepWriter, restore_session
from server.service import Service

log = logging.getLogger(__name__)

# Why a session a replica is asked for starts again (the predict reply's `implicit_reset_reason`):
# a session new to the fleet, or one whose replica was lost, look the same from here.
LOST_NO_STORE = ("this replica does not hold the session, and the fleet keeps no session store (--redis): "
                 "a new session, or its replica was lost and its tactile baselines with it")
LOST_NOT_STORED = ("this replica does not hold the session and the session store has no usable copy: a new "
                   "session, or its baselines were lost")
LOST_STORE_DOWN = ("this replica does not hold the session and the session store (Redis) cannot be reached: "
                   "a new session, or its replica was lost and its tactile baselines with it")


def configure_logging() -> None:
    """Replica log lines (takeovers, expiries, failures) go to the replica's stderr, which Ray keeps."""
    root = logging.getLogger("server")
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
        root.setLevel(logging.INFO)
        root.propagate = False


class MirrorKeeper:
    """The replica's `SessionKeeper` (`server.service`): a session read back from Redis where this
    replica does not hold it, or where a door has just placed it here and Redis holds a newer version;
    written there whenever its reset or baselines change (before the predict's reply leaves). While
    ownership is unchanged a predict costs no Redis round trip: its step is written in the
    background (`StepWriter`), and a takeover continues from the door's last seen step where that is
    ahead. Without Redis it only says why a session new to this replica starts again."""

    def __init__(self, service: Service, mirror: SessionMirror | None) -> None:
        self.service = service
        self.mirror = mirror
        self.steps = StepWriter(mirror, self._stale) if mirror is not None else None
        self.rehomed = 0  # sessions read back from Redis
        self.dropped_stale = 0  # copies dropped because another replica changed the session

    def before(self, name: str, owner: bytes, request: Request, placed: bool = True,
               last_step: int = -1, last_episode: str = "") -> str | None:
        if self.mirror is None:
            if isinstance(request, ResetRequest) or name in self.service.sessions:
                return None
            return LOST_NO_STORE
        if request.cmd == "close":
            return None
        local = self.service.sessions.get(name)
        predict = isinstance(request, PredictRequest)
        if local is not None and predict and not placed:
            return None  # owned, and nobody else has had it: no round trip
        if local is None:
            state = self.mirror.load(name)
            if state is None:
                return LOST_NOT_STORED if self.mirror.available else LOST_STORE_DOWN
        else:
            state = self.mirror.touch(local) if predict else self.mirror.load(name)
            if state is None:  # Redis lost it (restarted, or was down at a write): write it again
                if local.was_reset and self.mirror.available:
                    self.mirror.save(local)
                return None
            if state is True or state["version"] <= local.version:
                return None
        with self.service.lock:  # a reset continues the stored version; a predict its episode
            session = self.service.sessions.open(name, owner)
            restore_session(session, state)
            if last_step >= 0 and last_episode == session.episode:
                session.step = max(session.step, last_step + 1)  # the store's step may lag the door's
        self.rehomed += 1
        log.info("session %r taken over from Redis (version %d, step %d)", name, session.version,
                 session.step)
        return None

    def after(self, name: str, request: Request, answer: Any, changed: bool) -> None:
        if self.mirror is None:
            return
        if answer is not None and answer.reply.get("status") != "ok":
            return
        if request.cmd == "close":
            self.mirror.delete(name)
            return
        session = self.service.sessions.get(name)
        if session is None:
            return
        if changed or isinstance(request, ResetRequest):
            session.version += 1
            self.mirror.save(session)
        elif isinstance(request, PredictRequest) and self.steps is not None:
            self.steps.mark(session)

    def _stale(self, name: str, stored_version: int) -> None:
        """Another replica changed the session (Redis holds a newer version): drop this copy, so the
        next request reads the session back."""
        with self.service._session_locks.hold(name):
            local = self.service.sessions.get(name)
            if local is None or local.version >= stored_version:
                return
            with self.service.lock:
                self.service.sessions.close(name)
        self.dropped_stale += 1
        log.warning("session %r: Redis holds version %d, newer than this replica's %d (another replica "
                    "changed it); this copy is dropped and read back at the next request", name,
                    stored_version, local.version)

    def stop(self) -> None:
        if self.steps is not None:
            self.steps.stop()


class ReplicaServer:
    """A replica without Ray: the model's `n0-serve` on a data endpoint for the doors (relay framing,
    the fleet's token), the mirror around its sessions and, with Redis, its registry entry."""

    def __init__(self, policy: Any, config: ServerConfig, replica_id: str, token: str, host: str,
                 redis_url: str | None = None, direct: bool = False) -> None:
        """`direct`: also serve robots on an endpoint of their own (`host`, a free port), bounded like
        n0-serve by `config`; doors name it in their replies and `N0Client` sends there."""
        from server.transport import Server

        self.config = config
        self.replica_id = replica_id
        self.pid = os.getpid()
        # Doors are few and trusted: their links are never closed as idle.
        data = dataclasses.replace(config, bind=f"tcp://{host}:0", idle_timeout_s=DOOR_LINK_IDLE_S)
        robots = dataclasses.replace(config, bind=f"tcp://{host}:0") if direct else None
        self.server = Server(policy, data, relay_token=token, reply_extra={"replica": replica_id},
                             before_bind=_door_link_buffers, extra_info=self._extra_info, direct=robots)
        self.service = self.server.service
        self.endpoint = self.server.address
        self.direct_endpoint = self.server.direct.address if self.server.direct is not None else None
        # A different noise stream per replica (seeded like n0-serve's; the id keeps restarts apart).
        salt = int.from_bytes(replica_id.encode()[:8], "little")
        self.service._rng = np.random.default_rng([config.seed, salt])
        size = policy.config.tactile.encoder.image_size
        self.mirror = SessionMirror(redis_url, config.session_ttl_s, views=policy.spec.tactile_views,
                                    baseline_shape=(3, size, size)) if redis_url else None
        self.keeper = MirrorKeeper(self.service, self.mirror)
        self.service.keeper = self.keeper
        self.registry = ReplicaRegistry(redis_url) if redis_url else None
        self._stop = threading.Event()
        self.serving = threading.Thread(target=self.server.serve, name="data-endpoint", daemon=True)
        self._publisher = threading.Thread(target=self._publish, name="registry", daemon=True)

    def start(self) -> None:
        self.serving.start()
        self._publisher.start()

    def stop(self) -> None:
        """Leave the registry, answer what is owed, close the endpoint."""
        self._stop.set()
        if self.registry is not None:
            try:
                self.registry.withdraw(self.replica_id)
            except Exception as exc:  # Redis gone: the entry expires by itself
                log.warning("could not withdraw replica %s from the registry: %s", self.replica_id, exc)
        self.server.stop()
        self.serving.join(30)
        self.keeper.stop()

    def entry(self) -> dict[str, Any]:
        """What the registry holds for this replica (and what a door's lister returns)."""
        return {"endpoint": self.endpoint, "pid": self.pid, "info": self.service.info()}

    def _extra_info(self) -> dict[str, Any]:
        direct = self.server.direct
        return {"replica": {"id": self.replica_id, "pid": self.pid, "device": self.service.policy.device,
                            "endpoint": self.endpoint, "rehomed_sessions": self.keeper.rehomed,
                            "direct": self.direct_endpoint,
                            "direct_connections": direct.guard.stats()["connections"] if direct else 0},
                "session_store": self.mirror.describe() if self.mirror is not None
                else {"url": None, "available": False}}

    def _publish(self) -> None:
        """Keep this replica's registry entry fresh (with Redis; without, doors ask Ray)."""
        failing = False
        while self.registry is not None and not self._stop.is_set():
            try:
                self.registry.publish(self.replica_id, self.endpoint, self.pid, self.service.info())
                if failing:
                    log.info("replica registry at %s reachable again", self.registry.url)
                failing = False
            except Exception as exc:  # Redis down: doors keep the links they have; try again
                if not failing:
                    log.warning("cannot publish this replica in the registry at %s (%s: %s)",
                                self.registry.url, type(exc).__name__, exc)
                failing = True
            self._stop.wait(PUBLISH_EVERY_S)


class PolicyReplica:
    """The Ray Serve deployment: one `ReplicaServer`. Ray places, checks and restarts it; Ray calls
    carry only `info` (a door's view, without a registry) and health checks."""

    def __init__(self, source: str, load: dict[str, Any], server: dict[str, Any], redis_url: str | None,
                 token: str, host: str | None = None, direct: bool = False) -> None:
        """`host`: where the data endpoint binds and the doors connect (default: the Ray node's
        address, which other nodes reach); `direct`: robots' endpoint too (`ReplicaServer`)."""
        import ray
        from ray import serve

        from server.policy import Policy

        configure_logging()
        config = ServerConfig(**server)
        policy = Policy.load(source, **load)
        policy.compile(config.compile, config.max_batch)  # --compile: every bucket warmed before serving
        replica_id = serve.get_replica_context().replica_id.unique_id
        host = host or ray.util.get_node_ip_address()
        self.replica = ReplicaServer(policy, config, replica_id, token, host, redis_url, direct)
        self.replica.start()
        log.info("replica %s (pid %d) serving %s on %s, data endpoint %s, robots' endpoint %s", replica_id,
                 self.replica.pid, policy.name, policy.device, self.replica.endpoint,
                 self.replica.direct_endpoint or "off")

    def info(self) -> dict[str, Any]:
        return self.replica.service.info()

    def check_health(self) -> None:
        """Serve's health check: a replica whose data endpoint stopped is restarted."""
        if not self.replica.serving.is_alive():
            raise RuntimeError("the replica's data endpoint has stopped")

    def __del__(self) -> None:  # Serve's graceful shutdown of the replica
        replica = getattr(self, "replica", None)
        if replica is not None:
            replica.stop()


DOOR_LINK_IDLE_S = 10 * 365 * 86400.0
PUBLISH_EVERY_S = 2.0


def _door_link_buffers(router: Any) -> None:
    """A door's link carries many clients' requests: queue more of them than a client's link would
    (the door's own book bounds how many it sends)."""
    import zmq

    router.setsockopt(zmq.RCVHWM, 0)


# ---------------------------------------------------------------------------------------------
# `python -m server.replica`: one replica without Ray


def build_parser() -> argparse.ArgumentParser:
    from client.cli import HelpFormatter, add_options
    from server.cli import add_model_options
    from server.config import ServerConfig

    p = argparse.ArgumentParser(prog="python -m server.replica", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter,
                                epilog="The fleet's token comes from $N0_FLEET_TOKEN (never the command "
                                       "line); docs/scaling.md.")
    add_model_options(p)
    # n0-serve's settings but --bind: the endpoints bind --host on free ports and are published in Redis.
    add_options(p, ServerConfig, only=[f.name for f in dataclasses.fields(ServerConfig) if f.name != "bind"])
    p.add_argument("--redis", help="the fleet's Redis (required): the session mirror, and the registry where "
                   "the doors find this replica")
    p.add_argument("--host", default="127.0.0.1", help="the address the endpoints bind and the doors (with "
                   "--direct, the robots too) connect to")
    p.add_argument("--id", help="this replica's id in the registry (default: HOSTNAME-PID)")
    p.add_argument("--direct", action="store_true", help="also serve robots on an endpoint of their own "
                   "(n0-fleet --direct)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from client.cli import fail, options_from, require_server_extra
    from server.cli import check_source, load_options
    from server.config import ServerConfig
    from server.front_door import TOKEN_ENV

    parser = build_parser()
    args = parser.parse_args(argv)
    prog = parser.prog
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    token = os.environ.get(TOKEN_ENV, "")
    if not token:
        fail(prog, f"${TOKEN_ENV} is not set: the fleet's token, the same as its doors' (docs/scaling.md)")
    if not args.redis:
        fail(prog, "give --redis: without Ray the doors find a replica only in the registry there")
    replica_id = args.id or f"{socket.gethostname()}-{os.getpid()}"
    if not 0 < len(replica_id) <= 128:
        fail(prog, f"--id: expected 1 to 128 characters, got {len(replica_id)}")
    source = check_source(prog, args)
    from server.fleet import check_redis

    check_redis(prog, args.redis)  # a malformed URL is refused; an unreachable Redis is a warning
    require_server_extra(prog)
    import zmq

    from server.policy import Policy

    config = ServerConfig(**options_from(args, ServerConfig, only=[f.name for f in dataclasses.fields(
        ServerConfig) if f.name != "bind"]))
    try:
        policy = Policy.load(source, **load_options(args))
        policy.compile(config.compile, config.max_batch)
    except (ValueError, OSError) as exc:
        fail(prog, f"cannot load {source}: {exc}")
    try:
        replica = ReplicaServer(policy, config, replica_id, token, args.host, args.redis, args.direct)
    except zmq.ZMQError as exc:
        fail(prog, f"--host {args.host}: cannot bind: {exc}")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    replica.start()
    print(f"n0-fleet replica {replica_id} serving on {replica.endpoint}, robots' endpoint "
          f"{replica.direct_endpoint or 'off'}", flush=True)
    while not stop.wait(1.0) and replica.serving.is_alive():
        pass
    replica.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
